"""dwg.runtime: the CPU player (cameras, skeleton tables, motions, splatting, posing).

Imports numpy, onnxruntime, OpenCV and dwg.usd; never torch, dwg.train or dwg.export.
"""

"""dwg.runtime: the CPU player (cameras, SMPL-X joint tables, motions, splatting, posing).

Imports numpy, onnxruntime, OpenCV and dwg.usd; never torch, dwg.train or dwg.export.
"""
from dwg.runtime.splatting import SplatInputError, splat, splat_reference  # noqa: F401,E402
from dwg.runtime.avatar import Avatar, PosedGaussians  # noqa: F401,E402

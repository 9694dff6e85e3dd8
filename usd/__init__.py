"""dwg.usd: the avatar asset format (one .usdz holding Gaussians, skeleton, part meshes and ONNX graphs).

Never imports torch, and nothing else of dwg: it is the bottom of the import chain.
"""

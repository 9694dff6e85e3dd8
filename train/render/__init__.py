"""Differentiable Gaussian rasterisation in torch (twin of dwg.runtime.splat)."""
from dwg.train.render.rasterization import RasterizeError, rasterize  # noqa: F401,E402

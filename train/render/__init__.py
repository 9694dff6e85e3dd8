"""Differentiable Gaussian rasterisation in torch (twin of dwg.runtime.splat)."""

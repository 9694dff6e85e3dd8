"""Argument checks for the CPU splatter: one ``SplatInputError`` line naming the argument and the fix."""
from __future__ import annotations

import numpy as np

from dwg.usd.errors import DwgError


class SplatInputError(DwgError):
    """A splatting argument is malformed (the message names the argument and the fix)."""


def _as_finite(name: str, x, shape_desc: str, ndim: int | tuple[int, ...], lazy: bool = False) -> np.ndarray:
    # lazy: float32/float64 arrays are kept as they are and not scanned for NaN here (the fast
    # path's projection kernel reads them into float64 and counts the non-finite ones itself).
    if lazy and isinstance(x, np.ndarray) and x.dtype in (np.float32, np.float64):
        a = x
    else:
        a = np.asarray(x, dtype=np.float64)
        lazy = False
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if a.ndim not in ndims:
        raise SplatInputError(f"splat: {name} must have shape {shape_desc}, got {a.shape}")
    if not lazy and not np.all(np.isfinite(a)):
        raise SplatInputError(f"splat: {name} contains NaN or inf; remove or fix those Gaussians")
    return a


def check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height,
                 background=None, sh_degree=None, lazy=False):
    """Validate and convert the splatting arguments to float64 arrays.

    Returns (means, quats, scales, opacities, colors, viewmat, K, width, height, background,
    sh_degree) with sh_degree None for RGB colours. Raises SplatInputError naming the argument.
    ``lazy`` (the fast path): float32/float64 per-Gaussian arrays (colours only when RGB) are
    returned as they are, with their shapes checked but not their values.
    """
    means = _as_finite("means", means, "(N, 3)", 2, lazy)
    n = means.shape[0]
    if means.shape[1] != 3:
        raise SplatInputError(f"splat: means must have shape (N, 3), got {means.shape}")
    quats = _as_finite("quats", quats, "(N, 4) wxyz", 2, lazy)
    if quats.shape != (n, 4):
        raise SplatInputError(f"splat: quats must have shape ({n}, 4) wxyz, got {quats.shape}")
    scales = _as_finite("scales", scales, "(N, 3) linear", 2, lazy)
    if scales.shape != (n, 3):
        raise SplatInputError(f"splat: scales must have shape ({n}, 3) (linear, not log), got {scales.shape}")
    opacities = _as_finite("opacities", opacities, "(N,)", 1, lazy)
    if opacities.shape != (n,):
        raise SplatInputError(f"splat: opacities must have shape ({n},), got {opacities.shape}")
    colors = _as_finite("colors", colors, "(N, 3) RGB or (N, K, 3) SH", (2, 3),
                        lazy and np.ndim(colors) == 2)
    if colors.shape[0] != n or colors.shape[-1] != 3:
        raise SplatInputError(f"splat: colors must have shape ({n}, 3) or ({n}, K, 3), got {colors.shape}")
    if colors.ndim == 3:
        k = colors.shape[1]
        if sh_degree is None:
            sh_degree = int(round(np.sqrt(k))) - 1
            if (sh_degree + 1) ** 2 != k:
                raise SplatInputError(f"splat: colors has K={k} SH coefficients, not a square; pass sh_degree")
        sh_degree = int(sh_degree)
        if not 0 <= sh_degree <= 3 or (sh_degree + 1) ** 2 > k:
            raise SplatInputError(f"splat: sh_degree={sh_degree} needs 0..3 and (d+1)^2 <= K={k}")
    elif sh_degree is not None:
        raise SplatInputError("splat: sh_degree given but colors is (N, 3) RGB; pass (N, K, 3) SH coefficients")
    viewmat = _as_finite("viewmat", viewmat, "(4, 4)", 2)
    if viewmat.shape != (4, 4):
        raise SplatInputError(f"splat: viewmat must have shape (4, 4) world->camera, got {viewmat.shape}")
    K = _as_finite("K", K, "(3, 3)", 2)
    if K.shape != (3, 3):
        raise SplatInputError(f"splat: K must have shape (3, 3), got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SplatInputError(f"splat: K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise SplatInputError(f"splat: width/height must be positive, got {width}x{height}")
    if background is None:
        background = np.zeros(3)
    else:
        background = _as_finite("background", background, "(3,)", 1)
        if background.shape != (3,):
            raise SplatInputError(f"splat: background must have shape (3,), got {background.shape}")
    return means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree

"""3D Gaussian splatting on the CPU (numpy + numba): the runtime twin of ``dwg.train.render.rasterize``.

    from dwg.runtime.splat import splat, splat_reference, SplatInputError
    rgba = splat(means, quats, scales, opacities, colors, viewmat, K, width, height)

One module per layer: ``_conventions`` (constants, SH evaluation and the conventions every
splatter here follows), ``_checks`` (argument checks), ``_reference`` (the readable numpy oracle
``splat_reference``), ``_kernels`` (the numba fast path, loaded on the first ``splat`` call, so
importing the conventions or the reference never imports numba).
"""
from __future__ import annotations

from dwg.runtime.splat._checks import SplatInputError, check_inputs
from dwg.runtime.splat._conventions import (ALPHA_MAX, ALPHA_MIN, BLUR, FOV_CLAMP, NEAR, SH_C0, SH_C1, SH_C2,
                                            SH_C3, T_MIN, TILE, eval_sh)
from dwg.runtime.splat._reference import splat_reference

__all__ = ["splat", "splat_reference", "SplatInputError", "check_inputs", "eval_sh",
           "prepare_splats", "bin_splats", "composite_splats", "Prepared", "Bins", "to_rgb8",
           "TILE", "BLUR", "NEAR", "ALPHA_MAX", "ALPHA_MIN", "T_MIN", "FOV_CLAMP",
           "SH_C0", "SH_C1", "SH_C2", "SH_C3"]

# The fast path's stages, importable from here; they load the numba kernels on first access.
_KERNEL_NAMES = ("prepare_splats", "bin_splats", "composite_splats", "Prepared", "Bins")


def __getattr__(name: str):
    if name in _KERNEL_NAMES:
        from dwg.runtime.splat import _kernels

        return getattr(_kernels, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def start_compiling():
    """Start compiling the fast path's numba kernels now, half of them in a child process, if
    this install has not cached them yet (``dwg-play`` calls it before loading the avatar); the
    first ``splat`` call finishes the job. Does nothing once they are cached."""
    from dwg.runtime.splat._kernels import start_compiling as start

    start()


def splat(means, quats, scales, opacities, colors, viewmat, K, width, height,
          background=None, sh_degree=None, return_depth=False):
    """Render 3D Gaussians on the CPU (conventions: ``dwg.runtime.splat._conventions``).

    means (N, 3), quats (N, 4) wxyz, scales (N, 3) linear, opacities (N,), colors (N, 3) RGB or
    (N, K, 3) SH with ``sh_degree`` (default: from K), viewmat (4, 4) world->camera OpenCV,
    K (3, 3), background (3,) (default black). Returns float32 RGBA (H, W, 4), plus the
    alpha-weighted depth (H, W) when ``return_depth``. Raises SplatInputError on bad input.
    """
    from dwg.runtime.splat._kernels import bin_splats, composite_splats, prepare_splats, thread_scratch

    scratch = thread_scratch()  # the frame's arrays, in the buffers of this thread's last frame
    prep = prepare_splats(means, quats, scales, opacities, colors, viewmat, K, width, height,
                          background, sh_degree, scratch=scratch)
    image, depth = composite_splats(prep, bin_splats(prep, scratch))
    return (image, depth) if return_depth else image


def to_rgb8(rgba, image=None):
    """A rendered frame's (H, W, 4) float32 RGBA -> (H, W, 3) uint8 RGB, rounded half up from
    clip(rgb, 0, 1) * 255; with ``image`` (H, W, 3) float in [0, 1], of rgb + (1 - alpha) image
    (the RGBA rendered on black, over that image)."""
    from dwg.runtime.splat._kernels import to_rgb8 as convert

    return convert(rgba, image)

"""Putting a rendered avatar over a video frame (numpy, OpenCV).

The splatter renders on black: its RGB is premultiplied by alpha. The composite is the
premultiplied "over" operator, out = C + (1 - alpha) * background, computed in float and rounded
once. Editors take layers as straight (unpremultiplied) alpha: :func:`straight_rgba` and
:class:`RgbaPngWriter` give them that.
"""
from __future__ import annotations

import os

import numpy as np

from dwg.runtime.video import PngWriter, VideoError


def over(rgba: np.ndarray, background: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Premultiplied ``rgba`` (H, W, 4) float in [0, 1] over ``background`` (H, W, 3) (uint8, or float
    in [0, 1]): (H, W, 3) uint8 of C + (1 - alpha) * background.

    ``out``: an (H, W, 3) uint8 array to write into (it may be ``background`` itself, when the caller
    owns that frame: the composite is then done in place, no copy); default a new array."""
    rgba = np.asarray(rgba, np.float32)
    bg = np.asarray(background)
    if rgba.shape[:2] != bg.shape[:2] or rgba.shape[2:] != (4,) or bg.shape[2:] != (3,):
        raise ValueError(f"over: rgba {rgba.shape} and background {bg.shape} must be (H, W, 4) and (H, W, 3)")
    if out is None:
        out = np.empty(bg.shape, np.uint8)
    elif out.shape != bg.shape or out.dtype != np.uint8:
        raise ValueError(f"over: out {out.shape} {out.dtype} must be {bg.shape} uint8")
    if bg.dtype != np.uint8:  # a float background: in 0..255 units like the uint8 one
        bg = bg.astype(np.float32) * 255.0
    _over_kernel(np.ascontiguousarray(rgba), np.ascontiguousarray(bg), out)
    return out


import numba  # noqa: E402  (kept next to the kernel it serves)


@numba.njit(cache=True)
def _over_kernel(rgba, bg, out):
    """out = floor(clip(C * 255 + (1 - alpha) * bg + 0.5, 0, 255)) per pixel, in float32, one pass
    (numpy took six passes over the frame); pixels with alpha 0 copy the background. ``out`` may be
    ``bg`` (each pixel is read before it is written). One thread: the splatter's threads and the
    video threads have the cores (a parallel loop measured slower here)."""
    H, W = out.shape[0], out.shape[1]
    for i in range(H):
        for j in range(W):
            a = rgba[i, j, 3]
            if a == 0.0:
                for c in range(3):
                    out[i, j, c] = bg[i, j, c]
                continue
            t = np.float32(1.0) - a
            for c in range(3):
                v = rgba[i, j, c] * np.float32(255.0) + t * np.float32(bg[i, j, c]) + np.float32(0.5)
                v = min(max(v, np.float32(0.0)), np.float32(255.0))
                out[i, j, c] = np.uint8(v)


def straight_rgba(rgba: np.ndarray) -> np.ndarray:
    """Premultiplied (H, W, 4) float in [0, 1] -> straight-alpha (H, W, 4) uint8 (colour C / alpha;
    black where alpha is 0)."""
    rgba = np.asarray(rgba, np.float32)
    a = rgba[..., 3:4]
    rgb = np.divide(rgba[..., :3], a, out=np.zeros_like(rgba[..., :3]), where=a > 1e-6)
    out = np.concatenate([rgb, a], -1)
    return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


class RgbaPngWriter(PngWriter):
    """A folder of straight-alpha RGBA PNGs (frame_000000.png ...), written like PngWriter (atomically).

    write() takes the renderer's premultiplied (H, W, 4) float frame.
    """

    def __init__(self, folder, option: str = "--layer"):
        try:
            super().__init__(folder)
        except VideoError as e:  # PngWriter names its own flag
            raise VideoError(str(e).replace("--png-dir", option)) from None
        self.option = option

    def write(self, rgba: np.ndarray) -> None:
        import cv2

        bgra = straight_rgba(rgba)[..., [2, 1, 0, 3]]
        if not cv2.imwrite(os.path.join(self._tmp, f"frame_{self.frames:06d}.png"), np.ascontiguousarray(bgra)):
            raise VideoError(f"{self.path}: {self.option}: could not write frame {self.frames}; check free space")
        self.frames += 1

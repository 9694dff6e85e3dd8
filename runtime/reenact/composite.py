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


def over(rgba: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Premultiplied ``rgba`` (H, W, 4) float in [0, 1] over ``background`` (H, W, 3) (uint8, or float
    in [0, 1]): (H, W, 3) uint8 of C + (1 - alpha) * background."""
    rgba = np.asarray(rgba, np.float32)
    bg = np.asarray(background)
    if rgba.shape[:2] != bg.shape[:2] or rgba.shape[2:] != (4,) or bg.shape[2:] != (3,):
        raise ValueError(f"over: rgba {rgba.shape} and background {bg.shape} must be (H, W, 4) and (H, W, 3)")
    if bg.dtype != np.uint8:  # a float background: the whole frame in float
        return _over(rgba, bg.astype(np.float32) * 255.0)
    bg8 = bg
    # Only the avatar's box needs arithmetic; elsewhere alpha is 0 and the background shows as is.
    a = rgba[..., 3]
    rows, cols = np.flatnonzero(a.any(1)), np.flatnonzero(a.any(0))
    out = bg8.copy()
    if rows.size:
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        out[box] = _over(rgba[box], bg8[box])
    return out


def _over(rgba, bg):
    # In 0..255 units, in place: three passes over the frame instead of six.
    out = (1.0 - rgba[..., 3:4]) * bg
    out += rgba[..., :3] * 255.0
    out += 0.5
    np.clip(out, 0.0, 255.0, out=out)
    return out.astype(np.uint8)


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

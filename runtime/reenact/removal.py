"""Removing the original person from a video: masks, a median background, inpainting (numpy, OpenCV).

A person mask is (H, W) bool, True on the person. Masks come from the tracked body's silhouette
(dilated to cover hair and loose clothes) united with any masks the user gives: a folder of PNGs
(one per frame, sorted by name, non-zero = person) or a mask video (grey > 127 = person).

- Static camera: :class:`MedianBackground` sees every frame once and keeps, per pixel, a uniform
  random sample (reservoir sampling) of at most ``capacity`` values from the frames where that
  pixel was not masked; its per-pixel median is the background (a pixel seen unmasked in more
  than half of its samples comes back exactly, noise is averaged away). Pixels never seen
  unmasked are filled by OpenCV's Telea inpainting. Memory: capacity * H * W * 3 bytes
  (24 samples of 1280x720: 66 MB), whatever the video's length.
- Moving camera: each frame is inpainted on its own (:func:`inpaint`): fine for thin or small
  regions, a smooth smear over a large one; a clean plate from a video inpainting model
  (``--background``) is the better input there.
"""
from __future__ import annotations

import os

import numpy as np

from dwg.runtime.reenact.track import TrackError

# The most bytes MedianBackground may hold (its samples); above it, lower the capacity.
MAX_RESERVOIR_BYTES = 2 * 2**30
MAX_MASK_FILES = 1_000_000


def dilate(mask: np.ndarray, radius: int) -> np.ndarray:
    """(H, W) bool mask grown by ``radius`` pixels (an elliptical structuring element).

    Only the mask's bounding box grown by ``radius`` is dilated (the rest stays False): a person
    covers a fraction of the frame, and the cost grows with the area times the kernel's size."""
    import cv2

    mask = np.ascontiguousarray(mask, bool)
    if radius <= 0:
        return mask.copy()
    out = np.zeros(mask.shape, bool)
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if not rows.size:
        return out
    box = (slice(max(rows[0] - radius, 0), rows[-1] + radius + 1), slice(max(cols[0] - radius, 0), cols[-1] + radius + 1))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    grown = cv2.dilate(np.ascontiguousarray(mask[box]).view(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT,
                       borderValue=0)
    out[box] = grown.view(bool)
    return out


def inpaint(frame: np.ndarray, mask: np.ndarray, radius: int = 3, scale: int = 1) -> np.ndarray:
    """(H, W, 3) uint8 ``frame`` with the ``mask`` pixels filled by OpenCV's Telea inpainting.

    ``scale`` > 1 inpaints a ``scale`` times smaller copy and upsamples the fill into the mask only:
    Telea's cost grows with the masked area, and its fill of a large region is smooth anyway."""
    import cv2

    mask = np.asarray(mask, bool)
    frame = np.ascontiguousarray(frame, np.uint8)
    if not mask.any():
        return frame.copy()
    if scale <= 1:
        return cv2.inpaint(frame, mask.astype(np.uint8), radius, cv2.INPAINT_TELEA)
    H, W = mask.shape
    size = (max(1, W // scale), max(1, H // scale))
    small = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
    small_mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_AREA) > 0  # any coverage
    small_mask = dilate(small_mask, 1)  # the upsampled fill near the edge must not read masked pixels
    fill = cv2.resize(cv2.inpaint(small, small_mask.astype(np.uint8), radius, cv2.INPAINT_TELEA), (W, H),
                      interpolation=cv2.INTER_LINEAR)
    out = frame.copy()
    cv2.copyTo(fill, mask.view(np.uint8), out)  # out[mask] = fill[mask], without the gather and scatter
    return out


def check_mask(mask: np.ndarray, width: int, height: int, source: str, index: int) -> np.ndarray:
    """``mask`` as (H, W) bool, or TrackError naming ``source`` and frame ``index`` when its size differs."""
    mask = np.asarray(mask)
    if mask.shape[:2] != (height, width):
        raise TrackError(f"{source}: mask of frame {index}: size {mask.shape[1]}x{mask.shape[0]} differs from the "
                         f"video's {width}x{height}; give masks of the video's size")
    return mask.reshape(height, width, -1).any(-1) if mask.ndim == 3 else mask.astype(bool, copy=False)


class MedianBackground:
    """Per-pixel temporal median of unmasked samples, from a bounded per-pixel reservoir.

    add(frame, mask) once per frame (any order of frames; a mask True on the person), then
    background() -> ((H, W, 3) uint8 background, (H, W) bool never-seen pixels, which are inpainted).
    """

    def __init__(self, height: int, width: int, capacity: int = 24, seed: int = 0):
        if capacity < 1:
            raise ValueError(f"MedianBackground: capacity must be >= 1, got {capacity}")
        nbytes = int(capacity) * int(height) * int(width) * 3
        if nbytes > MAX_RESERVOIR_BYTES:
            raise ValueError(f"MedianBackground: {capacity} samples of {width}x{height} need {nbytes >> 20} MB; "
                             f"lower the capacity below {MAX_RESERVOIR_BYTES // (height * width * 3)}")
        self.height, self.width, self.capacity = int(height), int(width), int(capacity)
        self.samples = np.zeros((self.capacity, self.height * self.width, 3), np.uint8)
        self.count = np.zeros(self.height * self.width, np.int64)  # unmasked frames seen per pixel
        self.frames = 0
        self._rng = np.random.default_rng(seed)

    @property
    def nbytes(self) -> int:
        return self.samples.nbytes + self.count.nbytes

    def add(self, frame: np.ndarray, mask: np.ndarray) -> None:
        frame = np.ascontiguousarray(frame, np.uint8).reshape(-1, 3)
        mask = np.ascontiguousarray(mask, bool).reshape(-1)
        if frame.shape[0] != self.height * self.width or mask.shape[0] != frame.shape[0]:
            raise ValueError(f"MedianBackground.add: frame {frame.shape[0]} and mask {mask.shape[0]} pixels, "
                             f"expected {self.width}x{self.height}")
        _reservoir_add(self.samples, self.count, frame, mask, self._rng.random(frame.shape[0], dtype=np.float32))
        self.frames += 1

    def background(self, inpaint_radius: int = 3) -> tuple[np.ndarray, np.ndarray]:
        H, W = self.height, self.width
        out = np.zeros((H, W, 3), np.uint8)
        _reservoir_median(self.samples.reshape(self.capacity, H, W, 3), self.count.reshape(H, W), out)
        unseen = self.count.reshape(H, W) == 0
        if unseen.all():
            return out, unseen
        return inpaint(out, unseen, inpaint_radius), unseen


import numba  # noqa: E402  (kept next to the kernels it serves)


@numba.njit(cache=True)
def _reservoir_add(samples, count, frame, mask, r):
    """Reservoir sampling per pixel: the n-th unmasked sample (c = n - 1 before it) draws a uniform
    slot of 0..c and is kept when that slot is one of the K, i.e. with probability K / n."""
    K = samples.shape[0]
    for p in range(count.shape[0]):
        if mask[p]:
            continue
        c = count[p]
        slot = c if c < K else int(r[p] * (c + 1))
        if slot < K:
            for ch in range(3):
                samples[slot, p, ch] = frame[p, ch]
        count[p] = c + 1


@numba.njit(parallel=True, cache=True)
def _reservoir_median(samples, count, out):
    """out[i, j] = median of the min(count, K) held samples (the mean of the two middle ones, rounded)."""
    K, H, W = samples.shape[0], samples.shape[1], samples.shape[2]
    for i in numba.prange(H):
        buf = np.empty(K, np.uint8)
        for j in range(W):
            n = min(count[i, j], K)
            if n == 0:
                continue
            for ch in range(3):
                for k in range(n):  # insertion sort of at most K values
                    v = samples[k, i, j, ch]
                    m = k
                    while m > 0 and buf[m - 1] > v:
                        buf[m] = buf[m - 1]
                        m -= 1
                    buf[m] = v
                out[i, j, ch] = (np.int32(buf[(n - 1) // 2]) + np.int32(buf[n // 2]) + 1) // 2


def remove_person(frame: np.ndarray, mask: np.ndarray, background: np.ndarray | None = None,
                  inpaint_radius: int = 3, inpaint_scale: int = 1) -> np.ndarray:
    """``frame`` with the masked person replaced: by ``background`` (static camera) where given,
    else by per-frame inpainting (moving camera; see :func:`inpaint`). Unmasked pixels are the frame's own."""
    import cv2

    mask = np.ascontiguousarray(mask, bool)
    if background is None:
        return inpaint(frame, mask, inpaint_radius, inpaint_scale)
    out = np.array(frame, np.uint8, copy=True)
    # out[mask] = background[mask]; OpenCV's masked copy does it in one pass, without boolean indexing
    cv2.copyTo(np.ascontiguousarray(background, np.uint8), mask.view(np.uint8), out)
    return out


# --------------------------------------------------------------------------- mask sources

def read_mask_folder(folder, width: int, height: int):
    """Yield (H, W) bool masks from a folder of PNGs (sorted by name; non-zero = person)."""
    import cv2

    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise TrackError(f"{folder}: --masks: not a folder; pass a folder of PNG masks or a mask video")
    names = sorted(n for n in os.listdir(folder) if n.lower().endswith(".png"))
    if not names:
        raise TrackError(f"{folder}: --masks: holds no .png files; pass one mask PNG per frame")
    if len(names) > MAX_MASK_FILES:
        raise TrackError(f"{folder}: --masks: {len(names)} files exceed {MAX_MASK_FILES}; split the video")
    for i, n in enumerate(names):
        p = os.path.join(folder, n)
        m = cv2.imread(p, cv2.IMREAD_GRAYSCALE)
        if m is None:
            raise TrackError(f"{p}: --masks: not a readable PNG; re-export the mask")
        yield check_mask(m > 0, width, height, p, i)


def read_mask_video(path, width: int, height: int):
    """Yield (H, W) bool masks from a mask video (grey > 127 = person)."""
    from dwg.runtime.reenact.videoio import VideoReader

    with VideoReader(path, what="--masks") as reader:
        for i, frame in enumerate(reader):
            yield check_mask(frame.max(-1) > 127, width, height, os.fspath(path), i)

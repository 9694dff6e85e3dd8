"""COCO run-length encoded masks (numpy only; pycocotools is not needed).

A COCO RLE is ``{"size": [height, width], "counts": ...}``: alternating run lengths of 0s and 1s
(starting with 0s) over the mask in column-major order (down the first column, then the next).
``counts`` is either a list of ints or the compressed string of pycocotools' ``rleToString``: each
count, minus the count two before it from the fourth on, in 5-bit groups, least significant first,
each group + 48 as one character, bit 0x20 meaning "more groups follow" and bit 0x10 of the last
group the sign.

TRAM's ``masks.npy`` holds one such RLE per video frame, all people of the frame in one mask: its
``detect_segment_track`` (lib/pipeline/tools.py) encodes each frame's summed SAM masks with
pycocotools (``counts`` as bytes) and ``scripts/estimate_camera.py`` saves
``np.array(masks_, dtype=object)`` with ``np.save``, i.e. a pickle of a 1-d object array of dicts
after the ``.npy`` header. That pickle is read by the restricted unpickler
(:func:`dwg.runtime.readers.safepickle.load_pickled_npy`), never by ``np.load(allow_pickle=True)``.
"""
from __future__ import annotations

import numpy as np

from dwg.runtime.reenact.track import TrackError

# Largest mask decoded (pixels): 8K UHD.
MAX_MASK_PIXELS = 7680 * 4320


def rle_counts(counts) -> np.ndarray:
    """(n,) int64 run lengths of ``counts``: a list of ints, or pycocotools' compressed string / bytes."""
    if isinstance(counts, (bytes, bytearray)):
        counts = counts.decode("ascii")
    if not isinstance(counts, str):
        c = np.asarray(counts)
        if c.ndim != 1 or (c.size and c.dtype.kind not in "iu"):
            raise ValueError(f"counts: expected a list of whole numbers or a string, got {c.dtype} {c.shape}")
        return c.astype(np.int64)
    out = []
    p, n = 0, len(counts)
    while p < n:
        x, k, more = 0, 0, True
        while more:
            if p >= n:
                raise ValueError("counts: the string ends inside a number")
            c = ord(counts[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"counts: character {counts[p]!r} is not part of a COCO RLE string")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and (c & 0x10):
                x |= -1 << (5 * k)
        if len(out) > 2:
            x += out[-2]
        out.append(x)
    return np.asarray(out, np.int64)


def decode_rle(rle) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE dict (see the module docstring); ValueError when malformed."""
    if not isinstance(rle, dict) or "size" not in rle or "counts" not in rle:
        raise ValueError("expected a COCO RLE dict with 'size' and 'counts'")
    size = np.asarray(rle["size"])
    if size.shape != (2,) or size.dtype.kind not in "iu" or size.min() < 0:
        raise ValueError(f"size: expected [height, width], got {rle['size']!r}")
    h, w = int(size[0]), int(size[1])
    if h * w > MAX_MASK_PIXELS:
        raise ValueError(f"size: {w}x{h} is larger than a mask can be")
    counts = rle_counts(rle["counts"])
    if (counts < 0).any() or int(counts.sum()) != h * w:
        raise ValueError(f"counts: runs add up to {int(counts.sum())} (or are negative), not {h}x{w} = {h * w}")
    values = np.zeros(counts.size, bool)
    values[1::2] = True
    return np.repeat(values, counts).reshape(w, h).T


def read_rle_masks(path, width: int, height: int):
    """Yield (H, W) bool masks from TRAM's ``masks.npy``: an object array of one COCO RLE dict per frame
    (a list of dicts for one frame is united), or a (T, H, W) boolean array. Read without running code."""
    import os

    from dwg.runtime.readers.safepickle import load_pickled_npy, npy_holds_objects
    from dwg.runtime.reenact.removal import check_mask

    path = os.fspath(path)
    if npy_holds_objects(path):
        data = load_pickled_npy(path, object_arrays=True)
    else:
        try:
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise TrackError.at(path, "--masks", f"not a readable .npy ({type(e).__name__})",
                                "pass TRAM's masks.npy, a PNG folder or a mask video") from None
    if isinstance(data, np.ndarray) and data.dtype != object:
        if data.ndim != 3:
            raise TrackError.at(path, "--masks", f"array of shape {data.shape} is not (frames, H, W)",
                                "pass one mask per frame")
        for i in range(data.shape[0]):
            yield check_mask(np.asarray(data[i]) != 0, width, height, path, i)
        return
    frames = list(data) if isinstance(data, (list, tuple, np.ndarray)) else None
    if frames is None:
        raise TrackError.at(path, "--masks", f"holds a {type(data).__name__}, not per-frame masks",
                            "pass TRAM's masks.npy")
    for i, item in enumerate(frames):
        parts = item if isinstance(item, (list, tuple)) else [item]
        mask = np.zeros((height, width), bool)
        for rle in parts:
            try:
                m = decode_rle(rle)
            except ValueError as e:
                raise TrackError.at(path, f"masks[{i}]", f"not a COCO RLE ({e})", "pass TRAM's masks.npy") from None
            mask |= check_mask(m, width, height, path, i)
        yield mask

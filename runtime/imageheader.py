"""Image sizes from file headers, read before any pixel is decoded (decompression bombs).

A 30 kB PNG can declare 50000 x 50000 pixels; OpenCV would allocate 7.5 GB to decode it. Readers of
user images call :func:`check_image_size` first. PNG and JPEG only (what the tools document).
"""
from __future__ import annotations

import os
import struct

from dwg.usd.errors import DwgError

MAX_IMAGE_PIXELS = 8192 * 8192
_PNG = b"\x89PNG\r\n\x1a\n"
_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_size(path) -> tuple[int, int] | None:
    """(width, height) declared by a PNG or JPEG header; None when the header is not one of those."""
    with open(path, "rb") as f:
        head = f.read(24)
        if head[:8] == _PNG and head[12:16] == b"IHDR":
            return struct.unpack(">II", head[16:24])
        if head[:2] != b"\xff\xd8":
            return None
        f.seek(2)
        for _ in range(10_000):  # markers before the frame header; bounded
            b = f.read(4)
            if len(b) < 4 or b[0] != 0xFF:
                return None
            marker, length = b[1], struct.unpack(">H", b[2:4])[0]
            if marker in _SOF:
                sof = f.read(5)
                if len(sof) < 5:
                    return None
                h, w = struct.unpack(">HH", sof[1:5])
                return w, h
            f.seek(length - 2, os.SEEK_CUR)
    return None


def check_image_size(path, field: str, error: type = DwgError, max_pixels: int = MAX_IMAGE_PIXELS) -> tuple[int, int]:
    """The image's (width, height) from its header; ``error`` if it is not a PNG/JPEG or too large."""
    try:
        size = image_size(path)
    except OSError as e:
        raise error.at(path, field, f"cannot be read ({e.strerror})", "pass a PNG or JPEG image") from None
    if size is None:
        raise error.at(path, field, "not a PNG or JPEG image", "pass a PNG or JPEG image")
    w, h = size
    if w <= 0 or h <= 0 or w * h > max_pixels:
        raise error.at(path, field, f"declares {w}x{h} pixels (at most {max_pixels})", "pass a smaller image")
    return w, h

"""Frame sinks for the player: H.264 .mp4 through PyAV, or a PNG sequence (both atomic).

OpenCV's wheels cannot encode H.264; PyAV's wheels bundle an ffmpeg with libx264 (REFERENCE 7).
Each sink writes under a temporary name beside the target and renames it on ``close()``; leaving
the ``with`` block through an exception deletes the partial output instead.
Frames are (H, W, 3) uint8 RGB.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from fractions import Fraction

import numpy as np

from dwg.usd.asset import publish
from dwg.usd.errors import DwgError


class VideoError(DwgError):
    """The output cannot be written (the message names the path and the fix)."""


def _check_dir(path: str, what: str) -> str:
    out_dir = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(out_dir):
        raise VideoError(f"{path}: {what}: folder {out_dir} does not exist; create it or choose another path")
    if not os.access(out_dir, os.W_OK):
        raise VideoError(f"{path}: {what}: folder {out_dir} is not writable; choose another path")
    return out_dir


class _Sink:
    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


class Mp4Writer(_Sink):
    """H.264 (libx264, yuv420p) mp4 writer. Width and height must be even (4:2:0 chroma)."""

    def __init__(self, path, width: int, height: int, fps: float, crf: int = 18):
        import av

        self.path = os.fspath(path)
        if width % 2 or height % 2:
            raise VideoError(f"{self.path}: size: H.264 needs an even width and height, got {width}x{height}; "
                             "pass an even --size")
        if os.path.isdir(self.path):
            raise VideoError(f"{self.path}: output path: is a folder; name the .mp4 file to write")
        out_dir = _check_dir(self.path, "output path")
        try:  # os.access can say yes where creating a file still fails (e.g. /proc, a read-only mount)
            fd, self._tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".mp4", dir=out_dir)
        except OSError as e:
            raise VideoError(f"{self.path}: output path: cannot create a file in {out_dir} ({e.strerror}); "
                             "choose another path") from None
        os.close(fd)
        self.frames = 0
        try:
            self._container = av.open(self._tmp, mode="w", format="mp4")
            rate = Fraction(fps).limit_denominator(1001)
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height = int(width), int(height)
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(crf), "preset": "veryfast"}
        except Exception:
            os.unlink(self._tmp)
            raise

    def write(self, frame: np.ndarray) -> None:
        import av

        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self._stream.encode(vf):
            self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()
        publish(self._tmp, self.path)

    def abort(self) -> None:
        try:
            self._container.close()
        except Exception:  # the container may be half written; the file is removed either way
            pass
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)


class PngWriter(_Sink):
    """A folder of frame_000000.png ... written to a temporary folder and renamed into place."""

    def __init__(self, folder):
        self.path = os.fspath(folder)
        if os.path.exists(self.path) and (not os.path.isdir(self.path) or os.listdir(self.path)):
            raise VideoError(f"{self.path}: --png-dir: exists and is not an empty folder; choose a new folder")
        out_dir = _check_dir(self.path.rstrip("/") or self.path, "--png-dir")
        try:
            self._tmp = tempfile.mkdtemp(prefix=".tmp-png-", dir=out_dir)
        except OSError as e:
            raise VideoError(f"{self.path}: --png-dir: cannot create a folder in {out_dir} ({e.strerror}); "
                             "choose another path") from None
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        import cv2

        bgr = np.ascontiguousarray(np.asarray(frame, np.uint8)[..., ::-1])
        if not cv2.imwrite(os.path.join(self._tmp, f"frame_{self.frames:06d}.png"), bgr):
            raise VideoError(f"{self.path}: --png-dir: could not write frame {self.frames}; check free space")
        self.frames += 1

    def close(self) -> None:
        if os.path.isdir(self.path):
            os.rmdir(self.path)  # empty, checked above
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        shutil.rmtree(self._tmp, ignore_errors=True)

"""Frame sinks for the player: H.264 .mp4 through PyAV, or a PNG sequence (both atomic).

OpenCV's pip wheels are built without an H.264 encoder; PyAV's binary wheels bundle their own ffmpeg
build, which includes libx264. Each sink writes through :func:`dwg.usd.atomic_output` (or
``atomic_output_dir``): a temporary name beside the target, renamed on ``close()``; leaving the
``with`` block through any exception deletes the partial output instead.
Frames are (H, W, 3) uint8 RGB.
"""
from __future__ import annotations

import contextlib
import os
from fractions import Fraction

import numpy as np

from dwg.usd.errors import DwgError
from dwg.usd.files import atomic_output, atomic_output_dir, write_failure


class VideoError(DwgError):
    """The output cannot be written (the message names the path and the fix)."""


class _Aborted(Exception):
    """Thrown into the output's context manager so that it removes the temporary."""


class _Sink:
    """Holds an open :func:`atomic_output` context: ``close()`` publishes it, ``abort()`` removes it."""

    _output = None

    def _open(self, output):
        self._output = output
        return output.__enter__()

    def _publish(self) -> None:
        output, self._output = self._output, None
        output.__exit__(None, None, None)

    def _discard(self) -> None:
        output, self._output = self._output, None
        if output is not None:
            output.__exit__(_Aborted, _Aborted(), None)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.close()
            except BaseException:
                self.abort()
                raise
        else:
            self.abort()
        return False


# The RGB -> YUV conversion the writer does (swscale, on each frame) and the tags it writes in the
# colr box: BT.709 primaries, transfer and matrix, limited ("tv"/MPEG) range, the web's default for
# untagged video too. ffmpeg's enum values: AVCOL_PRI_BT709 = AVCOL_TRC_BT709 = AVCOL_SPC_BT709 = 1,
# AVCOL_RANGE_MPEG = 1.
COLOURSPACE, COLOUR_RANGE = "ITU709", "MPEG"
COLOUR_TAGS = {"color_primaries": 1, "color_trc": 1, "colorspace": 1, "color_range": 1}


class Mp4Writer(_Sink):
    """H.264 (libx264, yuv420p) mp4 writer. Width and height must be even (4:2:0 chroma).

    For the web: the index (moov) comes before the data (``movflags=faststart``) so a browser can
    start playing before the download ends, and the colour tags match the conversion used
    (:data:`COLOURSPACE`, :data:`COLOUR_RANGE`).
    """

    def __init__(self, path, width: int, height: int, fps: float, crf: int = 18, *, inputs=()):
        import av

        self.path = os.fspath(path)
        if width % 2 or height % 2:
            raise VideoError(f"{self.path}: size: H.264 needs an even width and height, got {width}x{height}; "
                             "pass an even --size")
        self._tmp = self._open(atomic_output(self.path, inputs=inputs, suffix=".mp4", error=VideoError))
        self.frames = 0
        try:
            self._container = av.open(self._tmp, mode="w", format="mp4", options={"movflags": "+faststart"})
            rate = Fraction(fps).limit_denominator(1001)
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height = int(width), int(height)
            self._stream.pix_fmt = "yuv420p"
            self._stream.options = {"crf": str(crf), "preset": "veryfast"}
            for k, v in COLOUR_TAGS.items():
                setattr(self._stream.codec_context, k, v)
        except Exception:
            self._discard()
            raise

    def write(self, frame: np.ndarray) -> None:
        import av

        frame = np.ascontiguousarray(frame, dtype=np.uint8)
        vf = av.VideoFrame.from_ndarray(frame, format="rgb24").reformat(
            format="yuv420p", dst_colorspace=COLOURSPACE, dst_color_range=COLOUR_RANGE)
        with self._disk_errors():
            for packet in self._stream.encode(vf):
                self._container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        with self._disk_errors():
            for packet in self._stream.encode():
                self._container.mux(packet)
            self._container.close()
        self._publish()

    @contextlib.contextmanager
    def _disk_errors(self):
        """ffmpeg's write failures (full disk, file too large) as one VideoError; the caller aborts."""
        try:
            yield
        except OSError as e:
            failure = write_failure(e, self.path, "-o/--output", VideoError)
            if failure is None:
                raise
            raise failure from None

    def abort(self) -> None:
        try:
            self._container.close()
        except Exception:  # the container may be half written; the file is removed either way
            pass
        self._discard()


class PngWriter(_Sink):
    """A folder of frame_000000.png ... written to a temporary folder and renamed into place."""

    def __init__(self, folder, *, inputs=()):
        self.path = os.fspath(folder)
        self._tmp = self._open(atomic_output_dir(self.path, field="--png-dir", inputs=inputs, error=VideoError))
        self.frames = 0

    def write(self, frame: np.ndarray) -> None:
        import cv2

        bgr = np.ascontiguousarray(np.asarray(frame, np.uint8)[..., ::-1])
        ok, png = cv2.imencode(".png", bgr)
        if not ok:
            raise VideoError(f"{self.path}: --png-dir: could not encode frame {self.frames}")
        # Written here, not by cv2.imwrite: OpenCV does not report a short write (a full disk).
        try:
            with open(os.path.join(self._tmp, f"frame_{self.frames:06d}.png"), "wb") as f:
                f.write(png.tobytes())
        except OSError as e:
            failure = write_failure(e, self.path, "--png-dir", VideoError)
            if failure is None:
                raise
            raise failure from None
        self.frames += 1

    def close(self) -> None:
        self._publish()

    def abort(self) -> None:
        self._discard()

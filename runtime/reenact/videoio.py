"""Video in and out for reenactment (PyAV): stream a source video's frames, keep its frame rate,
copy its audio stream into the output, and make any frame size fit H.264's even sizes.

:class:`VideoReader` decodes one frame at a time (memory flat in the video's length).
:class:`AudioMp4Writer` is dwg's :class:`~dwg.runtime.video.Mp4Writer` (H.264, yuv420p, written
atomically) that also copies the source's first audio stream packet by packet, without re-encoding,
trimmed to the written frames' time span and interleaved as frames arrive.
H.264 4:2:0 needs an even width and height: :func:`even_size` / :func:`fit_even` pad (repeat the
last column or row) or crop one pixel, and say so in a note for the user.
"""
from __future__ import annotations

import os
from fractions import Fraction

import numpy as np

from dwg.runtime.video import Mp4Writer, VideoError

# Largest frame decoded (pixels): 8K UHD.
MAX_PIXELS = 7680 * 4320


class VideoReader:
    """Frames of a video file as (H, W, 3) uint8 RGB, decoded as they are iterated.

    width, height: frame size; fps: the video stream's average rate (a Fraction, e.g. 30000/1001);
    num_frames: the container's frame count (None if it does not say); has_audio;
    start_time: the video stream's first timestamp in seconds (audio is aligned to it).
    ``what`` names the argument in messages (e.g. "VIDEO", "--background").
    """

    def __init__(self, path, what: str = "VIDEO"):
        import av

        self.path, self.what = os.fspath(path), what
        if not os.path.isfile(self.path):
            raise VideoError(f"{self.path}: {what}: does not exist; pass a video file")
        try:
            self._container = av.open(self.path)
        except (av.error.FFmpegError, OSError, UnicodeDecodeError) as e:
            raise VideoError(f"{self.path}: {what}: not a readable video ({type(e).__name__}); "
                             "pass an .mp4/.mov/.mkv/... file") from None
        try:
            if not self._container.streams.video:
                raise VideoError(f"{self.path}: {what}: has no video stream; pass a video file")
            self._stream = self._container.streams.video[0]
            self._stream.thread_type = "AUTO"
            cc = self._stream.codec_context
            self.width, self.height = int(cc.width), int(cc.height)
            if self.width <= 0 or self.height <= 0 or self.width * self.height > MAX_PIXELS:
                raise VideoError(f"{self.path}: {what}: frame size {self.width}x{self.height} is not between 1x1 "
                                 f"and {MAX_PIXELS} pixels; pass a smaller video")
            rate = self._stream.average_rate or self._stream.guessed_rate
            if not rate or rate <= 0:
                raise VideoError(f"{self.path}: {what}: no frame rate in the stream; re-mux the video with one")
            self.fps = Fraction(rate)
            self.num_frames = int(self._stream.frames) or None
            self.has_audio = bool(self._container.streams.audio)
            st = self._stream.start_time
            self.start_time = float(st * self._stream.time_base) if st is not None else 0.0
        except BaseException:
            self._container.close()
            raise

    def __iter__(self):
        import av

        i = 0
        try:
            for frame in self._container.decode(self._stream):
                yield frame.to_ndarray(format="rgb24")
                i += 1
        except av.error.FFmpegError as e:
            raise VideoError(f"{self.path}: {self.what}: decoding failed at frame {i} ({type(e).__name__}); "
                             "re-encode the video") from None

    def close(self) -> None:
        self._container.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def even_size(width: int, height: int, mode: str = "pad") -> tuple[int, int, str | None]:
    """(width, height) made even for H.264 by padding or cropping one pixel, and a note when changed."""
    if mode not in ("pad", "crop"):
        raise ValueError(f"even_size: mode must be 'pad' or 'crop', got {mode!r}")
    step = 1 if mode == "pad" else -1
    w = width + step * (width % 2)
    h = height + step * (height % 2)
    if (w, h) == (width, height):
        return w, h, None
    how = "padded (last column/row repeated)" if mode == "pad" else "cropped (last column/row dropped)"
    return w, h, f"{width}x{height} is odd for H.264 (4:2:0 chroma): {how} to {w}x{h}"


def fit_even(frame: np.ndarray, mode: str = "pad") -> np.ndarray:
    """``frame`` (H, W, C) padded or cropped to the :func:`even_size` of its size."""
    h, w = frame.shape[:2]
    W, H, note = even_size(w, h, mode)
    if note is None:
        return frame
    if mode == "crop":
        return np.ascontiguousarray(frame[:H, :W])
    return np.pad(frame, ((0, H - h), (0, W - w)) + ((0, 0),) * (frame.ndim - 2), mode="edge")


class AudioMp4Writer(Mp4Writer):
    """Mp4Writer that also copies the first audio stream of ``audio_from`` (packets, no re-encode).

    ``audio_start``: seconds into the source's timeline where the output's first frame sits (the
    source video's start_time plus the first frame's time, for --start); audio before it and after
    the last written frame is left out. Without ``audio_from`` (or when it has no audio) it is a
    plain Mp4Writer.
    """

    def __init__(self, path, width: int, height: int, fps, audio_from=None, audio_start: float = 0.0,
                 crf: int = 18):
        import av

        super().__init__(path, width, height, fps, crf)
        self._rate = Fraction(fps).limit_denominator(1001)  # the rate Mp4Writer gives the stream
        self._src = self._packets = self._pending = None
        self._audio_start = float(audio_start)
        if audio_from is None:
            return
        try:
            self._src = av.open(os.fspath(audio_from))
            if not self._src.streams.audio:
                self._src.close()
                self._src = None
                return
            a = self._in_audio = self._src.streams.audio[0]
            self._out_audio = self._container.add_stream_from_template(a)
            self._packets = self._src.demux(a)
            self._offset = round(self._audio_start / a.time_base)
        except (av.error.FFmpegError, OSError) as e:
            self.abort()
            raise VideoError(f"{audio_from}: audio: cannot be copied ({type(e).__name__}); "
                             "re-mux the source or drop its audio") from None
        except BaseException:
            self.abort()
            raise

    def _pump(self, until: float) -> None:
        """Mux the source's audio packets that start before ``until`` seconds of output time."""
        if self._packets is None:
            return
        tb = self._in_audio.time_base
        while True:
            if self._pending is None:
                try:
                    p = next(self._packets)
                except StopIteration:
                    self._packets = None
                    return
                if p.pts is None or p.size == 0:  # the demuxer's end-of-stream marker
                    continue
                if p.pts + (p.duration or 0) < self._offset:  # ends before the first frame (an
                    continue  # encoder's priming packet before 0 is kept: it ends after it)
                p.pts -= self._offset
                p.dts = p.pts if p.dts is None else p.dts - self._offset
                self._pending = p
            if float(self._pending.pts * tb) >= until:
                return
            self._pending.stream = self._out_audio
            self._container.mux(self._pending)
            self._pending = None

    def write(self, frame: np.ndarray) -> None:
        super().write(frame)
        self._pump(float(self.frames / self._rate))

    def close(self) -> None:
        self._pump(float(self.frames / self._rate))
        self._packets = self._pending = None
        if self._src is not None:
            self._src.close()
            self._src = None
        super().close()

    def abort(self) -> None:
        if self._src is not None:
            self._src.close()
            self._src = None
        super().abort()

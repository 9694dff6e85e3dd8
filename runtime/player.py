"""Play an avatar along a motion: pose it a chunk of frames at a time, render and composite each
frame, hand it to sinks. ``dwg-play`` is this module behind a command line.

    from dwg.runtime.avatar import Avatar
    from dwg.runtime.motion import load_motion, resample
    from dwg.runtime.player import front_cameras, play
    from dwg.runtime.video import Mp4Writer

    avatar = Avatar.load("avatar.usdz")
    motion = resample(load_motion("walk.npz"), 30.0)
    stats = play(avatar, motion, front_cameras(avatar, 512), (1.0, 1.0, 1.0),
                 [Mp4Writer("out.mp4", 512, 512, 30.0)])

Arguments shared by :func:`play` and :func:`render_frames`:

- ``cameras``: an iterable of :class:`~dwg.runtime.cameras.Camera`, one per frame (a list, or an
  endless iterator such as :func:`front_cameras`), or a callable ``(frame_index, joints) -> Camera``
  for cameras that follow the body; ``joints`` (144, 3) float32 are that frame's posed SMPL-X
  output joints in world space (joint 0 the pelvis).
- ``backgrounds``: one colour (3,) RGB in [0, 1] behind every frame, or an iterable of (H, W, 3)
  float images in [0, 1], one per frame at the camera's size; an image is composited as
  ``rgb + (1 - alpha) * image`` with the avatar premultiplied on black.
- Frames are (H, W, 3) uint8 RGB. The motion is posed ``chunk`` frames per graph call and each
  frame is rendered when it is asked for, so memory stays flat however long the motion is.
- Cameras and backgrounds are drawn one per frame, in step with the frames; too few of either
  (or a wrong size or type) raises ValueError / TypeError naming the argument and the frame.
"""
from __future__ import annotations

import itertools
import numbers
import time
from typing import Callable, Iterable, Iterator, Union

import numpy as np

from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES
from dwg.runtime.pipeline import SinkThread, prefetched

WHITE = (1.0, 1.0, 1.0)
_END = object()  # what next() returns when cameras or backgrounds run out
# The Avatar.timings stages one run adds to (seconds).
STAGES = ("deformation", "skinning", "splat")

Cameras = Union[Iterable[Camera], Callable[[int, np.ndarray], Camera]]


def render_frames(avatar, motion, cameras: Cameras, backgrounds=WHITE, *, chunk: int = 8,
                  max_frames: int | None = None, rgba: bool = False, betas=None,
                  pose_ahead: int = 0) -> Iterator[np.ndarray]:
    """Yield the composited frames of ``motion`` played by ``avatar`` (see the module docstring).

    avatar: a :class:`~dwg.runtime.avatar.Avatar`; motion: a :class:`~dwg.runtime.motion.Motion`
    already at the output frame rate; max_frames: stop after this many (default: all).
    rgba: yield each frame's (H, W, 4) float32 render on black (RGB premultiplied by alpha) and
    leave compositing to the caller (``backgrounds`` is then not used; dwg.runtime.reenact does this).
    betas: shape coefficients for :meth:`Avatar.pose`, (B,) for every frame or a callable
    frame index -> (B,) (None: the avatar's own shape).
    pose_ahead: pose up to this many chunks ahead on a worker thread while frames render (the
    same frames; motion.params and Avatar.pose then run on that thread); 0 poses a chunk only
    when its first frame is asked for.
    The arguments are checked here, before the first frame; the frames come lazily.
    """
    n = _frame_count(motion, max_frames)
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: {chunk!r} must be a positive whole number of frames")
    if int(pose_ahead) != pose_ahead or pose_ahead < 0:
        raise ValueError(f"pose_ahead: {pose_ahead!r} must be a whole number of chunks >= 0")
    camera_at = _camera_source(cameras, n)
    colour, images = _background_source(backgrounds, n)
    betas_at = _betas_source(avatar, betas)
    chunks = _posed_chunks(avatar, motion, n, int(chunk), betas_at)
    if pose_ahead:
        chunks = prefetched(chunks, int(pose_ahead))
    return _frames(avatar, chunks, n, camera_at, colour, None if rgba else images, rgba)


def play(avatar, motion, cameras: Cameras, backgrounds=WHITE, sinks: Iterable = (), *, chunk: int = 8,
         max_frames: int | None = None, on_frame: Callable[[int], None] | None = None, betas=None,
         pose_ahead: int = 0, encode_ahead: int = 0) -> dict:
    """Play ``motion`` into every sink; return seconds per stage and the frame count.

    sinks: objects with ``write(rgb)`` ((H, W, 3) uint8), ``close()`` and ``abort()``, such as
    ``dwg.runtime.video.Mp4Writer`` / ``PngWriter``: each gets every frame, then ``close()``; on any
    error (or KeyboardInterrupt) every sink gets ``abort()`` instead and the error propagates.
    on_frame: called with the frame index once that frame has reached the sinks (progress bars).
    betas: as for :func:`render_frames`.
    pose_ahead: chunks posed ahead on a worker thread (see :func:`render_frames`); encode_ahead:
    frames queued for the sinks, which then write (and on_frame runs) on a thread of their own.
    Both default to 0, the sequential loop on the calling thread (an embedding app keeps its
    threads); ``dwg-play`` passes pose_ahead=1, encode_ahead=2, which overlap the stages (faster on
    this project's 2-core machine too once posing got cheap). The frames and their order are the
    same either way.
    Returns {"deformation", "skinning", "splat", "encode": seconds this run spent in each,
    "frames": frames written}; "encode" is the time inside the sinks' write and close.
    """
    before = {k: avatar.timings[k] for k in STAGES}
    encode, frames = to_sinks(lambda: render_frames(avatar, motion, cameras, backgrounds, chunk=chunk,
                                                    max_frames=max_frames, betas=betas, pose_ahead=pose_ahead),
                              sinks, on_frame, encode_ahead=encode_ahead)
    stats = {k: avatar.timings[k] - before[k] for k in STAGES}
    stats.update(encode=encode, frames=frames)
    return stats


def to_sinks(frames: Callable[[], Iterable[np.ndarray]], sinks: Iterable = (), on_frame=None,
             encode_ahead: int = 0) -> tuple[float, int]:
    """Write every frame of ``frames()`` to every sink, then close them; on any error (the argument
    checks ``frames()`` makes included) abort them all and re-raise. Returns (seconds inside the
    sinks, frames written). The loop :func:`play` and ``dwg.runtime.scene.Scene.play`` share.
    encode_ahead: frames queued for the sinks, which then write (and on_frame runs) on a thread of
    their own (``dwg.runtime.pipeline.SinkThread``); 0: on the calling thread."""
    sinks = list(sinks)
    if int(encode_ahead) != encode_ahead or encode_ahead < 0:
        raise ValueError(f"encode_ahead: {encode_ahead!r} must be a whole number of frames >= 0")
    if encode_ahead:
        return _to_sinks_threaded(frames, sinks, on_frame, int(encode_ahead))
    encode, count = 0.0, 0
    try:
        for rgb in frames():
            t = time.perf_counter()
            for s in sinks:
                s.write(rgb)
            encode += time.perf_counter() - t
            if on_frame is not None:
                on_frame(count)
            count += 1
        t = time.perf_counter()
        for s in sinks:
            s.close()
        encode += time.perf_counter() - t
    except BaseException:
        for s in sinks:
            s.abort()
        raise
    return encode, count


# --------------------------------------------------------------------------- camera paths


def motion_anchor(avatar, motion) -> np.ndarray:
    """(3,) where ``motion`` puts the body at its first frame, relative to the canonical body: the
    posed pelvis minus the rest pelvis (the root turns about the pelvis, so that is the first
    frame's ``transl``). A motion with its floor at 0 (AMASS) lifts the body by about a metre;
    cameras anchored here keep it in the picture."""
    return avatar.motion_params(motion, 0, 1)["transl"][0].astype(np.float64)


def front_cameras(avatar, size: int, fovy_deg: float = 30.0, anchor=None) -> Iterator[Camera]:
    """The avatar's front camera (on +Z, framing the canonical body's height), moved by ``anchor``
    (3,) (see :func:`motion_anchor`; default none), every frame."""
    target, dist, K = _framing(avatar, size, fovy_deg, anchor)
    return itertools.repeat(Camera(look_at(target + np.array([0.0, 0.0, dist]), target), K, size, size))


def circling_cameras(avatar, num_frames: int, size: int, fovy_deg: float = 30.0, anchor=None) -> list[Camera]:
    """``num_frames`` cameras making one turn about the vertical axis through the canonical body's
    centre (moved by ``anchor``), starting at the front camera and keeping its distance (frame k at
    angle 2 pi k / n)."""
    target, dist, K = _framing(avatar, size, fovy_deg, anchor)
    cams = []
    for frame in range(num_frames):
        a = 2 * np.pi * frame / max(num_frames, 1)
        eye = target + dist * np.array([np.sin(a), 0.0, np.cos(a)])
        cams.append(Camera(look_at(eye, target), K, size, size))
    return cams


def following_camera(avatar, size: int, fovy_deg: float = 30.0, anchor=None) -> Callable[[int, np.ndarray], Camera]:
    """A front camera that tracks the pelvis (joint 0) sideways and in depth (its height stays at
    ``anchor``'s), as the ``cameras`` callable ``(frame_index, joints (144, 3)) -> Camera``."""
    target, dist, K = _framing(avatar, size, fovy_deg, anchor)
    origin = avatar.asset.skeleton.rest_joints[0] + (np.zeros(3) if anchor is None else np.asarray(anchor))

    def camera(frame: int, joints: np.ndarray) -> Camera:
        shift = joints[0] - origin
        tgt = target + np.array([shift[0], 0.0, shift[2]])
        return Camera(look_at(tgt + np.array([0.0, 0.0, dist]), tgt), K, size, size)

    return camera


def face_camera(size: int, fovy_deg: float = 20.0, height: float = 0.32) -> Callable[[int, np.ndarray], Camera]:
    """A camera framing the head (``height`` metres of it) from in front of the face, following it:
    the ``cameras`` callable ``(frame_index, joints (144, 3)) -> Camera``. It looks at the middle of
    the jaw and eye joints along the face's horizontal facing direction (left eye minus right eye,
    crossed with up), so it stays in front of a face that turns or walks."""
    K = intrinsics(fovy_deg, size, size)
    dist = 0.5 * height / np.tan(0.5 * np.radians(fovy_deg))
    jaw, leye, reye = (SMPLX_JOINT_NAMES.index(n) for n in ("jaw", "left_eye", "right_eye"))

    def camera(frame: int, joints: np.ndarray) -> Camera:
        target = joints[[jaw, leye, reye]].astype(np.float64).mean(0)
        across = (joints[leye] - joints[reye]).astype(np.float64)
        forward = np.cross(across, [0.0, 1.0, 0.0])
        n = np.linalg.norm(forward)
        forward = forward / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])
        return Camera(look_at(target + dist * forward, target), K, size, size)

    return camera


def _framing(avatar, size, fovy_deg, anchor=None):
    """Centre of the canonical body's box moved by ``anchor``, the front camera's distance to the
    box centre, and K."""
    lo, hi = avatar.bounds
    centre = 0.5 * (lo + hi)
    dist = float(np.linalg.norm(avatar.front_camera(size, fovy_deg).centre - centre))
    target = centre if anchor is None else centre + np.asarray(anchor, np.float64)
    return target, dist, intrinsics(fovy_deg, size, size)


# --------------------------------------------------------------------------- the loop and its checks


def _to_sinks_threaded(frames_fn, sinks, on_frame, depth):
    """:func:`to_sinks` with the sinks on their own thread: this one renders (or waits for the
    posing thread), the sink thread writes the frame before."""
    writer = frames = None
    try:
        frames = frames_fn()
        writer = SinkThread(sinks, depth, on_frame)
        for rgb in frames:
            writer.put(rgb)
        writer.finish()
    except BaseException:
        if frames is not None and hasattr(frames, "close"):
            frames.close()  # stops a posing thread
        if writer is not None:
            writer.abandon()  # the frames rendered before the error still reach the sinks
        for s in sinks:
            s.abort()
        raise
    return writer.encode, writer.written


def _betas_source(avatar, betas):
    """(start, stop) -> (F, B) shape coefficients for those frames, or None; checked on frame 0."""
    if betas is None:
        return lambda start, stop: None
    if callable(betas):
        def at(start, stop):
            return np.stack([np.asarray(betas(i), np.float32) for i in range(start, stop)])
    else:
        fixed = np.asarray(betas, np.float32)
        if fixed.ndim != 1:
            raise ValueError(f"betas: expected (B,) or a callable frame -> (B,), got shape {fixed.shape}")

        def at(start, stop):
            return fixed
    avatar._betas(at(0, 1), 1)  # raises ValueError naming the problem before any frame
    return at


def _posed_chunks(avatar, motion, n, chunk, betas_at):
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        # Rendering reads no body mesh: the skinning graph leaves it out.
        params = avatar.motion_params(motion, start, stop)
        yield start, stop, avatar.pose(params, betas=betas_at(start, stop), body=False)


def _frames(avatar, chunks, n, camera_at, colour, images, rgba=False):
    try:
        for start, stop, posed in chunks:
            for f in range(stop - start):
                cam = camera_at(start + f, posed.joints[f])
                if rgba:
                    yield avatar.render_rgba(posed, f, cam)
                elif images is None:
                    yield avatar.render(posed, f, cam, background=colour)
                else:
                    yield avatar.render(posed, f, cam, image=_image(next(images, _END), start + f, n, cam))
    finally:
        chunks.close()  # a posing thread stops with the frames


def _frame_count(motion, max_frames):
    n = int(motion.num_frames)
    if max_frames is None:
        return n
    if int(max_frames) != max_frames or max_frames < 1:
        raise ValueError(f"max_frames: {max_frames!r} must be a positive whole number of frames (or None)")
    return min(n, int(max_frames))


def _check_count(name, items, n):
    if hasattr(items, "__len__") and len(items) < n:
        raise ValueError(f"{name}: {len(items)} given for {n} frames; pass one per frame")


def _camera_source(cameras, n):
    if callable(cameras):
        def camera_at(frame, joints):
            return _camera(cameras(frame, joints), frame)
        return camera_at
    try:
        it = iter(cameras)
    except TypeError:
        raise TypeError(f"cameras: {type(cameras).__name__} is neither an iterable of Camera (one per frame) "
                        "nor a callable (frame_index, joints) -> Camera; for one fixed camera pass "
                        "itertools.repeat(camera)") from None
    _check_count("cameras", cameras, n)

    def camera_at(frame, joints):
        cam = next(it, _END)
        if cam is _END:
            raise ValueError(f"cameras: ran out at frame {frame} of {n}; pass one camera per frame")
        return _camera(cam, frame)
    return camera_at


def _camera(cam, frame):
    if not isinstance(cam, Camera):
        raise TypeError(f"cameras: frame {frame} got a {type(cam).__name__}; pass dwg.runtime.cameras.Camera")
    return cam


def _is_colour(value) -> bool:
    if isinstance(value, np.ndarray):
        return value.shape == (3,)
    return (isinstance(value, (tuple, list)) and len(value) == 3
            and all(isinstance(x, numbers.Real) for x in value))


def _background_source(backgrounds, n):
    """-> (colour (3,) float64, None) or (None, iterator of images)."""
    if _is_colour(backgrounds):
        colour = np.asarray(backgrounds, np.float64)
        if not np.isfinite(colour).all():
            raise ValueError(f"backgrounds: colour {backgrounds!r} must be finite RGB in [0, 1]")
        return colour, None
    if isinstance(backgrounds, np.ndarray) and backgrounds.ndim != 4:
        raise ValueError(f"backgrounds: an array of shape {backgrounds.shape} is neither a colour (3,) nor "
                         "frames (F, H, W, 3); for one still image pass itertools.repeat(image)")
    try:
        it = iter(backgrounds)
    except TypeError:
        raise TypeError(f"backgrounds: {type(backgrounds).__name__} is neither a colour (r, g, b) nor an "
                        "iterable of (H, W, 3) images") from None
    _check_count("backgrounds", backgrounds, n)
    return None, it


def _image(img, frame, n, cam):
    if img is _END:
        raise ValueError(f"backgrounds: ran out at frame {frame} of {n}; pass one image per frame")
    img = np.asarray(img)
    if img.shape != (cam.height, cam.width, 3) or img.dtype.kind != "f":
        raise ValueError(f"backgrounds: frame {frame} is {img.dtype} {img.shape}; the camera renders "
                         f"{cam.height}x{cam.width}: pass ({cam.height}, {cam.width}, 3) float images in [0, 1]")
    return img

"""Reenactment as an API: video frames in, frames with the avatar in place of the tracked person out.

    from dwg.runtime.avatar import Avatar
    from dwg.runtime.reenact import load_track, reenact

    avatar, track = Avatar.load("avatar.usdz"), load_track("motion.json")
    for out in reenact(avatar, track, frames, (width, height), num_frames=n):   # frames: (H, W, 3) uint8
        encoder.write(out)

The avatar is posed and splatted by the player's shared loop (``dwg.runtime.player.render_frames``,
one camera per tracked frame from the track); this module decides what goes behind it:

- ``backgrounds`` given (a clean plate, e.g. from a video inpainting model): those frames.
- Otherwise the original person is removed from each frame under a mask: the tracked body's
  silhouette through the frame's camera (see :mod:`dwg.runtime.reenact.silhouette`), united with
  any given ``masks``. Static camera: the per-pixel temporal median of unmasked samples
  (:class:`~dwg.runtime.reenact.removal.MedianBackground`; this needs two passes over the
  frames, so ``frames`` must then be a callable returning a fresh iterable); moving camera:
  per-frame OpenCV inpainting.
- Frames without a fit (gaps, late starts, not-valid entries) show that background only.

Composite: premultiplied over (``dwg.runtime.reenact.composite.over``); ``layer`` also gets the
avatar alone, premultiplied (H, W, 4) float32 (an :class:`RgbaPngWriter` stores it straight).
Memory is flat in the video's length: frames stream, the masks of a two-pass run are kept
compressed in a temporary file.
"""
from __future__ import annotations

import tempfile
import time
import zlib
from typing import Iterable, Iterator

import numpy as np

from dwg.runtime.motion import Motion
from dwg.runtime.player import render_frames
from dwg.runtime.reenact.composite import over
from dwg.runtime.reenact.removal import MedianBackground, check_mask, dilate, inpaint, remove_person
from dwg.runtime.reenact.silhouette import SPLAT_ALPHA, dilation_radius, rasterize_silhouette
from dwg.runtime.reenact.track import Track

# Stages reenact() adds to ``timings`` (seconds); posing and splatting are in avatar.timings.
STAGES = ("decode", "removal", "composite")
# Frames at least this large are inpainted at half size (moving camera): Telea's cost grows with the area.
HALF_SIZE_INPAINT = 640


def track_motion(track: Track, entries) -> Motion:
    """The track's SMPL-X fits of ``entries`` as a :class:`Motion` (one frame per entry), so the
    player's loop poses them; the avatar keeps its own shape (betas are not applied) and its root
    is placed by the track's ``pelvis_transform`` (:meth:`Motion.params` adds it for the avatar's pelvis)."""
    p = track.params(entries)
    return Motion(global_orient=p["global_orient"], body_pose=p["body_pose"], jaw_pose=p["jaw_pose"],
                  leye_pose=p["leye_pose"], reye_pose=p["reye_pose"], left_hand_pose=p["left_hand_pose"],
                  right_hand_pose=p["right_hand_pose"], expression=p["expression"], transl=p["transl"],
                  fps=float(track.fps or 30.0), hands=track.hands, pelvis_transform=track.pelvis_transform,
                  source=track.source)


def body_silhouettes(avatar, track: Track, entries, cameras, chunk: int = 8) -> Iterator[np.ndarray]:
    """(H, W) bool silhouette of the template body mesh the asset carries, posed by the avatar's
    skinning graph with each entry's parameters (and, on an SMPL-X avatar, the track's betas), one
    per entry, through its camera. Needs ``avatar.body_faces`` (not None)."""
    entries = np.asarray(entries, np.int64)
    betas = None if avatar.asset.body_model_is_free else track.betas[entries[0]] if entries.size else None
    cams = iter(cameras)
    for start in range(0, entries.size, chunk):
        idx = entries[start:start + chunk]
        params = avatar.motion_params(track_motion(track, idx), 0, None)
        posed = avatar.pose(params, betas=betas) if betas is not None else avatar.pose(params)
        for f in range(idx.size):
            yield rasterize_silhouette(posed.body_vertices[f], avatar.body_faces, next(cams))


class _MaskSpool:
    """Masks kept for a second pass: bit-packed, zlib-compressed, in an anonymous temporary file."""

    def __init__(self):
        self._file = tempfile.TemporaryFile()
        self._spans = []

    def append(self, mask: np.ndarray) -> None:
        blob = zlib.compress(np.packbits(mask.reshape(-1)).tobytes(), 1)
        self._file.seek(0, 2)
        self._spans.append((self._file.tell(), len(blob), mask.shape))
        self._file.write(blob)

    def __iter__(self):
        for off, size, shape in self._spans:
            self._file.seek(off)
            bits = np.frombuffer(zlib.decompress(self._file.read(size)), np.uint8)
            yield np.unpackbits(bits, count=shape[0] * shape[1]).reshape(shape).view(bool)  # 0/1 bytes: a view

    def close(self):
        self._file.close()


def _timed(it, timings, stage):
    it = iter(it)
    while True:
        t = time.perf_counter()
        try:
            x = next(it)
        except StopIteration:
            return
        finally:
            timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t
        yield x


def _take(it, n, what):
    """The first ``n`` items of ``it``; ValueError naming ``what`` when it has fewer."""
    it = iter(it)
    for i in range(n):
        x = next(it, None)
        if x is None:
            raise ValueError(f"{what}: ran out at frame {i} of {n}; pass one per frame")
        yield x


def reenact(avatar, track: Track, frames, size, *, num_frames: int, backgrounds: Iterable | None = None,
            masks: Iterable | None = None, silhouette="auto", static: bool | None = None, layer=None,
            chunk: int = 8, capacity: int = 24, timings: dict | None = None,
            notes: list | None = None) -> Iterator[np.ndarray]:
    """Yield ``num_frames`` composited (H, W, 3) uint8 frames (module docstring for the whole story).

    frames: the video's (H, W, 3) uint8 RGB frames, frame k being the track's frame k: an iterable,
    or (needed for static-camera removal without ``backgrounds``) a callable returning a fresh one;
    not read when ``backgrounds`` are given.
    size: (width, height). backgrounds: clean frames (uint8, same size), one per frame. masks: (H, W)
    bool person masks, one per frame, united with the silhouettes. silhouette: "auto" (the body
    mesh when the asset carries one, else the avatar's own posed Gaussians as an approximation),
    None (given masks only) or a callable (entry, camera) -> (H, W) bool. static: the camera
    stood still (default: ``track.is_static_camera()``). layer: a sink whose write() takes the
    premultiplied (H, W, 4) float32 avatar of each frame (zeros where none). timings: a dict the
    stages in STAGES add seconds to. notes: a list that gets what the user should be told once.
    """
    W, H = (int(s) for s in size)
    n = int(num_frames)
    entry = track.entry_of_frames(n)
    if (track.frame >= n).any():
        track.check_video(n)
    fitted = entry[entry >= 0]
    timings = {} if timings is None else timings
    notes = [] if notes is None else notes
    static = track.is_static_camera() if static is None else bool(static)
    kind = None
    if backgrounds is None and silhouette == "auto":
        if getattr(avatar, "body_faces", None) is not None:
            kind = "free" if avatar.asset.body_model_is_free else "mesh"
        else:
            kind = "splat"
            notes.append("removal: the avatar carries no template body mesh, so its own posed Gaussians stand in for "
                         "the tracked person's silhouette (dilated more); give --masks or --background for a "
                         "person of another build")
    two_pass = backgrounds is None and static
    if backgrounds is not None:
        frames = None
    elif two_pass and not callable(frames):
        raise TypeError("frames: static-camera removal reads the frames twice; pass a callable returning a fresh "
                        "iterable of them (or backgrounds)")
    elif not two_pass and callable(frames):
        frames = frames()

    def renders():
        cams = [track.camera(int(e), W, H) for e in fitted]
        if not fitted.size:
            return iter(())
        return render_frames(avatar, track_motion(track, fitted), cams, chunk=chunk, rgba=True)

    def person_masks(frame_iter, render_iter, given):
        """Yield (frame, rgba or None, entry, person mask or None) per frame."""
        sil = None
        if kind in ("mesh", "free"):
            sil = body_silhouettes(avatar, track, fitted, (track.camera(int(e), W, H) for e in fitted), chunk)
        radius = dilation_radius(kind, W, H) if kind else 0
        given = iter(given) if given is not None else None
        for i, frame in enumerate(_take(_timed(frame_iter, timings, "decode"), n, "frames")):
            e = int(entry[i])
            rgba = next(render_iter) if e >= 0 else None
            t = time.perf_counter()
            m = None
            if given is not None:
                g = next(given, None)
                if g is None:
                    raise ValueError(f"masks: ran out at frame {i} of {n}; pass one per frame")
                m = check_mask(g, W, H, "masks", i)
            if e >= 0 and backgrounds is None and silhouette is not None:
                if kind == "splat":
                    s = rgba[..., 3] > SPLAT_ALPHA
                elif kind is not None:
                    s = next(sil)
                else:
                    s = np.asarray(silhouette(e, track.camera(e, W, H)), bool)
                s = dilate(s, radius) if radius else s
                m = s if m is None else (m | s)
            timings["removal"] = timings.get("removal", 0.0) + time.perf_counter() - t
            yield np.asarray(frame, np.uint8), rgba, e, m

    blank = []  # one zero layer frame, shared by every frame without a fit

    def composite(rgba, bg, owned=False):
        """The frame: ``bg`` with the avatar over it; ``owned``: ``bg`` was made here (a removal's
        result), so the avatar goes over it in place instead of into a new frame."""
        t = time.perf_counter()
        out = bg if rgba is None else over(rgba, bg, out=bg if owned else None)
        if layer is not None:
            if rgba is None and not blank:
                blank.append(np.zeros((H, W, 4), np.float32))
            layer.write(blank[0] if rgba is None else rgba)
        timings["composite"] = timings.get("composite", 0.0) + time.perf_counter() - t
        return out

    if backgrounds is not None:  # the video's own frames are not needed
        bgs = _take(_timed(backgrounds, timings, "decode"), n, "backgrounds")
        render_iter = renders()
        for i in range(n):
            rgba = next(render_iter) if entry[i] >= 0 else None
            bg = next(bgs)
            if bg.shape != (H, W, 3):
                raise ValueError(f"backgrounds: frame is {bg.shape}, the video {H}x{W}; pass frames of the video's size")
            yield composite(rgba, np.asarray(bg, np.uint8))
        return

    if not two_pass:  # moving camera: each frame inpainted on its own
        scale = 2 if max(W, H) >= HALF_SIZE_INPAINT else 1
        for frame, rgba, e, m in person_masks(frames, renders(), masks):
            t = time.perf_counter()
            bg = frame if m is None else inpaint(frame, m, scale=scale)
            timings["removal"] += time.perf_counter() - t
            yield composite(rgba, bg, owned=m is not None)
        return

    spool = _MaskSpool()
    try:
        median = MedianBackground(H, W, capacity=capacity)
        any_mask = False
        for frame, rgba, e, m in person_masks(frames(), renders() if kind == "splat" else _Nothing(), masks):
            t = time.perf_counter()
            # a frame with neither a fit nor a mask may still show the person: it adds no samples
            use = m if m is not None else np.zeros((H, W), bool)
            if e >= 0 or m is not None:
                median.add(frame, use)
                any_mask = True
            spool.append(use if (e >= 0 or m is not None) else np.ones((H, W), bool))
            timings["removal"] += time.perf_counter() - t
        if not any_mask:
            raise ValueError("frames: no frame has a fit or a mask, so nothing tells the person apart from the "
                             "background; pass masks or backgrounds")
        t = time.perf_counter()
        clean, unseen = median.background()
        timings["removal"] += time.perf_counter() - t
        if unseen.any():
            notes.append(f"removal: {int(unseen.sum())} pixels were covered in every frame; OpenCV inpainting filled them")
        render_iter = renders()
        for i, (frame, m) in enumerate(zip(_take(_timed(frames(), timings, "decode"), n, "frames"), spool)):
            rgba = next(render_iter) if entry[i] >= 0 else None
            t = time.perf_counter()
            bg = remove_person(frame, m, clean)
            timings["removal"] += time.perf_counter() - t
            yield composite(rgba, bg, owned=True)
    finally:
        spool.close()


class _Nothing:
    """A renders() stand-in for the first pass when the silhouettes need no splat."""

    def __iter__(self):
        return self

    def __next__(self):
        return None

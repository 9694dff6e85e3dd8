"""A tracked person in a video: per-entry camera and SMPL-X fit, and dwg's own track file (numpy only).

Every track reader (Motion-X ReEnact, SMPLer-X, our own ``.npz``) converts to :class:`Track`.
One entry per tracked video frame; frames the tracker skipped are simply absent (a late start or a
gap), and an entry whose ``valid`` is False is a frame the tracker saw but could not fit. Either
way the reenactment shows the clean background only on such frames.

Conventions:

- ``viewmat`` (N, 4, 4): world -> camera with OpenCV axes (x right, y down, z forward); a tracker
  that fits in the camera frame (SMPLer-X) has identity extrinsics and its world is that camera.
- ``K`` (N, 3, 3): intrinsics as the trackers write them, OpenCV's pixel convention (the centre of
  pixel column j is at u = j). :meth:`Track.camera` shifts the principal point by half a pixel
  into dwg's convention (centre at j + 0.5, see dwg.runtime.cameras).
- SMPL-X parameters, axis-angle radians and metres, with the SMPL-X layer's meaning of ``transl``
  (added to the posed vertices, the root rotating about the rest pelvis): ``global_orient``
  (N, 3), ``body_pose`` (N, 63), ``left_hand_pose`` / ``right_hand_pose`` (N, 45), ``jaw_pose``
  (N, 3), ``expression`` (N, E), ``betas`` (N, B), ``transl`` (N, 3).
- ``pelvis_transform`` (3, 3), as :class:`dwg.runtime.motion.Motion`'s: the avatar is given
  ``transl + M @ J0`` with J0 its rest pelvis. Zero for SMPL-X fits; -I for an SMPL tracker whose
  ``transl`` already holds the SMPL pelvis (``transl_smpl + pelvis_smpl(betas)``, TRAM with the SMPL
  model at hand), which keeps the root in place on a body whose pelvis sits elsewhere.
- ``hands``: "flat" when hand poses are absolute (smplx ``flat_hand_mean=True``: Motion-X,
  Motion-X ReEnact, AMASS) or "relative" when they are offsets from the body model's hand mean
  (SMPLer-X, TalkSHOW, the DreamWaltz-G authors' code). :meth:`Track.with_hands` converts.

dwg track file (``.npz``, written by :func:`save_track`, read by :func:`read_track_npz`), version 1:

====================  =============  ==========================================================
key                   shape, dtype   meaning
====================  =============  ==========================================================
dwg_track_version     () int         1
frame                 (N,) int64     video frame index of each entry (0 = the video's first
                                     frame), strictly increasing
valid                 (N,) bool      False: the tracker saw the frame but has no fit for it
K                     (N, 3, 3) f64  intrinsics, OpenCV pixel convention (see above)
viewmat               (N, 4, 4) f64  OpenCV world -> camera
global_orient ...     (N, w) f32     the SMPL-X fields above (expression and betas any width)
hands                 () str         "flat" or "relative"
fps                   () float       the tracked video's frame rate, 0 if unknown
length                () int64       frames in the tracked video, 0 if unknown (optional key)
static_camera         () int64       1: the real camera stood still, 0: it moved, -1 unknown
                                     (judged from viewmat) (optional key)
pelvis_transform      (3, 3) f32     see above (optional key, zero when absent)
====================  =============  ==========================================================
"""
from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from dwg.runtime.cameras import Camera
from dwg.usd.errors import DwgError
from dwg.usd.files import atomic_output

TRACK_VERSION = 1
HANDS = ("flat", "relative")
# Longest track read (entries): about nine hours at 30 fps, a few GB of parameters.
MAX_TRACK_ENTRIES = 1_000_000
# name, width; expression and betas have the width the source gives them.
POSE_SIZES = (("global_orient", 3), ("body_pose", 63), ("left_hand_pose", 45), ("right_hand_pose", 45),
              ("jaw_pose", 3), ("transl", 3))
FREE_WIDTH = ("expression", "betas")
PARAM_NAMES = tuple(n for n, _ in POSE_SIZES) + FREE_WIDTH


class TrackError(DwgError):
    """A track file is malformed (the message names the file, the field and the fix)."""


@dataclass
class Track:
    """Camera and SMPL-X fit per tracked video frame (conventions in the module docstring).

    frame (N,) int64 video frame indices, strictly increasing; valid (N,) bool; K (N, 3, 3) and
    viewmat (N, 4, 4) float64; SMPL-X fields float32 (see module docstring); hands "flat" or
    "relative"; fps the source video's rate when the track says it (else None); length the
    number of frames of the tracked video when the track says it (Motion-X: one annotation per
    frame), else None; source the file it came from (for messages); notes: facts a reader wants
    the user told once (e.g. dropped keys).
    """

    frame: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    viewmat: np.ndarray
    global_orient: np.ndarray
    body_pose: np.ndarray
    left_hand_pose: np.ndarray
    right_hand_pose: np.ndarray
    jaw_pose: np.ndarray
    transl: np.ndarray
    expression: np.ndarray
    betas: np.ndarray
    hands: str
    fps: float | None = None
    length: int | None = None
    source: str = "<track>"
    notes: list = field(default_factory=list)
    static_camera: bool | None = None  # what the tracker knows (TRAM's SLAM); None: judged from viewmat
    pelvis_transform: np.ndarray = field(default_factory=lambda: np.zeros((3, 3), np.float32))

    def __post_init__(self):
        check_track(self)

    @property
    def num_entries(self) -> int:
        return int(self.frame.shape[0])

    def entry_of_frames(self, num_frames: int) -> np.ndarray:
        """(num_frames,) int64: the entry fitted to each video frame, -1 where none (absent or not valid)."""
        out = np.full(int(num_frames), -1, np.int64)
        keep = self.valid & (self.frame < num_frames)
        out[self.frame[keep]] = np.nonzero(keep)[0]
        return out

    def check_video(self, num_frames: int, video: str = "VIDEO") -> None:
        """TrackError unless the track fits a video of ``num_frames`` frames: no entry past its end,
        and the tracker's own frame count, when it gives one, equal to it."""
        last = int(self.frame[-1])
        if last >= num_frames:
            raise TrackError.at(self.source, "frame", f"the track reaches video frame {last} but {video} has {num_frames} "
                       "frames", "pass the video the track was made from, or say which frames it covers")
        if self.length is not None and self.length != num_frames:
            raise TrackError.at(self.source, "frames", f"the track is {self.length} frames long but {video} has "
                       f"{num_frames}", "pass the video the track was made from, or say which frames it covers")

    def camera(self, entry: int, width: int, height: int) -> Camera:
        """Entry ``entry``'s camera for a ``width`` x ``height`` image, in dwg's pixel convention."""
        K = self.K[entry].copy()
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        return Camera(self.viewmat[entry], K, width, height)

    def params(self, entries, num_expression: int | None = None) -> dict:
        """SMPL-X arrays of ``entries`` as :meth:`dwg.runtime.motion.Motion.params` gives them
        (float32; eyes zero; expression padded or cut to ``num_expression``)."""
        idx = np.asarray(entries, np.int64).reshape(-1)
        out = {n: np.ascontiguousarray(getattr(self, n)[idx], np.float32) for n, _ in POSE_SIZES}
        out["leye_pose"] = np.zeros((idx.size, 3), np.float32)
        out["reye_pose"] = np.zeros((idx.size, 3), np.float32)
        e = self.expression[idx].astype(np.float32)
        if num_expression is not None:
            e = np.concatenate([e, np.zeros((idx.size, max(0, num_expression - e.shape[1])), np.float32)], 1)
            e = e[:, :num_expression]
        out["expression"] = np.ascontiguousarray(e)
        return out

    def with_hands(self, hands: str, left_mean, right_mean) -> "Track":
        """The same track with hand poses in convention ``hands``, given the target body model's hand
        means (45,) each: relative = flat - mean."""
        if hands not in HANDS:
            raise ValueError(f"with_hands: hands must be one of {HANDS}, got {hands!r}")
        if hands == self.hands:
            return self
        sign = 1.0 if hands == "flat" else -1.0  # relative -> flat adds the mean
        lm = np.asarray(left_mean, np.float32).reshape(45)
        rm = np.asarray(right_mean, np.float32).reshape(45)
        return replace(self, left_hand_pose=self.left_hand_pose + sign * lm,
                       right_hand_pose=self.right_hand_pose + sign * rm, hands=hands, notes=list(self.notes))

    def is_static_camera(self, atol: float = 1e-6) -> bool:
        """True when the tracker says the camera stood still (``static_camera``), else when every valid
        entry has the same intrinsics and extrinsics (to ``atol``)."""
        if self.static_camera is not None:
            return bool(self.static_camera)
        v = np.nonzero(self.valid)[0]
        if v.size < 2:
            return True
        return bool(np.allclose(self.K[v], self.K[v[0]], atol=atol * max(1.0, abs(self.K[v[0], 0, 0])))
                    and np.allclose(self.viewmat[v], self.viewmat[v[0]], atol=atol))


def check_track(t: Track) -> None:
    """Shapes, order and finiteness of a track, and that valid entries' cameras are usable; TrackError
    naming ``t.source`` and the field otherwise. Not-valid entries get an identity camera and zero
    pose, whatever the file held for them."""
    path = t.source
    t.frame = np.asarray(t.frame)
    if t.frame.ndim != 1 or t.frame.dtype.kind not in "iu":
        raise TrackError.at(path, "frame", f"expected (N,) integers, got shape {t.frame.shape} dtype {t.frame.dtype}",
                   "store video frame indices")
    N = t.frame.shape[0]
    if N == 0:
        raise TrackError.at(path, "frame", "the track has no entries", "pass a track with at least one fitted frame")
    if N > MAX_TRACK_ENTRIES:
        raise TrackError.at(path, "frame", f"{N} entries exceed the limit of {MAX_TRACK_ENTRIES}", "split the track")
    t.frame = t.frame.astype(np.int64)
    if t.frame[0] < 0 or (N > 1 and np.any(np.diff(t.frame) <= 0)):
        raise TrackError.at(path, "frame", "frame indices must be >= 0 and strictly increasing", "sort the entries")
    t.valid = np.asarray(t.valid)
    if t.valid.shape != (N,):
        raise TrackError.at(path, "valid", f"expected shape ({N},), got {t.valid.shape}", "one flag per entry")
    t.valid = t.valid.astype(bool)
    if t.hands not in HANDS:
        raise TrackError.at(path, "hands", f"{t.hands!r} is not one of {HANDS}", "say whether hand poses are flat or relative")
    for name, shape in (("K", (N, 3, 3)), ("viewmat", (N, 4, 4))):
        a = np.asarray(getattr(t, name))
        if a.shape != shape or a.dtype.kind not in "fiu":
            raise TrackError.at(path, name, f"expected numbers of shape {shape}, got {a.shape} {a.dtype}", "one per entry")
        setattr(t, name, a.astype(np.float64))
    for name in PARAM_NAMES:
        a = np.asarray(getattr(t, name))
        w = dict(POSE_SIZES).get(name)
        if a.ndim != 2 or a.shape[0] != N or (w is not None and a.shape[1] != w) or a.dtype.kind not in "fiu":
            want = f"({N}, {w if w is not None else 'n'})"
            raise TrackError.at(path, name, f"expected numbers of shape {want}, got {a.shape} {a.dtype}", "one row per entry")
        setattr(t, name, a.astype(np.float32))
    M = np.asarray(t.pelvis_transform)
    if M.shape != (3, 3) or M.dtype.kind not in "fiu" or not np.isfinite(M).all():
        raise TrackError.at(path, "pelvis_transform", f"expected finite numbers of shape (3, 3), got {M.shape} "
                            f"{M.dtype}", "store zeros for an SMPL-X track")
    t.pelvis_transform = M.astype(np.float32)
    v = t.valid
    if not v.all():  # a tracker's placeholders (NaN, zeros) never reach the renderer
        t.K[~v] = np.eye(3)
        t.viewmat[~v] = np.eye(4)
        for name in PARAM_NAMES:
            getattr(t, name)[~v] = 0.0
    for name in ("K", "viewmat") + PARAM_NAMES:
        a = getattr(t, name)[v]
        if not np.isfinite(a).all():
            bad = int(t.frame[v][np.nonzero(~np.isfinite(a.reshape(a.shape[0], -1)).all(1))[0][0]])
            raise TrackError.at(path, name, f"holds NaN or infinite values (video frame {bad})",
                       "clean the track or mark that frame not valid")
    K, M = t.K[v], t.viewmat[v]
    bad_k = ~((K[:, 0, 0] > 0) & (K[:, 1, 1] > 0) & (np.abs(K[:, 2] - [0.0, 0.0, 1.0]).max(1) < 1e-9)
              & (K[:, 1, 0] == 0))
    if bad_k.any():
        raise TrackError.at(path, "K", f"not a pinhole intrinsics matrix (fx, fy > 0, last row 0 0 1) at video frame "
                   f"{int(t.frame[v][np.argmax(bad_k)])}", "check the focal lengths")
    R = M[:, :3, :3]
    err = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max((1, 2))
    bad_r = (err > 1e-4) | (np.linalg.det(R) < 0) | (np.abs(M[:, 3] - [0.0, 0.0, 0.0, 1.0]).max(1) > 1e-9)
    if bad_r.any():
        raise TrackError.at(path, "viewmat", "world-to-camera is not a rotation and translation (singular or mirrored) at "
                   f"video frame {int(t.frame[v][np.argmax(bad_r)])}", "check the camera rotation")


# --------------------------------------------------------------------------- dwg track .npz

def save_track(track: Track, path) -> None:
    """Write ``track`` as a dwg track ``.npz`` (format in the module docstring), atomically."""
    with atomic_output(path, suffix=".npz", error=TrackError) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, dwg_track_version=np.int64(TRACK_VERSION), frame=track.frame, valid=track.valid,
                     K=track.K, viewmat=track.viewmat, hands=np.str_(track.hands),
                     fps=np.float64(track.fps or 0.0), length=np.int64(track.length or 0),
                     static_camera=np.int64(-1 if track.static_camera is None else int(track.static_camera)),
                     pelvis_transform=track.pelvis_transform,
                     **{n: getattr(track, n) for n in PARAM_NAMES})


def npz_member_shape(path, data, key) -> tuple:
    """The shape stored for ``key`` in an open npz, read from its header without loading the array."""
    try:
        with data.zip.open(key + ".npy") as f:
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape = read_header(f)[0]
    except (ValueError, OSError, KeyError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise TrackError.at(path, key, f"cannot be read ({type(e).__name__})", "re-save the file with numpy") from None
    return tuple(int(s) for s in shape)


def read_npz_member(path, data, key, max_items: int) -> np.ndarray:
    """``data[key]`` after checking from its header that it holds at most ``max_items`` numbers."""
    shape = npz_member_shape(path, data, key)
    if int(np.prod(shape, dtype=np.int64)) > max_items:
        raise TrackError.at(path, key, f"shape {shape} is larger than a track can be", "check the file")
    try:
        return np.asarray(data[key])
    except (ValueError, OSError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        msg = "pickled objects are not read" if "pickle" in str(e).lower() else type(e).__name__
        raise TrackError.at(path, key, f"cannot be read ({msg})", "re-save the file with numpy") from None


def read_track_npz(path) -> Track:
    """Read a dwg track ``.npz`` (format in the module docstring)."""
    path = os.fspath(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error) as e:
        raise TrackError.at(path, "file", f"not a readable .npz ({type(e).__name__})", "pass a dwg track .npz") from None
    if not isinstance(data, np.lib.npyio.NpzFile):
        raise TrackError.at(path, "file", "a single .npy array, not a track", "pass a dwg track .npz")
    with data:
        keys = set(data.files)
        if "dwg_track_version" not in keys:
            raise TrackError.at(path, "dwg_track_version", "missing: not a dwg track", "write tracks with save_track")
        version = read_npz_member(path, data, "dwg_track_version", 1)
        if version.shape != () or version.dtype.kind not in "iu" or int(version) != TRACK_VERSION:
            raise TrackError.at(path, "dwg_track_version", f"{version!r} is not {TRACK_VERSION}",
                       "re-write the track with this dwg")
        need = ("frame", "valid", "K", "viewmat", "hands") + PARAM_NAMES
        missing = [k for k in need if k not in keys]
        if missing:
            raise TrackError.at(path, missing[0], "missing", "write tracks with save_track")
        n = npz_member_shape(path, data, "frame")
        N = n[0] if len(n) == 1 else 0
        if len(n) != 1 or N > MAX_TRACK_ENTRIES:
            raise TrackError.at(path, "frame", f"shape {n} is not (N,) with N <= {MAX_TRACK_ENTRIES}", "check the file")
        per_entry = 4096  # numbers per entry any field may hold (expression and betas included)
        f = {k: read_npz_member(path, data, k, max(1, N) * per_entry) for k in need}
        fps = float(read_npz_member(path, data, "fps", 1)) if "fps" in keys else 0.0
        length = int(read_npz_member(path, data, "length", 1)) if "length" in keys else 0
        static = int(read_npz_member(path, data, "static_camera", 1)) if "static_camera" in keys else -1
        pelvis = (read_npz_member(path, data, "pelvis_transform", 9) if "pelvis_transform" in keys
                  else np.zeros((3, 3), np.float32))
    hands = f.pop("hands")
    if hands.shape != () or hands.dtype.kind != "U":
        raise TrackError.at(path, "hands", f"expected a string, got {hands.dtype} {hands.shape}", "store 'flat' or 'relative'")
    if not np.isfinite(fps) or fps < 0:
        raise TrackError.at(path, "fps", f"{fps} is not a frame rate", "store 0 when unknown")
    if length < 0:
        raise TrackError.at(path, "length", f"{length} is not a frame count", "store 0 when unknown")
    if static not in (-1, 0, 1):
        raise TrackError.at(path, "static_camera", f"{static} is not -1, 0 or 1", "store -1 when unknown")
    return Track(**f, hands=str(hands), fps=fps or None, length=length or None, source=path,
                 static_camera=None if static < 0 else bool(static), pelvis_transform=pelvis)

"""SMPL-X motion files: read, check, resample (numpy only).

Formats read (the layouts the AMASS and Motion-X datasets publish, and the smplx package's
argument names):

- AMASS SMPL-X ``.npz``: ``poses`` (F, 165: global 0:3, body 3:66, jaw 66:69, eyes 69:75, hands
  75:165) or SMPL+H ``poses`` (F, 156: global, body, hands 66:156), ``trans`` (F, 3),
  ``mocap_frame_rate`` (or ``mocap_framerate``).
- AMASS split layout: ``root_orient`` (F, 3), ``pose_body`` (F, 63), ``pose_hand`` (F, 90),
  ``pose_jaw`` (F, 3), ``pose_eye`` (F, 6), ``trans``.
- ``.npz`` with separate SMPL-X keys: ``global_orient``, ``body_pose`` (F, 63 or F, 21, 3),
  ``jaw_pose``, ``leye_pose``, ``reye_pose``, ``left_hand_pose``, ``right_hand_pose`` (F, 45),
  ``expression`` (F, E), ``transl``, and a frame rate in ``fps`` / ``mocap_frame_rate``.
- Motion-X ``.npy`` (F, 322: global 0:3, body 3:66, lhand 66:111, rhand 111:156, jaw 156:159,
  expression 159:209, transl 309:312, betas 312:322); it carries no frame rate, so pass one.

Only ``global_orient`` and ``body_pose`` are required; missing parts are zeros. Shape
coefficients in a motion (``betas``) are kept on :class:`Motion` but the player ignores them:
the avatar keeps its own shape.

Resampling to the output rate: rotations are interpolated per joint by quaternion slerp
(shortest arc), translation and expression linearly; output frame k sits at time k / fps and
the output stops at the last input frame's time (no extrapolation).
"""
from __future__ import annotations

import os
import zipfile
import zlib
from dataclasses import dataclass, field, replace

import numpy as np

from dwg.runtime.graphs import PARAM_SIZES
from dwg.runtime.rotations import axis_angle_to_quat, quat_to_axis_angle, slerp
from dwg.usd.errors import DwgError

ROTATION_PARAMS = tuple(n for n, _ in PARAM_SIZES)
MOTIONX_COLUMNS = 322
# Frame rates outside this range are refused (file or option): they only arise from broken files,
# and resampling to a huge rate would allocate without bound.
MIN_FPS, MAX_FPS = 1.0, 1000.0
# Frames a motion may hold, read or after resampling (an hour at 240 fps): checked before allocating.
MAX_FRAMES = 864_000


class MotionError(DwgError):
    """A motion file is malformed (the message names the file, the field and the fix)."""


@dataclass
class Motion:
    """SMPL-X parameters over F frames (axis-angle rotations, metres).

    global_orient (F,3), body_pose (F,63), jaw_pose (F,3), leye_pose (F,3), reye_pose (F,3),
    left_hand_pose (F,45), right_hand_pose (F,45), expression (F,E) (E may be 0), transl (F,3);
    fps frames per second; betas (B,) as found in the file (not applied by the player).

    Rotations and transl are already in dwg's Y-up world; what depends on the avatar is kept
    apart (see ``dwg.runtime.readers.world``): ``pelvis_transform`` M (3, 3) or (F, 3, 3) makes
    the translation ``transl + M @ J0`` for an avatar whose rest pelvis is J0, and ``hands``
    says whether the hand poses are absolute ("flat") or relative to the body model's hand mean
    ("relative"). ``up_axis`` and ``source`` record where the motion came from; ``notes`` are
    things a player says once (a missing SMPL model, dropped PCA hands).
    """

    global_orient: np.ndarray
    body_pose: np.ndarray
    jaw_pose: np.ndarray
    leye_pose: np.ndarray
    reye_pose: np.ndarray
    left_hand_pose: np.ndarray
    right_hand_pose: np.ndarray
    expression: np.ndarray
    transl: np.ndarray
    fps: float
    betas: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    up_axis: str = "y"
    hands: str = "flat"
    pelvis_transform: np.ndarray = field(default_factory=lambda: np.zeros((3, 3), np.float32))
    source: str = ""
    notes: tuple = ()

    @property
    def num_frames(self) -> int:
        return int(self.global_orient.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps if self.num_frames else 0.0

    def params(self, start: int = 0, stop: int | None = None, num_expression: int | None = None,
               rest_pelvis: np.ndarray | None = None, hand_mean: tuple | None = None) -> dict:
        """Frames [start, stop) as a dict of float32 arrays, expression padded/cut to num_expression.

        ``rest_pelvis`` (3,): the avatar's rest pelvis J0 (``asset.skeleton.rest_joints[0]``; ``Avatar.motion_params`` passes it); without it a
        motion converted from another up axis is off by the constant ``M @ J0``. ``hand_mean``
        (left (45,), right (45,)): the avatar's hand mean, added to "relative" hands.
        """
        sl = slice(start, stop)
        out = {n: np.ascontiguousarray(getattr(self, n)[sl], np.float32) for n, _ in PARAM_SIZES}
        if self.hands == "relative" and hand_mean is not None:
            for n, mean in zip(("left_hand_pose", "right_hand_pose"), hand_mean):
                out[n] = np.ascontiguousarray(out[n] + np.asarray(mean, np.float32).reshape(1, 45))
        e = np.ascontiguousarray(self.expression[sl], np.float32)
        if num_expression is not None:
            F = e.shape[0]
            e = np.concatenate([e, np.zeros((F, max(0, num_expression - e.shape[1])), np.float32)], 1)[:, :num_expression]
        out["expression"] = np.ascontiguousarray(e)
        transl = self.transl[sl].astype(np.float64)
        if rest_pelvis is not None:
            M = self.pelvis_transform if self.pelvis_transform.ndim == 2 else self.pelvis_transform[sl]
            transl = transl + M.astype(np.float64) @ np.asarray(rest_pelvis, np.float64).reshape(3)
        out["transl"] = np.ascontiguousarray(transl, np.float32)
        return out


def _fail(path, fld, msg, fix):
    return MotionError(f"{path}: {fld}: {msg}; {fix}")


# What reading one member of a damaged or foreign npz raises (zlib.error: a corrupt deflate stream).
_READ_ERRORS = (ValueError, OSError, zipfile.BadZipFile, EOFError, KeyError, zlib.error)


def _read(path, data, key):
    try:
        return np.asarray(data[key])
    except _READ_ERRORS as e:
        raise _fail(path, key, f"cannot be read ({str(e).splitlines()[0] if str(e) else type(e).__name__})",
                    "re-save the motion with numpy") from None


def _array(path, data, key, width, F=None):
    a = _read(path, data, key)
    if a.dtype.kind not in "fiu":
        raise _fail(path, key, f"expected numbers, got dtype {a.dtype}", "store float arrays")
    if a.ndim == 3 and a.shape[2] == 3 and width is not None and a.shape[1] * 3 == width:
        a = a.reshape(a.shape[0], width)
    if a.ndim != 2 or (width is not None and a.shape[1] != width):
        want = f"(frames, {width})" if width is not None else "(frames, n)"
        raise _fail(path, key, f"expected shape {want}, got {a.shape}", "check the motion's layout")
    if F is not None and a.shape[0] != F:
        raise _fail(path, key, f"has {a.shape[0]} frames but the motion has {F}", "all arrays need the same frame count")
    if a.shape[0] > MAX_FRAMES:
        raise _fail(path, key, f"has {a.shape[0]} frames, more than {MAX_FRAMES}", "split the motion")
    # Finite after the cast the player uses: 1e300 is finite in float64 but infinite in float32.
    with np.errstate(over="ignore", invalid="ignore"):
        a = a.astype(np.float32).astype(np.float64)
    if not np.isfinite(a).all():
        bad = int(np.argwhere(~np.isfinite(a))[0][0])
        raise _fail(path, key, f"holds NaN or infinite values (first at frame {bad})", "clean the motion")
    return a


def _fps(path, value, key):
    try:
        f = float(np.asarray(value).reshape(-1)[0]) if np.asarray(value).size else float("nan")
    except (TypeError, ValueError):
        f = float("nan")
    if not np.isfinite(f) or f <= 0:
        raise _fail(path, key, f"frame rate {value!r} is not a positive number", "pass --motion-fps")
    if not MIN_FPS <= f <= MAX_FPS:
        raise _fail(path, key, f"frame rate {f:g} is outside {MIN_FPS:g}..{MAX_FPS:g}", "pass --motion-fps")
    return f


def _from_fields(path, fields, F, fps, betas, **provenance):
    for n, w in PARAM_SIZES:
        fields.setdefault(n, np.zeros((F, w)))
    fields.setdefault("expression", np.zeros((F, 0)))
    fields.setdefault("transl", np.zeros((F, 3)))
    if F == 0:
        raise _fail(path, "frames", "the motion has zero frames", "pass a motion with at least one frame")
    return Motion(**{k: v.astype(np.float32) for k, v in fields.items()}, fps=fps,
                  betas=np.asarray(betas, np.float32).reshape(-1), **provenance)


def _read_npz(path, data, fps):
    keys = set(data.files)
    fields, F = {}, None
    rate_keys = [k for k in ("mocap_frame_rate", "mocap_framerate", "fps", "frame_rate") if k in keys]

    if "poses" in keys:
        poses = _array(path, data, "poses", None)
        F, W = poses.shape
        if W == 165:
            layout = {"global_orient": (0, 3), "body_pose": (3, 66), "jaw_pose": (66, 69), "leye_pose": (69, 72),
                      "reye_pose": (72, 75), "left_hand_pose": (75, 120), "right_hand_pose": (120, 165)}
        elif W == 156:
            layout = {"global_orient": (0, 3), "body_pose": (3, 66), "left_hand_pose": (66, 111),
                      "right_hand_pose": (111, 156)}
        else:
            raise _fail(path, "poses", f"expected 165 (SMPL-X) or 156 (SMPL+H) columns, got {W}",
                        "export the motion as AMASS SMPL-X")
        fields = {k: poses[:, a:b] for k, (a, b) in layout.items()}
        if "trans" in keys:
            fields["transl"] = _array(path, data, "trans", 3, F)
    elif "root_orient" in keys:
        fields["global_orient"] = _array(path, data, "root_orient", 3)
        F = fields["global_orient"].shape[0]
        if "pose_body" not in keys:
            raise _fail(path, "pose_body", "missing (the AMASS split layout needs it)", "add pose_body (F, 63)")
        fields["body_pose"] = _array(path, data, "pose_body", 63, F)
        if "pose_hand" in keys:
            h = _array(path, data, "pose_hand", 90, F)
            fields["left_hand_pose"], fields["right_hand_pose"] = h[:, :45], h[:, 45:]
        if "pose_jaw" in keys:
            fields["jaw_pose"] = _array(path, data, "pose_jaw", 3, F)
        if "pose_eye" in keys:
            e = _array(path, data, "pose_eye", 6, F)
            fields["leye_pose"], fields["reye_pose"] = e[:, :3], e[:, 3:]
        if "trans" in keys:
            fields["transl"] = _array(path, data, "trans", 3, F)
    elif "global_orient" in keys or "body_pose" in keys:
        for need in ("global_orient", "body_pose"):
            if need not in keys:
                raise _fail(path, need, "missing", f"add {need} (frames, {dict(PARAM_SIZES)[need]})")
        for n, w in PARAM_SIZES:
            if n in keys:
                fields[n] = _array(path, data, n, w, F)
                F = fields[n].shape[0]
        if "expression" in keys:
            fields["expression"] = _array(path, data, "expression", None, F)
        for t in ("transl", "trans"):
            if t in keys:
                fields["transl"] = _array(path, data, t, 3, F)
                break
    else:
        raise _fail(path, "poses", f"no SMPL-X pose keys (found {sorted(keys)[:8]})",
                    "pass an AMASS npz (poses, trans), or one with global_orient/body_pose/...")
    if rate_keys:
        rate = _fps(path, _read(path, data, rate_keys[0]), rate_keys[0])
    elif fps is not None:
        rate = _fps(path, fps, "--motion-fps")
    else:
        raise _fail(path, "mocap_frame_rate", "missing, so the frame rate is unknown", "pass --motion-fps")
    betas = np.zeros(0)
    if "betas" in keys:  # informative only: a bad one is dropped rather than refused
        try:
            b = np.asarray(data["betas"])
        except _READ_ERRORS:
            b = np.zeros(0)
        if b.dtype.kind in "fiu" and b.size and np.isfinite(b).all():
            betas = (b if b.ndim <= 1 else b.reshape(b.shape[0], -1)[0]).reshape(-1)
    if "poses" in keys or "root_orient" in keys:  # AMASS's own keys: its world is Z up
        from dwg.runtime.readers import amass_motion
        return amass_motion(path, data, fields, F, rate, betas)
    return _from_fields(path, fields, F, rate, betas, source="smplx-keys")


def _read_motionx(path, a, fps):
    if a.dtype.kind not in "fiu":
        raise _fail(path, "array", f"expected numbers, got dtype {a.dtype}", "pass a Motion-X (F, 322) array")
    if a.ndim != 2 or a.shape[1] != MOTIONX_COLUMNS:
        raise _fail(path, "array", f"expected shape (frames, {MOTIONX_COLUMNS}) (Motion-X), got {a.shape}",
                    "pass a Motion-X SMPL-X npy")
    if a.shape[0] > MAX_FRAMES:
        raise _fail(path, "array", f"has {a.shape[0]} frames, more than {MAX_FRAMES}", "split the motion")
    # Finite after the cast the player uses: 1e300 is finite in float64 but infinite in float32.
    with np.errstate(over="ignore", invalid="ignore"):
        a = a.astype(np.float32).astype(np.float64)
    if not np.isfinite(a).all():
        bad = int(np.argwhere(~np.isfinite(a))[0][0])
        raise _fail(path, "array", f"holds NaN or infinite values (first at frame {bad})", "clean the motion")
    if fps is None:
        raise _fail(path, "frame rate", "Motion-X files carry none", "pass --motion-fps (Motion-X is usually 30)")
    rate = _fps(path, fps, "--motion-fps")
    fields = {"global_orient": a[:, 0:3], "body_pose": a[:, 3:66], "left_hand_pose": a[:, 66:111],
              "right_hand_pose": a[:, 111:156], "jaw_pose": a[:, 156:159], "expression": a[:, 159:209],
              "transl": a[:, 309:312]}
    return _from_fields(path, fields, a.shape[0], rate, a[0, 312:322] if a.shape[0] else np.zeros(0),
                        source="motion-x")


def load_motion(path, fps: float | None = None, person: int | None = None, frame: str | None = None) -> Motion:
    """Read a motion file; ``fps`` is used where the file has no frame rate (it never overrides one).

    ``person``: which person of a 3DPW sequence; ``frame``: "world" or "camera" for a TRAM track.
    Pickles (AIST++, 3DPW, TalkSHOW, TRAM) are read by ``dwg.runtime.readers`` without running code.
    """
    path = os.fspath(path)
    what = "pass an AMASS .npz, Motion-X/TalkSHOW .npy, AIST++/3DPW/TalkSHOW .pkl or TRAM hps_track .npy"
    if not os.path.isfile(path):
        raise MotionError(f"{path}: file: does not exist; {what}")
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic[:1] == b"\x80" or path.lower().endswith((".pkl", ".pickle")):
        from dwg.runtime.readers import read_pickle_motion
        return read_pickle_motion(path, fps=fps, person=person, frame=frame)
    if magic[:4] != b"PK\x03\x04" and magic != b"\x93NUMPY":
        raise MotionError(f"{path}: file: not a numpy .npz/.npy file or a pickle; {what}")
    if magic == b"\x93NUMPY":
        from dwg.runtime.readers import npy_holds_objects
        if npy_holds_objects(path):  # np.save of a dict (TRAM): a pickle after the header
            from dwg.runtime.readers import read_pickle_motion
            return read_pickle_motion(path, fps=fps, person=person, frame=frame, npy=True)
    for flag, value in (("--person", person), ("--motion-frame", frame)):
        if value is not None:
            raise MotionError(f"{path}: {flag}: only 3DPW sequences (--person) and TRAM tracks (--motion-frame) "
                              "take it; leave it out")
    check_numpy_sizes(path)
    try:
        data = np.load(path, allow_pickle=False)
    except ValueError as e:
        msg = "pickled objects are not read" if "pickle" in str(e).lower() else "not a numpy .npz/.npy file"
        raise MotionError(f"{path}: file: {msg}; {what}") from None
    except (OSError, EOFError, zipfile.BadZipFile, KeyError, RuntimeError, zlib.error) as e:
        raise MotionError(f"{path}: file: unreadable ({type(e).__name__}); {what}") from None
    if isinstance(data, np.ndarray):
        from dwg.runtime.readers import TALKSHOW_COLUMNS, read_talkshow_npy
        if data.ndim == 2 and data.shape[1] == TALKSHOW_COLUMNS:
            return read_talkshow_npy(path, data, fps)
        return _read_motionx(path, data, fps)
    with data:
        try:
            return _read_npz(path, data, fps)
        except (zipfile.BadZipFile, EOFError, OSError, zlib.error) as e:
            raise MotionError(f"{path}: file: truncated or corrupt archive ({type(e).__name__}); "
                              "re-save the motion") from None


def check_numpy_sizes(path) -> None:
    """Refuse a .npy, or an .npz member, whose header declares more data than the file can hold.

    Read from the headers alone (nothing is decompressed or allocated): a stored member must hold
    its declared bytes; a deflated one may expand at most :data:`MAX_INFLATE` times (zlib's limit is
    about 1032), so a small file cannot declare a huge array.
    """
    try:
        if zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as zf:
                infos = zf.infolist()
                if len(infos) > 4096:
                    raise _fail(path, "file", f"{len(infos)} archive members", "save only the motion's arrays")
                for info in infos:
                    if not info.filename.endswith(".npy"):
                        continue
                    try:
                        with zf.open(info) as f:
                            need = npy_header_bytes(f)
                    except _READ_ERRORS as e:
                        raise _fail(path, info.filename[:-4], f"cannot be read ({type(e).__name__})",
                                    "re-save the motion with numpy") from None
                    limit = info.file_size if info.compress_type == zipfile.ZIP_STORED else info.compress_size * MAX_INFLATE
                    if need is not None and (need > info.file_size or need > limit):
                        raise _fail(path, info.filename[:-4], f"declares {need} bytes but the file holds fewer",
                                    "re-save the motion with numpy")
        else:
            with open(path, "rb") as f:
                need = npy_header_bytes(f)
            if need is not None and need > os.path.getsize(path):
                raise _fail(path, "file", f"declares {need} bytes but the file holds fewer", "re-save the motion")
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error, NotImplementedError, RuntimeError) as e:
        raise _fail(path, "file", f"unreadable ({type(e).__name__})", "re-save the motion with numpy") from None


MAX_INFLATE = 1100


def npy_header_bytes(f):
    """Bytes a .npy stream declares (header + data), from its header; None for object arrays."""
    from numpy.lib import format as npf

    try:
        version = npf.read_magic(f)
        shape, _, dtype = (npf.read_array_header_1_0(f) if version == (1, 0) else npf.read_array_header_2_0(f))
    except (ValueError, SyntaxError, TypeError) as e:
        raise OSError(str(e)) from None
    if dtype.hasobject:
        return None
    n = 1
    for d in shape:
        n *= int(d)
    return f.tell() + n * dtype.itemsize


# --------------------------------------------------------------------------- resampling


def resample(motion: Motion, fps: float) -> Motion:
    """Resample to ``fps`` (slerp for rotations, linear for translation and expression)."""
    if not np.isfinite(fps) or not MIN_FPS <= fps <= MAX_FPS:
        raise MotionError(f"fps: {fps!r} is not a frame rate in {MIN_FPS:g}..{MAX_FPS:g}; pass e.g. --fps 30")
    F = motion.num_frames
    if abs(fps - motion.fps) < 1e-9 or F == 1:
        return replace(motion, fps=float(fps))
    n_out = int(np.floor(motion.duration * fps + 1e-6)) + 1
    if n_out > MAX_FRAMES:  # before the (n_out, ...) arrays are allocated
        raise MotionError(f"fps: resampling {F} frames at {motion.fps:g} fps to {fps:g} fps gives {n_out} frames, "
                          f"more than {MAX_FRAMES}; pass a lower --fps or a shorter motion")
    t = np.arange(n_out) * (motion.fps / fps)  # in input frames
    i0 = np.clip(np.floor(t).astype(np.int64), 0, F - 1)
    i1 = np.minimum(i0 + 1, F - 1)
    w = (t - i0)[:, None]
    out = {}
    for n in ROTATION_PARAMS:
        a = getattr(motion, n).astype(np.float64).reshape(F, -1, 3)
        q = axis_angle_to_quat(a)
        qi = slerp(q[i0], q[i1], w[:, :, None])
        out[n] = quat_to_axis_angle(qi).reshape(n_out, -1).astype(np.float32)
    for n in ("transl", "expression"):
        a = getattr(motion, n).astype(np.float64)
        out[n] = ((1 - w) * a[i0] + w * a[i1]).astype(np.float32)
    if motion.pelvis_transform.ndim == 3:  # per frame (a moving camera's rotation): linear, like transl
        M = motion.pelvis_transform.astype(np.float64)
        out["pelvis_transform"] = ((1 - w[:, :, None]) * M[i0] + w[:, :, None] * M[i1]).astype(np.float32)
    return replace(motion, **out, fps=float(fps))


# --------------------------------------------------------------------------- the sample motion


def make_sample_motion(seconds: float = 2.0, fps: float = 30.0) -> dict:
    """A short procedural dance as a Y-up npz dict with the SMPL-X layer's keys (global_orient,
    body_pose, jaw/eye/hand poses, transl, fps): AMASS's own keys would say Z up.

    A step in place with swinging arms, a wave of the right hand, a head turn and an open jaw:
    enough motion in every part (body, hands, face) that a rendered clip shows it moving.
    """
    F = int(round(seconds * fps))
    t = np.arange(F) / fps
    ph = 2 * np.pi * t / seconds  # one full cycle over the clip
    poses = np.zeros((F, 165))
    body = poses[:, 3:66].reshape(F, 21, 3)  # a view: joint j - 1 of SMPL-X
    s = np.sin(ph)
    body[:, 0, 0] = -0.5 * np.maximum(s, 0)          # left hip flexes
    body[:, 1, 0] = -0.5 * np.maximum(-s, 0)         # right hip flexes
    body[:, 3, 0] = 0.9 * np.maximum(s, 0)           # left knee
    body[:, 4, 0] = 0.9 * np.maximum(-s, 0)          # right knee
    body[:, 15, 2] = -1.1 + 0.3 * s                  # left shoulder down from the T-pose
    body[:, 16, 2] = 1.1 + 0.3 * s                   # right shoulder
    body[:, 16, 2] = np.where(t > seconds / 2, -1.2 + 0.4 * np.sin(4 * ph), body[:, 16, 2])  # right arm waves up
    body[:, 18, 1] = -0.8                            # right elbow bends
    body[:, 14, 1] = 0.5 * np.sin(ph)                # head turns
    body[:, 2, 1] = 0.2 * np.sin(ph)                 # spine twists
    poses[:, 66] = 0.25 * (1 - np.cos(2 * ph))       # jaw opens and closes
    curl = 0.6 * (0.5 - 0.5 * np.cos(2 * ph))[:, None]  # fingers curl (about z; mirrored for the right)
    poses[:, 75:120].reshape(F, 15, 3)[:, :, 2] = curl
    poses[:, 120:165].reshape(F, 15, 3)[:, :, 2] = -curl
    poses[:, 1] = 0.3 * np.sin(ph)                   # the whole body turns a little
    trans = np.zeros((F, 3))
    trans[:, 1] = 0.03 * np.abs(np.sin(2 * ph))      # bob with the steps
    poses = poses.astype(np.float32)
    return {"global_orient": poses[:, 0:3], "body_pose": poses[:, 3:66], "jaw_pose": poses[:, 66:69],
            "leye_pose": poses[:, 69:72], "reye_pose": poses[:, 72:75], "left_hand_pose": poses[:, 75:120],
            "right_hand_pose": poses[:, 120:165], "transl": trans.astype(np.float32), "fps": np.array(fps),
            "betas": np.zeros(16, np.float32)}

"""TRAM tracks: ``hps/hps_track_<k>.npy`` (``np.save`` of a dict of CPU torch tensors, read as numpy by
the restricted unpickler: pred_rotmat (T, 24, 3, 3) SMPL in the camera frame, pred_shape (T, 10),
pred_trans (T, 1, 3) camera-frame transl, frame (T,) video frame indices) and the sequence's ``camera.npy`` (a dict: world_cam_R (N, 3, 3), world_cam_T (N, 3),
camera to world, with img_focal, img_center).

``frame="world"`` (the default when ``camera.npy`` sits beside the ``hps`` folder) puts each pose
in the SLAM world through its frame's camera; ``frame="camera"`` keeps the camera frame. Neither
frame is Y up by construction: the up axis is estimated from the root orientation and recorded.
Tracks may start late and have gaps: missing frames are interpolated (slerp, linear transl) and
the clip starts at the track's first frame. The video's frame rate is not in the files, so
``--motion-fps`` is needed.
"""
from __future__ import annotations

import os

import numpy as np

from dwg.runtime.motion import MotionError, _fail, _fps, axis_angle_to_quat, quat_to_axis_angle, slerp
from dwg.runtime.readers.safepickle import load_pickled_npy
from dwg.runtime.readers.smpl import smpl_motion
from dwg.runtime.readers.world import rotmat_to_axis_angle

TRAM_FRAMES = ("world", "camera")


def _numbers(path, d, key, shape_tail):
    if key not in d:
        raise _fail(path, key, "missing", "pass TRAM's hps_track_<k>.npy")
    a = np.asarray(d[key])
    if a.dtype.kind not in "fiu" or a.ndim != 1 + len(shape_tail) or tuple(a.shape[1:]) != shape_tail:
        raise _fail(path, key, f"expected numbers of shape (T, {', '.join(map(str, shape_tail))}), got "
                    f"{a.dtype} {a.shape}", "pass TRAM's hps_track_<k>.npy")
    a = a.astype(np.float64)
    if not np.isfinite(a).all():
        raise _fail(path, key, "holds NaN or infinite values", "clean the track")
    return a


def _fill_gaps(frames, rot, vecs):
    """Tracked frames -> every frame from the first to the last: rot (T, J, 3) slerped, vecs (T, n) lerped."""
    full = np.arange(frames[0], frames[-1] + 1)
    i1 = np.clip(np.searchsorted(frames, full, side="right"), 1, len(frames) - 1) if len(frames) > 1 else \
        np.zeros(len(full), np.int64)
    i0 = np.maximum(i1 - 1, 0)
    span = np.maximum(frames[i1] - frames[i0], 1)
    w = np.clip((full - frames[i0]) / span, 0.0, 1.0)[:, None]
    q = axis_angle_to_quat(rot)
    r = quat_to_axis_angle(slerp(q[i0], q[i1], w[:, :, None]))
    return full, r, [(1 - w) * v[i0] + w * v[i1] for v in vecs]


def tram_track_arrays(path, d):
    """The checked arrays of a TRAM ``hps_track_<k>.npy`` dict: pred_rotmat (T, 24, 3, 3), pred_trans
    (T, 3), pred_shape (T, 10) float64 and frame (T,) int64 (increasing video frame indices)."""
    rotmat = _numbers(path, d, "pred_rotmat", (24, 3, 3))
    T = rotmat.shape[0]
    trans = _numbers(path, d, "pred_trans", (1, 3)).reshape(-1, 3)
    shape = _numbers(path, d, "pred_shape", (10,))
    frames = np.asarray(d.get("frame", np.arange(T)))
    if T == 0 or trans.shape[0] != T or shape.shape[0] != T or frames.shape != (T,) or frames.dtype.kind not in "iu":
        raise _fail(path, "frame", f"pred_rotmat {rotmat.shape[0]}, pred_trans {trans.shape[0]}, pred_shape "
                    f"{shape.shape[0]} and frame {frames.shape} must count the same T > 0 tracked frames",
                    "pass TRAM's hps_track_<k>.npy")
    frames = frames.astype(np.int64)
    if (np.diff(frames) <= 0).any() or frames[0] < 0:
        raise _fail(path, "frame", "video frame indices must increase", "pass TRAM's hps_track_<k>.npy")
    return rotmat, trans, shape, frames


def read_tram(path, d, fps=None, frame=None, camera=None):
    """A TRAM track as a Y-up SMPL-X motion; ``camera``: the camera.npy dict (found beside hps/ if None)."""
    rotmat, trans, shape, frames = tram_track_arrays(path, d)
    T = rotmat.shape[0]
    if fps is None:
        raise _fail(path, "frame rate", "TRAM tracks carry none (it is the video's)", "pass --motion-fps")
    rate = _fps(path, fps, "--motion-fps")
    cam_path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(path))), "camera.npy")
    if frame is None:
        frame = "world" if camera is not None or os.path.isfile(cam_path) else "camera"
    if frame not in TRAM_FRAMES:
        raise MotionError(f"{path}: --motion-frame: {frame!r} is not one of {', '.join(TRAM_FRAMES)}; pick one")
    aa = rotmat_to_axis_angle(rotmat[:, :22])  # SMPL joints 0..21 (the two hand joints are dropped)
    full, aa, (trans,) = _fill_gaps(frames, aa, [trans])
    poses = np.concatenate([aa.reshape(len(full), 66), np.zeros((len(full), 6))], 1)
    notes = []
    if frames[0] > 0 or len(full) != T:
        notes.append(f"TRAM track: video frames {frames[0]}..{frames[-1]} ({len(full) - T} missing, interpolated)")
    rotation = shift = None
    if frame == "world":
        if camera is None:
            if not os.path.isfile(cam_path):
                raise MotionError(f"{path}: --motion-frame: world needs TRAM's camera.npy beside the hps folder "
                                  f"({cam_path} does not exist); pass --motion-frame camera")
            camera = load_pickled_npy(cam_path)
        if not isinstance(camera, dict):
            raise MotionError(f"{cam_path}: file: not TRAM's camera dict; pass the camera.npy TRAM wrote")
        R = _numbers(cam_path, camera, "world_cam_R", (3, 3))
        t = np.asarray(camera.get("world_cam_T", np.zeros((0, 3))))
        Tw = _numbers(cam_path, {"world_cam_T": t.reshape(t.shape[0], -1) if t.ndim >= 2 else t}, "world_cam_T", (3,))
        if frames[-1] >= min(len(R), len(Tw)):
            raise _fail(cam_path, "world_cam_R", f"{len(R)} cameras but the track reaches video frame {frames[-1]}",
                        "pass the camera.npy of the same video")
        rotation, shift = R[full], Tw[full]
    return smpl_motion(path, poses, trans, shape.mean(0), rate, f"tram-{frame}", rotation=rotation, shift=shift,
                       notes=notes)

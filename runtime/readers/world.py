"""Bringing a motion into dwg's world: Y up, metres, the root rotating about the pelvis.

A world rotation Q (the file's frame -> Y up) turns an SMPL(-X) root (R, t) into
``global_orient' = Q R`` and ``transl' = Q (J0 + t) - J0``: the body rotates about its rest pelvis
J0, not the origin (in SMPL-X the root joint pivots at J0 and ``transl`` is added after posing).
J0 belongs to the avatar (or to the body model that made the motion), so a reader applies
``Q R`` and ``Q t`` at load time and stores what is left, linear in the avatar's J0, as the
motion's ``pelvis_transform`` M: :meth:`Motion.params` adds ``M @ J0`` for the avatar it poses.
With the source body's own rest pelvis P known (an SMPL source with the SMPL model at hand),
``transl' = Q (P + t) - J0``: the reader stores ``Q (P + t)`` and M = -I.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from dwg.runtime.avatar import quat_from_rotmat, quat_to_rotmat
from dwg.runtime.motion import axis_angle_to_quat, quat_to_axis_angle


def _rx(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _rz(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# The file's up axis -> the rotation that takes it to +Y. "z" (AMASS) is R_x(-90): (x, y, z) -> (x, z, -y);
# "-y" (camera frames, TalkSHOW) is R_x(180), which also turns a body facing -Z towards +Z.
UP_ROTATIONS = {"y": np.eye(3), "z": _rx(-90), "-y": _rx(180), "-z": _rx(90), "x": _rz(90), "-x": _rz(-90)}
_AXES = {"x": (0, 1), "-x": (0, -1), "y": (1, 1), "-y": (1, -1), "z": (2, 1), "-z": (2, -1)}


def axis_angle_to_rotmat(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 3, 3)."""
    v = np.asarray(v, np.float64)
    return quat_to_rotmat(axis_angle_to_quat(v).reshape(-1, 4)).reshape(v.shape[:-1] + (3, 3))


def rotmat_to_axis_angle(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis-angle."""
    return quat_to_axis_angle(quat_from_rotmat(m))


def estimate_up(root_rotations: np.ndarray) -> str:
    """The world axis nearest the body's mean up direction: the roots' (F, 3, 3) +Y columns averaged.

    For files whose keys do not fix a frame (3DPW's world, TRAM's SLAM world or camera): people
    mostly stand, so their pelvis-to-spine direction points up.
    """
    up = np.asarray(root_rotations, np.float64)[..., :, 1].mean(0)
    i = int(np.argmax(np.abs(up)))
    return {0: "x", 1: "y", 2: "z"}[i] if up[i] >= 0 else {0: "-x", 1: "-y", 2: "-z"}[i]


def to_y_up(global_orient, transl, rotation, source_pelvis=None, shift=None):
    """Apply the world rotation (3, 3) or per frame (F, 3, 3) about the pelvis.

    Returns (global_orient', transl', pelvis_transform) as described in the module docstring;
    ``shift`` (F, 3) is a translation already in the target frame (a camera's position).
    """
    Q = np.asarray(rotation, np.float64)
    R = axis_angle_to_rotmat(global_orient)
    go = rotmat_to_axis_angle(Q @ R)
    t = np.asarray(transl, np.float64)
    if source_pelvis is not None:
        t = t + np.asarray(source_pelvis, np.float64)
    t = np.einsum("...ij,...j->...i", Q, t)
    if shift is not None:
        t = t + shift
    M = -np.broadcast_to(np.eye(3), Q.shape) if source_pelvis is not None else Q - np.eye(3)
    return go, t, np.ascontiguousarray(M, np.float32)


def into_world(motion, up_axis: str, rotation=None, source_pelvis=None, shift=None):
    """``motion`` (read in its file's frame) turned Y-up: ``rotation`` defaults to the up axis's own."""
    Q = UP_ROTATIONS[up_axis] if rotation is None else rotation
    go, t, M = to_y_up(motion.global_orient, motion.transl, Q, source_pelvis, shift)
    return replace(motion, global_orient=go.astype(np.float32), transl=t.astype(np.float32), pelvis_transform=M,
                   up_axis=up_axis)

"""Rotation maths in numpy: quaternions (wxyz), matrices, axis-angle, slerp and triangle frames.

The one home for these conversions: the player, the trainer and the exporter all import them from
here. Quaternions are (w, x, y, z); rotation matrices act on column vectors; axis-angle vectors have
the angle (radians) as their length. The torch twins used inside the exported graphs live in
``dwg.export.skinning``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["quat_to_rotmat", "quat_from_rotmat", "axis_angle_to_quat", "quat_to_axis_angle",
           "matrix_to_axis_angle", "six_d_to_matrix", "slerp", "triangle_frames"]


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """(N, 4) wxyz, any norm -> (N, 3, 3) rotation matrices (a zero quaternion gives identity)."""
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    q = np.where(norm > 0, quats / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)


def quat_from_rotmat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> unit wxyz quaternions (the numpy twin of the graph's construction)."""
    m = np.asarray(m, np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cands = np.stack([
        np.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
        np.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
        np.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], -1),
        np.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], -1)], -2)
    q = np.take_along_axis(cands, np.argmax(t, -1)[..., None, None], -2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def axis_angle_to_quat(v: np.ndarray) -> np.ndarray:
    """(..., 3) axis-angle -> (..., 4) unit quaternions wxyz."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(t/2)/t -> 1/2 as t -> 0
    k = np.where(angle > 1e-8, np.sin(half) / np.maximum(angle, 1e-12), 0.5 - angle**2 / 48.0)
    return np.concatenate([np.cos(half), v * k], axis=-1)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit quaternions wxyz -> (..., 3) axis-angle with angle in [0, pi]."""
    q = np.where(q[..., :1] < 0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-8, angle / np.maximum(s, 1e-12), 2.0 / np.maximum(q[..., :1], 1e-12))
    return q[..., 1:] * k


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """(...,3,3) rotations -> (...,3) axis-angle with angle in [0, pi], through a unit quaternion
    (stable near 0 and pi)."""
    return quat_to_axis_angle(quat_from_rotmat(R))


def six_d_to_matrix(six: np.ndarray) -> np.ndarray:
    """(...,3,2): two columns -> (...,3,3) rotation whose first two columns are their Gram-Schmidt
    orthonormalisation and the third their cross product."""
    a, b = six[..., 0], six[..., 1]
    c0 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - (c0 * b).sum(-1, keepdims=True) * c0
    c1 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([c0, c1, np.cross(c0, c1)], axis=-1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc slerp between unit quaternions (..., 4); t broadcasts as (..., 1)."""
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot).clip(max=1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    near = s < 1e-6
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(near, 1.0, s))
    w1 = np.where(near, t, np.sin(t * theta) / np.where(near, 1.0, s))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def triangle_frames(corners: np.ndarray) -> np.ndarray:
    """(..., 3 corners, 3) -> (..., 3, 3) frames, columns e1 (along v0->v1), e2, normal."""
    a, b = corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :]
    e1 = a / np.maximum(np.sqrt((a * a).sum(-1, keepdims=True)), 1e-20)
    n = np.cross(a, b)
    n = n / np.maximum(np.sqrt((n * n).sum(-1, keepdims=True)), 1e-20)
    return np.stack([e1, np.cross(n, e1), n], -1)

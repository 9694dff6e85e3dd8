"""SMPL bodies (AIST++, 3DPW, TRAM) as SMPL-X parameters.

SMPL's 24 joints are SMPL-X's first 22 plus two hand joints: SMPL joints 1..21 are SMPL-X
``body_pose`` joint for joint, the two hand joints (22, 23) are dropped and the hands rest
(flat). The bodies' pelvises differ, so the root is kept in place with
``transl_x = transl_smpl + pelvis_smpl(betas) - pelvis_x``: ``pelvis_smpl`` needs the SMPL model, a
user download, named by ``$DWG_SMPL_MODEL`` (an ``.npz`` with ``v_template`` (6890, 3), ``shapedirs``
(6890, 3, K), ``J_regressor`` (24, 6890)). Without it transl is kept (the motion says so once).
"""
from __future__ import annotations

import os
import zipfile
from dataclasses import replace

import numpy as np

from dwg.runtime.motion import MotionError, _from_fields
from dwg.runtime.readers.world import UP_ROTATIONS, axis_angle_to_rotmat, estimate_up, into_world

SMPL_MODEL_ENV = "DWG_SMPL_MODEL"
SMPL_POSE_WIDTH = 72
NO_SMPL_MODEL_NOTE = (f"SMPL body: no SMPL model (${SMPL_MODEL_ENV} unset), so transl is the SMPL root's as is; "
                      f"set {SMPL_MODEL_ENV} to an SMPL .npz (v_template, shapedirs, J_regressor) to correct "
                      "the pelvis offset between SMPL and SMPL-X")


def smpl_to_smplx(poses):
    """(F, 72) SMPL axis-angle -> {"global_orient" (F, 3), "body_pose" (F, 63)} (hand joints dropped)."""
    return {"global_orient": poses[:, 0:3], "body_pose": poses[:, 3:66]}


def smpl_pelvis(betas):
    """The SMPL rest pelvis (3,) for ``betas`` (B,), or (..., 3) for (..., B) betas (one per frame);
    None when ``$DWG_SMPL_MODEL`` is unset."""
    path = os.environ.get(SMPL_MODEL_ENV)
    if not path:
        return None
    fix = f"point {SMPL_MODEL_ENV} at an SMPL .npz with v_template, shapedirs and J_regressor (or unset it)"
    try:
        with np.load(path, allow_pickle=False) as m:
            v, dirs, jreg = (np.asarray(m[k], np.float64) for k in ("v_template", "shapedirs", "J_regressor"))
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, TypeError, AttributeError) as e:
        raise MotionError(f"{path}: {SMPL_MODEL_ENV}: unreadable SMPL model ({type(e).__name__}); {fix}") from None
    if v.ndim != 2 or v.shape[1] != 3 or dirs.shape[:2] != v.shape or jreg.ndim != 2 or jreg.shape[1] != v.shape[0]:
        raise MotionError(f"{path}: {SMPL_MODEL_ENV}: shapes v_template {v.shape}, shapedirs {dirs.shape}, "
                          f"J_regressor {jreg.shape} do not fit together; {fix}")
    b = np.asarray(betas, np.float64)
    b = b.reshape(-1) if b.ndim <= 1 else b
    b = b[..., : dirs.shape[2]]
    # the pelvis is linear in betas: its template position plus the regressed shape directions
    return jreg[0] @ v + b @ np.einsum("v,vck->ck", jreg[0], dirs[:, :, : b.shape[-1]]).T


def smpl_motion(path, poses, transl, betas, fps, source, up_axis=None, rotation=None, shift=None, notes=()):
    """An SMPL clip (poses (F, 72), transl (F, 3)) as a Y-up SMPL-X :class:`Motion`.

    ``up_axis`` None: estimated from the root orientation (files whose keys fix no frame).
    ``rotation`` (3, 3) or (F, 3, 3) and ``shift`` (F, 3): a frame change applied first (a camera's
    camera-to-world), see ``dwg.runtime.readers.world.to_y_up``.
    """
    fields = dict(smpl_to_smplx(poses), transl=transl)
    motion = _from_fields(path, fields, poses.shape[0], fps, betas, source=source, hands="flat")
    if up_axis is None:
        R = axis_angle_to_rotmat(motion.global_orient)
        up_axis = estimate_up(R if rotation is None else np.asarray(rotation, np.float64) @ R)
    Q = UP_ROTATIONS[up_axis] if rotation is None else UP_ROTATIONS[up_axis] @ np.asarray(rotation, np.float64)
    if shift is not None:
        shift = np.asarray(shift, np.float64) @ UP_ROTATIONS[up_axis].T
    pelvis = smpl_pelvis(betas)
    motion = replace(motion, notes=tuple(notes) + ((NO_SMPL_MODEL_NOTE,) if pelvis is None else ()))
    return into_world(motion, up_axis, Q, pelvis, shift)

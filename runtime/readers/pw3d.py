"""3DPW sequence ``.pkl`` (pickled by Python 2: read as latin1): per person P, poses (P, F, 72)
SMPL, trans (P, F, 3), betas (P, 10), at 30 fps (stored as lists of per-person arrays).

3DPW's keys fix no up axis; the reader takes the one the people's root orientations point to
(``dwg.runtime.readers.world.estimate_up``) and records it.
"""
from __future__ import annotations

import numpy as np

from dwg.runtime.motion import MotionError, _array, _fail, _fps
from dwg.runtime.readers.smpl import SMPL_POSE_WIDTH, smpl_motion

PW3D_FPS = 30.0


def _people(path, d, key):
    v = d.get(key)
    if v is None:
        raise _fail(path, key, "missing", "pass a 3DPW sequence pkl (poses, trans, betas per person)")
    return list(v) if isinstance(v, (list, tuple)) or (isinstance(v, np.ndarray) and v.ndim >= 2) else [v]


def num_people(d) -> int:
    return len(_people("", d, "poses"))


def read_3dpw_person(path, d, person=0, fps=None):
    """Person ``person`` of a 3DPW sequence as a Y-up SMPL-X motion."""
    poses_all, trans_all = _people(path, d, "poses"), _people(path, d, "trans")
    betas_all = _people(path, d, "betas") if "betas" in d else [np.zeros(10)] * len(poses_all)
    P = len(poses_all)
    if len(trans_all) != P or len(betas_all) != P:
        raise _fail(path, "trans", f"{len(trans_all)} people in trans, {len(betas_all)} in betas, {P} in poses",
                    "pass the pkl 3DPW ships")
    if not 0 <= person < P:
        raise MotionError(f"{path}: --person: {person} is not one of the {P} people (0..{P - 1}); pick one")
    poses = _array(path, {"poses": poses_all[person]}, "poses", SMPL_POSE_WIDTH)
    trans = _array(path, {"trans": trans_all[person]}, "trans", 3, poses.shape[0])
    betas = np.asarray(betas_all[person], np.float64).reshape(-1)
    if betas.dtype.kind not in "fiu" or not np.isfinite(betas).all():
        raise _fail(path, "betas", "not finite numbers", "pass the pkl 3DPW ships")
    rate = PW3D_FPS if fps is None else _fps(path, fps, "--motion-fps")
    notes = (f"3DPW: {P} people in the sequence; playing person {person} (choose with --person)",) if P > 1 else ()
    return smpl_motion(path, poses, trans, betas, rate, "3dpw", notes=notes)


def read_3dpw(path, d, fps=None):
    """Every person of a 3DPW sequence (for scenes), in the order the file lists them."""
    return [read_3dpw_person(path, d, p, fps) for p in range(num_people(d))]

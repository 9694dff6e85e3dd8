"""AIST++ motion ``.pkl``: smpl_poses (F, 72), smpl_trans (F, 3) in the capture's units,
smpl_scaling (1,) (transl = trans / scaling is metres), 60 fps, Y up, SMPL (hands rest)."""
from __future__ import annotations

import numpy as np

from dwg.runtime.motion import _array, _fail, _fps
from dwg.runtime.readers.smpl import SMPL_POSE_WIDTH, smpl_motion

AIST_FPS = 60.0


def read_aist(path, d, fps=None):
    poses = _array(path, d, "smpl_poses", SMPL_POSE_WIDTH)
    trans = _array(path, d, "smpl_trans", 3, poses.shape[0])
    scaling = np.asarray(d.get("smpl_scaling", np.ones(1)), np.float64).reshape(-1)
    if scaling.size != 1 or not np.isfinite(scaling).all() or scaling[0] <= 0:
        raise _fail(path, "smpl_scaling", f"{scaling.tolist()[:3]} is not one positive number",
                    "pass the pkl AIST++ ships")
    rate = AIST_FPS if fps is None else _fps(path, fps, "--motion-fps")
    return smpl_motion(path, poses, trans / scaling[0], np.zeros(10), rate, "aist++", up_axis="y")

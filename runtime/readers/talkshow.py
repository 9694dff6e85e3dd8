"""TalkSHOW outputs: the ``.npy`` array (F, 265) its demo writes and its ``.pkl`` parameter dicts.

``.npy`` columns: jaw 0:3, leye 3:6, reye 6:9, global_orient 9:12, body 12:75, lhand 75:120,
rhand 120:165, expression 165:265 (100 FLAME coefficients); no transl. ``.pkl``: body_pose_axis
(F, 21, 3), global_orient (F, 1, 3), jaw_pose, leye_pose, reye_pose, expression (F, 100), transl,
and 12-dim PCA hands. Both at 30 fps, hands relative to the SMPL-X hand mean, and a root of about
pi about x: TalkSHOW's world is Y down (camera-like), turned by R_x(180 deg) about the pelvis.
"""
from __future__ import annotations

import numpy as np

from dwg.runtime.motion import _array, _fail, _from_fields, _fps
from dwg.runtime.readers.world import into_world

TALKSHOW_COLUMNS = 265
TALKSHOW_FPS = 30.0
PCA_HANDS_NOTE = ("TalkSHOW hands: 12 PCA coefficients need SMPL-X's hands_components, which the player does "
                  "not have; hands rest")
_NPY_LAYOUT = {"jaw_pose": (0, 3), "leye_pose": (3, 6), "reye_pose": (6, 9), "global_orient": (9, 12),
               "body_pose": (12, 75), "left_hand_pose": (75, 120), "right_hand_pose": (120, 165),
               "expression": (165, 265)}


def _rate(path, fps):
    return TALKSHOW_FPS if fps is None else _fps(path, fps, "--motion-fps")


def read_talkshow_npy(path, a, fps=None):
    a = _array(path, {"array": a}, "array", TALKSHOW_COLUMNS)
    fields = {k: a[:, i:j] for k, (i, j) in _NPY_LAYOUT.items()}
    motion = _from_fields(path, fields, a.shape[0], _rate(path, fps), np.zeros(0), source="talkshow",
                          hands="relative")
    return into_world(motion, "-y")


def read_talkshow_pkl(path, d, fps=None):
    go = _array(path, d, "global_orient", 3)
    F = go.shape[0]
    fields = {"global_orient": go, "body_pose": _array(path, d, "body_pose_axis", 63, F)}
    for k in ("jaw_pose", "leye_pose", "reye_pose"):
        if k in d:
            fields[k] = _array(path, d, k, 3, F)
    if "expression" in d:
        fields["expression"] = _array(path, d, "expression", None, F)
    if "transl" in d:
        fields["transl"] = _array(path, d, "transl", 3, F)
    notes = ()
    for k in ("left_hand_pose", "right_hand_pose"):
        if k in d:
            h = _array(path, d, k, None, F)
            if h.shape[1] == 45:
                fields[k] = h
            elif h.shape[1] <= 45:
                notes = (PCA_HANDS_NOTE,)
            else:
                raise _fail(path, k, f"expected 12 PCA or 45 axis-angle columns, got {h.shape[1]}",
                            "pass the pkl TalkSHOW wrote")
    betas = np.asarray(d.get("betas", np.zeros(0)), np.float64).reshape(-1)
    motion = _from_fields(path, fields, F, _rate(path, fps), betas if np.isfinite(betas).all() else np.zeros(0),
                          source="talkshow", hands="relative", notes=notes)
    return into_world(motion, "-y")

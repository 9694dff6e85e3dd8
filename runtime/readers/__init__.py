"""Motion readers for the sources the paper animates with, beyond AMASS and Motion-X.

``dwg.runtime.motion.load_motion`` dispatches here: ``.pkl`` files and ``.npy`` files holding a
pickled dict go through :mod:`dwg.runtime.readers.safepickle` (nothing in them runs) and are told
apart by their keys; TalkSHOW's (F, 265) ``.npy`` arrays come straight from numpy.

=========  =============================  ==========  ===============  ==================
source     file                           frame rate  up axis          hands
=========  =============================  ==========  ===============  ==================
AMASS      .npz poses/trans/mocap_*       in file     Z                flat
TalkSHOW   .npy (F, 265) / .pkl           30          -Y (camera)      relative (PCA: rest)
AIST++     .pkl smpl_poses/smpl_trans     60          Y                SMPL: rest
3DPW       .pkl poses/trans/betas         30          estimated        SMPL: rest
TRAM       hps/hps_track_<k>.npy          --motion-fps  estimated      SMPL: rest
=========  =============================  ==========  ===============  ==================
"""
from __future__ import annotations

from dwg.runtime.motion import MotionError, load_motion
from dwg.runtime.readers.aist import read_aist
from dwg.runtime.readers.amass import amass_motion  # noqa: F401 (dwg.runtime.motion's AMASS step)
from dwg.runtime.readers.pw3d import read_3dpw, read_3dpw_person
from dwg.runtime.readers.safepickle import load_pickle, load_pickled_npy, npy_holds_objects  # noqa: F401
from dwg.runtime.readers.talkshow import TALKSHOW_COLUMNS, read_talkshow_npy, read_talkshow_pkl  # noqa: F401
from dwg.runtime.readers.tram import read_tram

# dwg.runtime.motion.load_motion imports this package (inside the function, when a file needs a
# reader) and never a reader module itself: the readers build on dwg.runtime.motion, not around it.


def read_pickle_motion(path, fps=None, person=None, frame=None, npy=False):
    """A motion from a pickle (``npy``: a ``.npy`` holding a pickled dict, as TRAM writes)."""
    d = load_pickled_npy(path) if npy else load_pickle(path)
    if not isinstance(d, dict):
        raise MotionError(f"{path}: pickle: holds a {type(d).__name__}, not a dict of arrays; pass the file "
                          "AIST++, 3DPW, TalkSHOW or TRAM wrote")
    if person is not None and "poses" not in d:
        raise MotionError(f"{path}: --person: only 3DPW sequences hold several people; leave it out")
    if frame is not None and "pred_rotmat" not in d:
        raise MotionError(f"{path}: --motion-frame: only TRAM tracks have a world and a camera frame; leave it out")
    if "smpl_poses" in d:
        return read_aist(path, d, fps)
    if "pred_rotmat" in d:
        return read_tram(path, d, fps, frame)
    if "body_pose_axis" in d:
        return read_talkshow_pkl(path, d, fps)
    if "poses" in d and "trans" in d:
        return read_3dpw_person(path, d, 0 if person is None else person, fps)
    keys = sorted(str(k) for k in d)[:8]
    raise MotionError(f"{path}: pickle: no motion keys (found {keys}); pass an AIST++ (smpl_poses), 3DPW (poses, "
                      "trans), TalkSHOW (body_pose_axis) pkl or a TRAM hps_track npy (pred_rotmat)")


def load_people(path, fps=None):
    """Every person of a 3DPW sequence as its own Motion (for scenes); one-person files give a list of one."""
    if str(path).lower().endswith((".pkl", ".pickle")):
        d = load_pickle(path)
        if isinstance(d, dict) and "poses" in d and "trans" in d and "smpl_poses" not in d:
            return read_3dpw(path, d, fps)
    return [load_motion(path, fps=fps)]

"""Track readers: the files real pose estimators write, converted to one :class:`Track` (numpy only).

- Motion-X ReEnact (the DreamWaltz-G authors' reenactment data): a COCO-style motion JSON, either
  on disk or inside the dataset zip as ``motion/<category>/<clip>.json``. One annotation per video
  frame, in frame order (as the authors' loader reads them), each with
  ``smplx_params``: root_orient 3, pose_body 63, pose_hand 90 (left | right), pose_jaw 3,
  face_expr 50, face_shape 100, trans 3, betas 10; and ``cam_params``: cam_R 3x3 and cam_T 3
  (OpenCV world -> camera), intrins [fx, fy, cx, cy] in pixels. Hands flat, 30 fps.
  ``face_shape`` (a FLAME face shape) has no SMPL-X counterpart and is dropped.
- SMPLer-X (its ``main/inference.py``): one ``smplx/{frame:05}_{box}.npz`` per frame and detected
  box (global_orient (1, 3), body_pose (21, 3), left/right_hand_pose (15, 3), jaw_pose (1, 3),
  betas (1, 10), expression (1, 10), transl (1, 3) in the camera frame) and
  ``meta/{frame:05}_{box}.json`` (focal [fx, fy], princpt [cx, cy] of that box's camera in image
  pixels, bbox [x, y, w, h]). The camera is the world (identity extrinsics), K changes every
  frame, hands are relative to the hand mean. Its demo numbers frames from 1 (ffmpeg's
  ``%06d.jpg``), so entry frame = file number - ``first_frame``. Box ids are per frame; one person
  is followed across frames by box overlap (:func:`follow_person`).
- TRAM (its ``scripts/estimate_humans.py``): an output folder with ``camera.npy`` (img_focal,
  img_center, world_cam_R/T camera -> world per video frame) and ``hps/hps_track_<k>.npy`` (one
  per tracked person: SMPL pred_rotmat (T, 24, 3, 3) in the camera frame, pred_shape, pred_trans,
  frame). Read as a camera-frame track (identity extrinsics, K from img_focal and img_center);
  world_cam_R/T only tell whether the real camera moved. SMPL joints 1..21 are SMPL-X body_pose,
  the hands rest; betas are SMPL's (kept, not applied). SMPL and SMPL-X pelvises differ by a few
  centimetres, so with the SMPL model named by ``$DWG_SMPL_MODEL`` the root is kept in place:
  transl = pred_trans + pelvis_smpl(pred_shape) per frame and ``pelvis_transform`` = -I, so the
  avatar gets ``transl - J0`` (:func:`dwg.runtime.readers.smpl.smpl_pelvis`, as the motion
  readers do); without it transl is SMPL's root translation as is (said in a note). Late starts
  and gaps stay gaps. The optional ``masks.npy`` (COCO RLE per frame) is read by :mod:`dwg.runtime.reenact.rle`.
- dwg's own track ``.npz`` (:func:`dwg.runtime.reenact.track.read_track_npz`).
"""
from __future__ import annotations

import json
import os
import re
import zipfile

import numpy as np

from dwg.runtime.reenact.track import (MAX_TRACK_ENTRIES, POSE_SIZES, Track, TrackError,
                                       read_npz_member, read_track_npz)

MOTIONX_FPS = 30.0
# A motion JSON is about 6 kB per frame: this is over 80 000 frames.
MAX_JSON_BYTES = 512 * 2**20
MAX_META_BYTES = 2**20
_SMPLERX_NAME = re.compile(r"^(\d+)_(\d+)\.npz$")


# --------------------------------------------------------------------------- Motion-X ReEnact

def _numbers(path, where, value, shape):
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TrackError.at(path, where, "is not a list of numbers", "check the motion JSON") from None
    if a.size != int(np.prod(shape)):
        raise TrackError.at(path, where, f"expected {int(np.prod(shape))} numbers {shape}, got shape {a.shape}",
                   "check the motion JSON")
    return a.reshape(shape)


def _motionx_json(path, clip):
    """(name for messages, parsed JSON) of a motion JSON file, or of ``clip`` inside a ReEnact zip."""
    if zipfile.is_zipfile(path):
        try:
            archive = zipfile.ZipFile(path)
        except (zipfile.BadZipFile, OSError) as e:
            raise TrackError.at(path, "file", f"unreadable zip ({type(e).__name__})", "pass the Motion-X ReEnact zip") from None
        with archive:
            motions = sorted(n for n in archive.namelist() if n.startswith("motion/") and n.endswith(".json"))
            if clip is None:
                if len(motions) != 1:
                    names = ", ".join(m[len("motion/"):-len(".json")] for m in motions[:4])
                    raise TrackError.at(path, "clip", f"the zip holds {len(motions)} clips ({names}, ...)",
                               "name one, e.g. music/Play_the_stringed_guqin_11_clip2")
                member = motions[0]
            else:
                c = clip[len("motion/"):] if clip.startswith("motion/") else clip
                member = "motion/" + (c if c.endswith(".json") else c + ".json")
                if member not in motions:
                    raise TrackError.at(path, "clip", f"{clip!r} is not in the zip (no {member})",
                               "name a clip as category/name, e.g. music/Play_the_stringed_guqin_11_clip2")
            name = f"{path}:{member}"
            info = archive.getinfo(member)
            if info.file_size > MAX_JSON_BYTES:
                raise TrackError.at(name, "file", f"{info.file_size} bytes is more than a motion JSON can be", "check the zip")
            try:
                with archive.open(member) as f:
                    return name, json.load(f)
            except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
                raise TrackError.at(name, "file", f"not readable JSON ({type(e).__name__})", "re-extract the clip") from None
    if clip is not None:
        raise TrackError.at(path, "clip", "a clip name needs the ReEnact zip, not a JSON", "pass the zip or drop the clip name")
    if os.path.getsize(path) > MAX_JSON_BYTES:
        raise TrackError.at(path, "file", f"{os.path.getsize(path)} bytes is more than a motion JSON can be", "check the file")
    try:
        with open(path, "rb") as f:
            return path, json.load(f)
    except (ValueError, OSError) as e:
        raise TrackError.at(path, "file", f"not readable JSON ({type(e).__name__})", "pass a Motion-X ReEnact motion JSON") from None


def read_motionx_reenact(path, clip: str | None = None) -> Track:
    """A Motion-X ReEnact motion: its JSON file, or the dataset zip and a clip name (category/name)."""
    path = os.fspath(path)
    name, data = _motionx_json(path, clip)
    anns = data.get("annotations") if isinstance(data, dict) else None
    if not isinstance(anns, list):
        raise TrackError.at(name, "annotations", "missing (not a COCO-style motion JSON)", "pass a Motion-X ReEnact motion")
    N = len(anns)
    if N == 0 or N > MAX_TRACK_ENTRIES:
        raise TrackError.at(name, "annotations", f"{N} annotations", f"a track needs 1 to {MAX_TRACK_ENTRIES} frames")
    smplx_keys = (("root_orient", "global_orient", 3), ("pose_body", "body_pose", 63), ("pose_hand", None, 90),
                  ("pose_jaw", "jaw_pose", 3), ("trans", "transl", 3))
    f = {n: np.zeros((N, w)) for n, w in POSE_SIZES}
    f.update(expression=np.zeros((N, 50)), betas=np.zeros((N, 10)), K=np.zeros((N, 3, 3)), viewmat=np.zeros((N, 4, 4)))
    for i, ann in enumerate(anns):
        where = f"annotations[{i}]"
        sp = ann.get("smplx_params") if isinstance(ann, dict) else None
        cp = ann.get("cam_params") if isinstance(ann, dict) else None
        if not isinstance(sp, dict):
            raise TrackError.at(name, f"{where}.smplx_params", "missing", "every annotation needs its SMPL-X fit")
        if not isinstance(cp, dict):
            raise TrackError.at(name, f"{where}.cam_params", "missing", "every annotation needs its camera")
        for key, dst, w in smplx_keys:
            if key not in sp:
                raise TrackError.at(name, f"{where}.smplx_params.{key}", "missing", f"add {key} ({w} numbers)")
            a = _numbers(name, f"{where}.smplx_params.{key}", sp[key], (w,))
            if dst is None:
                f["left_hand_pose"][i], f["right_hand_pose"][i] = a[:45], a[45:]
            else:
                f[dst][i] = a
        for key, dst, w in (("face_expr", "expression", 50), ("betas", "betas", 10)):
            if key in sp:
                f[dst][i] = _numbers(name, f"{where}.smplx_params.{key}", sp[key], (w,))
        for key in ("cam_R", "cam_T", "intrins"):
            if key not in cp:
                raise TrackError.at(name, f"{where}.cam_params.{key}", "missing", "every annotation needs cam_R, cam_T, intrins")
        f["viewmat"][i, :3, :3] = _numbers(name, f"{where}.cam_params.cam_R", cp["cam_R"], (3, 3))
        f["viewmat"][i, :3, 3] = _numbers(name, f"{where}.cam_params.cam_T", cp["cam_T"], (3,))
        f["viewmat"][i, 3, 3] = 1.0
        fx, fy, cx, cy = _numbers(name, f"{where}.cam_params.intrins", cp["intrins"], (4,))
        f["K"][i] = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    notes = ["Motion-X face_shape (FLAME) has no SMPL-X counterpart: dropped"]
    scales = {float(s) for s in (a["cam_params"].get("world_scale", 1.0) for a in anns)
              if isinstance(s, (int, float))}
    if scales - {1.0}:
        notes.append(f"Motion-X world_scale {sorted(scales)[:3]} is recorded by the dataset but not applied "
                     "(the authors' loader does not apply it either)")
    return Track(frame=np.arange(N), valid=np.ones(N, bool), **f, hands="flat", fps=MOTIONX_FPS, length=N,
                 source=name, notes=notes)


# --------------------------------------------------------------------------- SMPLer-X

def box_iou(a, b) -> float:
    """Intersection over union of two [x, y, w, h] boxes."""
    ax0, ay0, aw, ah = a
    bx0, by0, bw, bh = b
    iw = max(0.0, min(ax0 + aw, bx0 + bw) - max(ax0, bx0))
    ih = max(0.0, min(ay0 + ah, by0 + bh) - max(ay0, by0))
    inter = iw * ih
    union = aw * ah + bw * bh - inter
    return inter / union if union > 0 else 0.0


def follow_person(boxes: dict, person="auto", min_iou: float = 0.1) -> dict:
    """Pick one person across frames. ``boxes``: {frame: {box_id: [x, y, w, h]}}.

    The person starts as the largest box of the first frame that has any (``person="auto"``) or as
    box id ``person`` in the first frame that has that id; each later frame takes the box that
    overlaps the last picked one most, and has no entry when none overlaps by ``min_iou``
    (the last picked box is kept for matching, so a briefly missed person is found again).
    Returns {frame: box_id}.
    """
    frames = sorted(boxes)
    start, last = None, None
    for k, fr in enumerate(frames):
        if person == "auto" and boxes[fr]:
            last = max(boxes[fr], key=lambda b: (boxes[fr][b][2] * boxes[fr][b][3], -b))
        elif person != "auto" and int(person) in boxes[fr]:
            last = int(person)
        else:
            continue
        start = k
        break
    if start is None:
        return {}
    picked = {frames[start]: last}
    last_box = boxes[frames[start]][last]
    for fr in frames[start + 1:]:
        if not boxes[fr]:
            continue
        best = max(boxes[fr], key=lambda b: (box_iou(last_box, boxes[fr][b]), -b))
        if box_iou(last_box, boxes[fr][best]) >= min_iou:
            picked[fr] = best
            last_box = boxes[fr][best]
    return picked


def _meta(path):
    if os.path.getsize(path) > MAX_META_BYTES:
        raise TrackError.at(path, "file", "too large for a SMPLer-X meta JSON", "check the folder")
    try:
        with open(path, "rb") as f:
            meta = json.load(f)
    except (ValueError, OSError) as e:
        raise TrackError.at(path, "file", f"not readable JSON ({type(e).__name__})", "re-run SMPLer-X on that frame") from None
    if not isinstance(meta, dict):
        raise TrackError.at(path, "file", "not a JSON object", "re-run SMPLer-X on that frame")
    for key in ("focal", "princpt", "bbox"):
        if key not in meta:
            raise TrackError.at(path, key, "missing", "pass SMPLer-X's meta/ folder as written by its inference.py")
    return {k: _numbers(path, k, meta[k], (n,)) for k, n in (("focal", 2), ("princpt", 2), ("bbox", 4))}


def read_smplerx(folder, person="auto", first_frame: int = 1) -> Track:
    """A SMPLer-X output folder (``smplx/`` and ``meta/``), one person followed across frames."""
    folder = os.fspath(folder)
    sdir, mdir = os.path.join(folder, "smplx"), os.path.join(folder, "meta")
    for d in (sdir, mdir):
        if not os.path.isdir(d):
            raise TrackError.at(folder, os.path.basename(d) + "/", "missing", "pass the folder SMPLer-X's inference.py wrote")
    entries = {}
    for n in os.listdir(sdir):
        m = _SMPLERX_NAME.match(n)
        if m:
            entries.setdefault(int(m.group(1)), {})[int(m.group(2))] = n
    if not entries:
        raise TrackError.at(sdir, "files", "no {frame:05}_{box}.npz files", "pass the folder SMPLer-X's inference.py wrote")
    if len(entries) > MAX_TRACK_ENTRIES:
        raise TrackError.at(sdir, "files", f"{len(entries)} frames exceed the limit of {MAX_TRACK_ENTRIES}", "split the video")
    if min(entries) < first_frame:
        raise TrackError.at(sdir, "files", f"frame number {min(entries)} is below the first frame {first_frame}",
                   "pass first_frame=0 when the frames were numbered from 0")
    metas, boxes = {}, {}
    for fr, ids in entries.items():
        boxes[fr] = {}
        for b, n in ids.items():
            mp = os.path.join(mdir, n[:-4] + ".json")
            if not os.path.isfile(mp):
                raise TrackError.at(mp, "file", "missing (every smplx/ file needs its meta/ file)", "copy SMPLer-X's meta/ folder")
            metas[fr, b] = _meta(mp)
            boxes[fr][b] = metas[fr, b]["bbox"]
    picked = follow_person(boxes, person)
    if not picked:
        raise TrackError.at(folder, "person", f"box {person} appears in no frame", "pass --person auto or a box id of the first frame")
    frames = sorted(picked)
    N = len(frames)
    f = {n: np.zeros((N, w)) for n, w in POSE_SIZES}
    f.update(expression=np.zeros((N, 10)), betas=np.zeros((N, 10)), K=np.zeros((N, 3, 3)),
             viewmat=np.broadcast_to(np.eye(4), (N, 4, 4)).copy())
    keys = {n: w for n, w in POSE_SIZES}
    keys.update(expression=10, betas=10)
    for i, fr in enumerate(frames):
        b = picked[fr]
        p = os.path.join(sdir, entries[fr][b])
        try:
            data = np.load(p, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise TrackError.at(p, "file", f"not a readable .npz ({type(e).__name__})", "re-run SMPLer-X on that frame") from None
        with data:
            for k, w in keys.items():
                if k not in data.files:
                    raise TrackError.at(p, k, "missing", "pass the files SMPLer-X's inference.py wrote")
                a = read_npz_member(p, data, k, 1000)
                if a.size != w or a.dtype.kind not in "fiu":
                    raise TrackError.at(p, k, f"expected {w} numbers, got shape {a.shape} {a.dtype}", "re-run SMPLer-X")
                f[k][i] = a.reshape(w)
        (fx, fy), (cx, cy) = metas[fr, b]["focal"], metas[fr, b]["princpt"]
        f["K"][i] = [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    t = Track(frame=np.asarray(frames) - first_frame, valid=np.ones(N, bool), **f, hands="relative",
              source=folder, notes=[])
    t.notes.append(f"SMPLer-X: followed one person over {N} of {len(entries)} frames")
    return t


# --------------------------------------------------------------------------- TRAM

TRAM_TRACK = re.compile(r"^hps_track_(\d+)\.npy$")


def read_tram_track(folder, person="auto") -> Track:
    """A TRAM output folder (``camera.npy``, ``hps/hps_track_<k>.npy``) as a camera-frame track;
    ``person``: "auto" (the track with the most frames) or k."""
    from dwg.runtime.readers.safepickle import load_pickled_npy
    from dwg.runtime.readers.smpl import NO_SMPL_MODEL_NOTE, smpl_pelvis
    from dwg.runtime.readers.tram import tram_track_arrays
    from dwg.runtime.readers.world import rotmat_to_axis_angle

    folder = os.fspath(folder)
    hps = os.path.join(folder, "hps")
    tracks = {int(m.group(1)): n for n in (os.listdir(hps) if os.path.isdir(hps) else ())
              if (m := TRAM_TRACK.match(n))}
    if not tracks:
        raise TrackError.at(hps, "hps_track_<k>.npy", "no TRAM person tracks", "pass the folder TRAM wrote")
    cam_path = os.path.join(folder, "camera.npy")
    if not os.path.isfile(cam_path):
        raise TrackError.at(cam_path, "file", "missing", "pass the folder TRAM wrote (camera.npy beside hps/)")
    cam = load_pickled_npy(cam_path)
    if not isinstance(cam, dict):
        raise TrackError.at(cam_path, "file", f"holds a {type(cam).__name__}, not TRAM's camera dict", "pass TRAM's camera.npy")
    for key in ("img_focal", "img_center"):
        if key not in cam:
            raise TrackError.at(cam_path, key, "missing", "pass TRAM's camera.npy")
    focal = np.asarray(cam["img_focal"], np.float64).reshape(-1)
    centre = np.asarray(cam["img_center"], np.float64).reshape(-1)
    if focal.size != 1 or centre.size != 2 or not np.isfinite(np.r_[focal, centre]).all() or focal[0] <= 0:
        raise TrackError.at(cam_path, "img_focal", f"focal {focal.tolist()} and centre {centre.tolist()} are not a "
                            "positive focal length and a 2D point", "pass TRAM's camera.npy")
    if person == "auto":
        sizes = {}
        for k, n in tracks.items():
            sizes[k] = tram_track_arrays(os.path.join(hps, n), load_pickled_npy(os.path.join(hps, n)))
        k = max(sizes, key=lambda k: (sizes[k][0].shape[0], -k))
        rotmat, trans, shape, frames = sizes[k]
    else:
        k = int(person)
        if k not in tracks:
            raise TrackError.at(hps, "--person", f"no hps_track_{k}.npy (tracks: {sorted(tracks)})", "pick one of them")
        p = os.path.join(hps, tracks[k])
        d = load_pickled_npy(p)
        if not isinstance(d, dict):
            raise TrackError.at(p, "file", f"holds a {type(d).__name__}, not a TRAM track dict", "pass TRAM's output")
        rotmat, trans, shape, frames = tram_track_arrays(p, d)
    T = rotmat.shape[0]
    aa = rotmat_to_axis_angle(rotmat[:, :22]).reshape(T, 66)  # SMPL joints 0..21; the hand joints are dropped
    fx = float(focal[0])
    K = np.tile(np.array([[fx, 0.0, centre[0]], [0.0, fx, centre[1]], [0.0, 0.0, 1.0]]), (T, 1, 1))
    static = None
    if "world_cam_R" in cam and "world_cam_T" in cam:
        R = np.asarray(cam["world_cam_R"], np.float64)
        t = np.asarray(cam["world_cam_T"], np.float64).reshape(len(R), -1) if np.ndim(cam["world_cam_T"]) else None
        if R.ndim == 3 and t is not None and np.isfinite(R).all() and np.isfinite(t).all() and len(R):
            static = bool(np.allclose(R, R[0], atol=1e-4) and np.allclose(t, t[0], atol=1e-4))
    z = np.zeros((T, 45))
    notes = [f"TRAM: person track {k} of {len(tracks)}, video frames {frames[0]}..{frames[-1]} ({T} fitted)"]
    pelvis = smpl_pelvis(shape)
    if pelvis is None:
        notes.append(NO_SMPL_MODEL_NOTE)
        M = np.zeros((3, 3))
    else:  # transl_x = transl_smpl + pelvis_smpl(betas) - pelvis_x: the last term is the avatar's (M = -I)
        trans, M = trans + pelvis, -np.eye(3)
    return Track(frame=frames, valid=np.ones(T, bool), K=K, viewmat=np.tile(np.eye(4), (T, 1, 1)),
                 global_orient=aa[:, :3], body_pose=aa[:, 3:], left_hand_pose=z, right_hand_pose=z,
                 jaw_pose=np.zeros((T, 3)), transl=trans, expression=np.zeros((T, 0)), betas=shape, hands="flat",
                 source=os.path.join(hps, tracks[k]), notes=notes, static_camera=static, pelvis_transform=M)


def tram_masks(folder) -> str | None:
    """TRAM's ``masks.npy`` in ``folder`` when there is one."""
    p = os.path.join(os.fspath(folder), "masks.npy")
    return p if os.path.isfile(p) else None


# --------------------------------------------------------------------------- any of them

def load_track(path, clip: str | None = None, person="auto") -> Track:
    """Read any supported track: a dwg track ``.npz``, a Motion-X ReEnact JSON or zip (+ ``clip``),
    a SMPLer-X output folder (``person``: "auto" or the box id to follow) or a TRAM output folder
    (``person``: "auto" or the track number k)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        if os.path.isdir(os.path.join(path, "smplx")) and os.path.isdir(os.path.join(path, "meta")):
            return read_smplerx(path, person)
        if os.path.isfile(os.path.join(path, "camera.npy")) and os.path.isdir(os.path.join(path, "hps")):
            return read_tram_track(path, person)
        raise TrackError.at(path, "TRACK", "a folder that is neither SMPLer-X output (smplx/, meta/) nor TRAM output",
                   "pass a track file or a tracker's output folder")
    if not os.path.isfile(path):
        raise TrackError.at(path, "TRACK", "does not exist", "pass a track file or folder")
    with open(path, "rb") as f:
        magic = f.read(4)
    if path.endswith(".json") or magic[:1] in (b"{", b"["):
        return read_motionx_reenact(path, clip)
    if magic == b"PK\x03\x04":
        try:
            with zipfile.ZipFile(path) as z:
                is_track = "dwg_track_version.npy" in z.namelist()
        except (zipfile.BadZipFile, OSError) as e:
            raise TrackError.at(path, "TRACK", f"unreadable zip ({type(e).__name__})", "pass an intact file") from None
        return read_track_npz(path) if is_track else read_motionx_reenact(path, clip)
    raise TrackError(f"{path}: TRACK: not a track (dwg .npz, Motion-X ReEnact JSON or zip, SMPLer-X folder); "
                     "pass one of those")

"""Reenactment inputs: track readers against files in each tool's layout, person removal, compositing,
video I/O (frame rate, audio copy, odd sizes). Tiny sizes throughout."""
import json
import os
import zipfile
from fractions import Fraction

import numpy as np
import pytest

from dwg.runtime.reenact import (AudioMp4Writer, MedianBackground, RgbaPngWriter, Track, TrackError, VideoReader,
                                 dilate, even_size, fit_even, follow_person, inpaint, load_track, over,
                                 read_mask_folder, read_mask_video, read_motionx_reenact, read_smplerx,
                                 read_track_npz, remove_person, save_track, straight_rgba)
from dwg.runtime.reenact.track import PARAM_NAMES, POSE_SIZES
from dwg.runtime.video import VideoError


def _rot(axis_angle):
    import cv2

    return cv2.Rodrigues(np.asarray(axis_angle, np.float64))[0]


def _track(N=5, frames=None, valid=None, hands="flat"):
    rng = np.random.default_rng(3)
    frames = np.arange(N) if frames is None else np.asarray(frames)
    vm = np.tile(np.eye(4), (N, 1, 1))
    for i in range(N):
        vm[i, :3, :3] = _rot([0.1 * i, 0.2, -0.05])
        vm[i, :3, 3] = [0.1 * i, -0.2, 3.0]
    K = np.tile(np.array([[500.0, 0, 40.5], [0, 510.0, 20.25], [0, 0, 1]]), (N, 1, 1))
    f = {n: rng.normal(size=(N, w)).astype(np.float32) for n, w in POSE_SIZES}
    return Track(frame=frames, valid=np.ones(N, bool) if valid is None else np.asarray(valid), K=K, viewmat=vm,
                 expression=rng.normal(size=(N, 7)).astype(np.float32), betas=rng.normal(size=(N, 10)).astype(np.float32),
                 hands=hands, fps=25.0, source="test", **f)


# --------------------------------------------------------------------------- track type, own format

def test_track_npz_round_trip_keeps_every_field(tmp_path):
    t = _track(4, frames=[2, 3, 7, 9], valid=[True, False, True, True], hands="relative")
    p = tmp_path / "t.npz"
    save_track(t, p)
    assert [n for n in os.listdir(tmp_path) if n.startswith(".tmp")] == []
    r = read_track_npz(p)
    np.testing.assert_array_equal(r.frame, [2, 3, 7, 9])
    np.testing.assert_array_equal(r.valid, [True, False, True, True])
    for n in ("K", "viewmat") + PARAM_NAMES:
        np.testing.assert_array_equal(getattr(r, n), getattr(t, n), err_msg=n)
    assert r.hands == "relative" and r.fps == 25.0 and r.length is None
    r.check_video(10)
    with pytest.raises(TrackError, match=r"t.npz: frame: the track reaches video frame 9 but VIDEO has 9 frames"):
        r.check_video(9)
    # the entry of each video frame: absent frames and the not-valid entry are -1
    np.testing.assert_array_equal(r.entry_of_frames(11), [-1, -1, 0, -1, -1, -1, -1, 2, -1, 3, -1])
    assert load_track(p).frame.tolist() == [2, 3, 7, 9]
    # every key written is documented in the module docstring's table
    import dwg.runtime.reenact.track as mod
    with np.load(p) as d:
        for k in d.files:
            assert k in mod.__doc__ or k in PARAM_NAMES, k


def test_not_valid_entries_never_carry_nan():
    t = _track(3, valid=[True, False, True])
    bad = _track(3)
    bad.K[1] = np.nan
    bad.body_pose[1] = np.nan
    t2 = Track(**{**{k: getattr(bad, k) for k in ("frame", "K", "viewmat", "hands") + PARAM_NAMES},
                  "valid": t.valid})
    assert np.isfinite(t2.K).all() and np.isfinite(t2.body_pose).all()
    np.testing.assert_array_equal(t2.K[1], np.eye(3))
    np.testing.assert_array_equal(t2.body_pose[1], 0.0)


def _save_raw(path, t, **override):
    d = dict(dwg_track_version=np.int64(1), frame=t.frame, valid=t.valid, K=t.K, viewmat=t.viewmat,
             hands=np.str_(t.hands), fps=np.float64(25.0), **{n: getattr(t, n) for n in PARAM_NAMES})
    d.update(override)
    d = {k: v for k, v in d.items() if v is not None}
    np.savez(path, **d)


@pytest.mark.parametrize("field, value, words", [
    ("K", "nan", "K: holds NaN"),
    ("K", "zero_f", "K: not a pinhole"),
    ("viewmat", "singular", "viewmat: world-to-camera is not a rotation"),
    ("viewmat", "mirror", "viewmat: world-to-camera is not a rotation"),
    ("body_pose", "missing", "body_pose: missing"),
    ("frame", "unsorted", "frame: frame indices must be >= 0 and strictly increasing"),
    ("hands", "bogus", "hands:"),
])
def test_bad_tracks_are_refused_naming_file_and_field(tmp_path, field, value, words):
    t = _track(3)
    p = tmp_path / "bad.npz"
    K, vm = t.K.copy(), t.viewmat.copy()
    over_ = {}
    if value == "nan":
        K[1, 0, 2] = np.nan
        over_["K"] = K
    elif value == "zero_f":
        K[2, 0, 0] = 0
        over_["K"] = K
    elif value == "singular":
        vm[1, :3, :3] = 0
        over_["viewmat"] = vm
    elif value == "mirror":
        vm[1, :3, :3] = np.diag([1.0, 1.0, -1.0])
        over_["viewmat"] = vm
    elif value == "missing":
        over_["body_pose"] = None
    elif value == "unsorted":
        over_["frame"] = np.array([0, 2, 1])
    elif value == "bogus":
        over_["hands"] = np.str_("mean")
    _save_raw(p, t, **over_)
    with pytest.raises(TrackError) as e:
        read_track_npz(p)
    msg = str(e.value)
    assert msg.startswith(str(p)) and words in msg and "\n" not in msg, msg


def test_track_camera_projects_like_opencv():
    """Track K is in OpenCV's pixel convention; Track.camera is dwg's (+0.5 px): the same points land
    on the same pixels as cv2.projectPoints, shifted by exactly half a pixel."""
    import cv2

    t = _track(3)
    pts = np.array([[0.1, 0.2, 0.3], [-0.3, 0.1, 0.5], [0.0, -0.4, -0.2]])
    for i in range(3):
        rvec = cv2.Rodrigues(t.viewmat[i, :3, :3])[0]
        ref = cv2.projectPoints(pts, rvec, t.viewmat[i, :3, 3], t.K[i], None)[0].reshape(-1, 2)
        uv, depth = t.camera(i, 81, 41).project(pts)
        assert (depth > 0).all()
        np.testing.assert_allclose(uv - 0.5, ref, atol=1e-9)


def test_hand_conventions_convert_with_the_body_models_mean():
    t = _track(2, hands="relative")
    lm, rm = np.linspace(-1, 1, 45), np.linspace(2, 3, 45)
    flat = t.with_hands("flat", lm, rm)
    assert flat.hands == "flat"
    np.testing.assert_allclose(flat.left_hand_pose, t.left_hand_pose + lm, atol=1e-6)
    np.testing.assert_allclose(flat.right_hand_pose, t.right_hand_pose + rm, atol=1e-6)
    back = flat.with_hands("relative", lm, rm)
    np.testing.assert_allclose(back.left_hand_pose, t.left_hand_pose, atol=1e-6)
    p = t.params([1, 0], num_expression=9)
    assert p["expression"].shape == (2, 9) and (p["expression"][:, 7:] == 0).all()
    np.testing.assert_array_equal(p["body_pose"], t.body_pose[[1, 0]])
    assert p["leye_pose"].shape == (2, 3)


def test_static_camera_is_told_from_a_moving_one():
    t = _track(3)
    assert not t.is_static_camera()
    t.viewmat[:] = t.viewmat[0]
    assert t.is_static_camera()


# --------------------------------------------------------------------------- Motion-X ReEnact

def _motionx_json(N, tag=0.0):
    images, anns = [], []
    for i in range(N):
        images.append({"id": 100 + i, "image_id": 100 + i, "file_name": f"clip/{i + 1:06d}.png"})
        R = _rot([0.0, 0.3 + 0.01 * i, 0.0])
        anns.append({"id": 500 + i, "image_id": 100 + i, "smplx_params": {
            "root_orient": [1.0 + i + tag, 2.0, 3.0],
            "pose_body": list(np.arange(63) * 0.01 + i),
            "pose_hand": [10.0 + i] * 45 + [20.0 + i] * 45,
            "pose_jaw": [0.5, 0.0, -0.5 - i],
            "face_expr": list(np.arange(50) * 0.1 + i),
            "face_shape": [0.0] * 100,
            "trans": [0.1 * i, 0.2, 0.3],
            "betas": list(np.arange(10) * -0.1)},
            "cam_params": {"world_scale": 1.0, "cam_R": R.tolist(), "cam_T": [0.0, 0.5, 4.0 + i],
                           "intrins": [1000.0 + i, 1001.0, 320.5, 240.25]}})
    return {"images": images, "annotations": anns}


def test_motionx_reenact_json_fields_land_in_place(tmp_path):
    p = tmp_path / "clip.json"
    p.write_text(json.dumps(_motionx_json(4)))
    t = read_motionx_reenact(p)
    assert t.num_entries == 4 and t.hands == "flat" and t.fps == 30.0
    np.testing.assert_array_equal(t.frame, np.arange(4))
    np.testing.assert_allclose(t.global_orient[2], [3.0, 2.0, 3.0])
    np.testing.assert_allclose(t.body_pose[1], np.arange(63) * 0.01 + 1, atol=1e-6)
    np.testing.assert_allclose(t.left_hand_pose[3], 13.0)
    np.testing.assert_allclose(t.right_hand_pose[3], 23.0)
    np.testing.assert_allclose(t.jaw_pose[1], [0.5, 0.0, -1.5])
    np.testing.assert_allclose(t.expression[2], np.arange(50) * 0.1 + 2, atol=1e-5)
    np.testing.assert_allclose(t.transl[3], [0.3, 0.2, 0.3], atol=1e-6)
    np.testing.assert_allclose(t.betas[0], np.arange(10) * -0.1, atol=1e-6)
    np.testing.assert_allclose(t.viewmat[2, :3, :3], _rot([0, 0.32, 0]), atol=1e-12)
    np.testing.assert_allclose(t.viewmat[2, :3, 3], [0.0, 0.5, 6.0])
    np.testing.assert_allclose(t.K[1], [[1001.0, 0, 320.5], [0, 1001.0, 240.25], [0, 0, 1]])
    assert load_track(p).num_entries == 4
    assert t.length == 4
    save_track(t, tmp_path / "m.npz")
    assert read_track_npz(tmp_path / "m.npz").length == 4
    t.check_video(4)
    with pytest.raises(TrackError, match=r"clip.json: frames: the track is 4 frames long but VIDEO has 5"):
        t.check_video(5)


def test_motionx_reenact_notes_an_unapplied_world_scale(tmp_path):
    d = _motionx_json(2)
    p = tmp_path / "clip.json"
    p.write_text(json.dumps(d))
    assert not any("world_scale" in n for n in read_motionx_reenact(p).notes)
    d["annotations"][1]["cam_params"]["world_scale"] = 2.5
    p.write_text(json.dumps(d))
    assert any("world_scale [1.0, 2.5]" in n for n in read_motionx_reenact(p).notes)


def test_motionx_reenact_zip_picks_the_named_clip(tmp_path):
    z = tmp_path / "Motion-X-ReEnact.zip"
    with zipfile.ZipFile(z, "w") as f:
        f.writestr("video/music/a_clip1.mp4", b"")
        f.writestr("motion/music/a_clip1.json", json.dumps(_motionx_json(2, tag=0.0)))
        f.writestr("motion/kungfu/b_clip2.json", json.dumps(_motionx_json(3, tag=100.0)))
    t = read_motionx_reenact(z, "kungfu/b_clip2")
    assert t.num_entries == 3 and t.global_orient[0, 0] == pytest.approx(101.0)
    assert load_track(z, clip="music/a_clip1.json").num_entries == 2
    with pytest.raises(TrackError, match=r"Motion-X-ReEnact.zip: clip: the zip holds 2 clips"):
        read_motionx_reenact(z)
    with pytest.raises(TrackError, match=r"clip: 'nope' is not in the zip"):
        read_motionx_reenact(z, "nope")


@pytest.mark.parametrize("where, key, words", [
    ("smplx_params", "pose_body", "annotations[1].smplx_params.pose_body: missing"),
    ("cam_params", "intrins", "annotations[1].cam_params.intrins: missing"),
    ("cam_params", "cam_T", "annotations[1].cam_params.cam_T: expected 3 numbers"),
])
def test_motionx_reenact_bad_fields_name_the_annotation(tmp_path, where, key, words):
    d = _motionx_json(3)
    if words.endswith("missing"):
        del d["annotations"][1][where][key]
    else:
        d["annotations"][1][where][key] = [1.0, 2.0]
    p = tmp_path / "clip.json"
    p.write_text(json.dumps(d))
    with pytest.raises(TrackError) as e:
        read_motionx_reenact(p)
    assert str(e.value).startswith(f"{p}: {words}")


def test_motionx_reenact_singular_camera_is_refused(tmp_path):
    d = _motionx_json(3)
    d["annotations"][2]["cam_params"]["cam_R"] = [[1, 0, 0], [0, 1, 0], [0, 1, 0]]
    p = tmp_path / "clip.json"
    p.write_text(json.dumps(d))
    with pytest.raises(TrackError, match=r"clip.json: viewmat: .* at video frame 2"):
        read_motionx_reenact(p)


# --------------------------------------------------------------------------- SMPLer-X

def _smplerx_folder(root, layout):
    """layout: {file frame number: [(box id, person tag, bbox xywh)]}; person tag in transl z."""
    (root / "smplx").mkdir(parents=True)
    (root / "meta").mkdir()
    for fr, boxes in layout.items():
        for b, tag, bbox in boxes:
            name = f"{fr:05}_{b}"
            np.savez(root / "smplx" / f"{name}.npz",
                     global_orient=np.array([[0.1 * fr, 0.0, tag]]), body_pose=np.full((21, 3), tag + 0.01 * fr),
                     left_hand_pose=np.full((15, 3), -tag), right_hand_pose=np.full((15, 3), tag + 0.5),
                     jaw_pose=np.array([[tag, 0.0, 0.0]]), leye_pose=np.zeros((1, 3)), reye_pose=np.zeros((1, 3)),
                     betas=np.full((1, 10), tag), expression=np.full((1, 10), 2 * tag),
                     transl=np.array([[0.0, 0.0, tag]]))
            meta = {"focal": [800.0 + fr, 810.0 + fr], "princpt": [bbox[0] + 0.5 * bbox[2], bbox[1] + 0.5 * bbox[3]],
                    "bbox": list(bbox), "bbox_mmdet": list(bbox), "bbox_id": b, "img_path": f"x/{fr:06d}.jpg"}
            (root / "meta" / f"{name}.json").write_text(json.dumps(meta))


def test_smplerx_follows_one_person_across_box_ids(tmp_path):
    # person A (tag 1) walks right; person B (tag 2) stands far away; box ids swap at frame 3;
    # A is not detected at frame 4 (a gap); the tracker numbers frames from 1.
    A = lambda fr: (10.0 + 3 * fr, 20.0, 40.0, 90.0)  # noqa: E731
    B = (200.0, 30.0, 30.0, 70.0)
    layout = {1: [(0, 1.0, A(1)), (1, 2.0, B)], 2: [(0, 1.0, A(2)), (1, 2.0, B)],
              3: [(0, 2.0, B), (1, 1.0, A(3))], 4: [(0, 2.0, B)], 5: [(1, 2.0, B), (0, 1.0, A(5))]}
    _smplerx_folder(tmp_path, layout)
    t = read_smplerx(tmp_path)
    np.testing.assert_array_equal(t.frame, [0, 1, 2, 4])  # video frames: file number - 1, frame 4 missing
    np.testing.assert_allclose(t.transl[:, 2], 1.0)  # every entry is person A
    assert t.hands == "relative"
    np.testing.assert_array_equal(t.viewmat, np.tile(np.eye(4), (4, 1, 1)))
    np.testing.assert_allclose(t.body_pose[2], 1.0 + 0.03, atol=1e-6)
    np.testing.assert_allclose(t.global_orient[3], [0.5, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(t.left_hand_pose[0], -1.0)
    np.testing.assert_allclose(t.right_hand_pose[0], 1.5)
    np.testing.assert_allclose(t.expression[1], 2.0)
    # K per frame, off-centre principal point from that frame's box
    np.testing.assert_allclose(t.K[2], [[803.0, 0, 10 + 9 + 20.0], [0, 813.0, 65.0], [0, 0, 1]])
    # box id 1 of the first frame is person B, followed to the end
    tb = load_track(tmp_path, person=1)
    np.testing.assert_allclose(tb.transl[:, 2], 2.0)
    np.testing.assert_array_equal(tb.frame, [0, 1, 2, 3, 4])


def test_follow_person_starts_with_the_largest_box():
    boxes = {0: {0: [0, 0, 10, 10], 1: [50, 50, 30, 30]}, 1: {0: [52, 50, 30, 30], 1: [1, 0, 10, 10]}}
    assert follow_person(boxes) == {0: 1, 1: 0}
    assert follow_person(boxes, person=0) == {0: 0, 1: 1}
    assert follow_person(boxes, person=7) == {}


def test_smplerx_missing_key_and_meta_are_named(tmp_path):
    _smplerx_folder(tmp_path, {1: [(0, 1.0, (0, 0, 10, 30))], 2: [(0, 1.0, (0, 0, 10, 30))]})
    p = tmp_path / "smplx" / "00002_0.npz"
    d = dict(np.load(p))
    del d["body_pose"]
    np.savez(p, **d)
    with pytest.raises(TrackError, match=r"00002_0.npz: body_pose: missing"):
        read_smplerx(tmp_path)
    os.unlink(tmp_path / "meta" / "00001_0.json")
    with pytest.raises(TrackError, match=r"00001_0.json: file: missing"):
        read_smplerx(tmp_path)


def test_load_track_names_unsupported_inputs(tmp_path):
    (tmp_path / "tram" / "hps").mkdir(parents=True)
    np.save(tmp_path / "tram" / "camera.npy", np.zeros(3))
    with pytest.raises(TrackError, match="hps_track_<k>.npy: no TRAM person tracks"):
        load_track(tmp_path / "tram")
    (tmp_path / "x.bin").write_bytes(b"\x00\x01junk")
    with pytest.raises(TrackError, match=r"x.bin: TRACK: not a track"):
        load_track(tmp_path / "x.bin")


# --------------------------------------------------------------------------- person removal

def _scene(T=30, H=32, W=40, seed=0):
    """A textured static background, a moving occluder (its mask) and a small sensor noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    bg = np.stack([(xx * 6) % 256, (yy * 8) % 256, ((xx + yy) * 5) % 256], -1).astype(np.uint8)
    frames, masks = [], []
    for t in range(T):
        m = np.zeros((H, W), bool)
        x0 = 2 + t  # moves one pixel a frame
        m[6:26, x0:x0 + 10] = True
        f = bg.astype(np.int16) + rng.integers(-2, 3, size=bg.shape)
        f[m] = [250, 10, 200]  # the person
        frames.append(np.clip(f, 0, 255).astype(np.uint8))
        masks.append(m)
    return bg, frames, masks


def test_median_background_restores_a_static_scene_and_stays_bounded():
    bg, frames, masks = _scene()
    H, W = bg.shape[:2]
    mb = MedianBackground(H, W, capacity=8, seed=1)
    nbytes = mb.nbytes
    for f, m in zip(frames, masks):
        mb.add(f, dilate(m, 1))
    assert mb.nbytes == nbytes == 8 * H * W * 3 + H * W * 8  # bounded: capacity, not video length
    assert mb.frames == 30 and mb.count.max() == 30
    clean, unseen = mb.background()
    assert not unseen.any()
    for f, m in zip(frames[::7], masks[::7]):
        out = remove_person(f, dilate(m, 1), clean)
        err = np.abs(out.astype(float) - bg)[m].mean()
        assert err <= 3.0, err
        np.testing.assert_array_equal(out[~dilate(m, 1)], f[~dilate(m, 1)])  # the rest is the frame's own


def test_median_equals_the_direct_masked_median():
    """With room for every sample the reservoir holds all of them: the median is numpy's."""
    rng = np.random.default_rng(5)
    T, H, W = 9, 6, 7
    frames = rng.integers(0, 256, size=(T, H, W, 3)).astype(np.uint8)
    masks = rng.random((T, H, W)) < 0.4
    masks[:, 0, 0] = True  # never seen: inpainted, flagged
    mb = MedianBackground(H, W, capacity=T)
    for f, m in zip(frames, masks):
        mb.add(f, m)
    clean, unseen = mb.background()
    assert unseen[0, 0] and unseen.sum() == 1
    ref = np.ma.median(np.ma.masked_array(frames.astype(float), np.broadcast_to(masks[..., None], frames.shape)), 0)
    want = np.floor(ref.filled(0) + 0.5)
    np.testing.assert_array_equal(clean[~unseen], want[~unseen])


def test_reservoir_samples_uniformly():
    """Reservoir sampling keeps each of n samples with probability K / n: the mean of a ramp survives."""
    H, W, K, T = 40, 50, 4, 64
    mb = MedianBackground(H, W, capacity=K, seed=2)
    for t in range(T):
        mb.add(np.full((H, W, 3), t * 4, np.uint8), np.zeros((H, W), bool))
    kept = mb.samples[:, :, 0].astype(float) / 4  # frame indices held
    assert abs(kept.mean() - (T - 1) / 2) < 1.0  # 8000 draws; a biased (first-K) reservoir gives 1.5


def test_inpaint_fills_a_small_hole_in_a_smooth_frame():
    yy, xx = np.mgrid[0:40, 0:48]
    frame = np.stack([xx * 4, yy * 5, 100 + 0 * xx], -1).astype(np.uint8)
    mask = np.zeros((40, 48), bool)
    mask[18:22, 20:25] = True
    hole = frame.copy()
    hole[mask] = 255
    out = inpaint(hole, mask)
    assert np.abs(out.astype(float) - frame)[mask].mean() <= 3.0
    np.testing.assert_array_equal(out[~mask], hole[~mask])
    np.testing.assert_array_equal(remove_person(hole, mask), out)
    half = inpaint(hole, mask, scale=2)  # a half-size fill, upsampled into the mask only
    assert np.abs(half.astype(float) - frame)[mask].mean() <= 3.0
    np.testing.assert_array_equal(half[~mask], hole[~mask])


def test_dilate_grows_by_the_radius():
    m = np.zeros((21, 21), bool)
    m[10, 10] = True
    d = dilate(m, 3)
    assert d[10, 7] and d[10, 13] and d[7, 10] and not d[10, 6] and not d[6, 6]


def test_dilate_of_the_mask_box_and_masked_paste_match_whole_frame_references():
    import cv2

    rng = np.random.default_rng(7)
    for k in range(40):
        h, w = (int(x) for x in rng.integers(4, 50, 2))
        m = rng.random((h, w)) < rng.choice([0.0, 0.01, 0.1])
        if k % 4 == 1:
            m[0, w - 1] = m[h - 1, 0] = True  # the box reaches the frame's edges
        r = int(rng.integers(1, 12))
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        np.testing.assert_array_equal(dilate(m, r), cv2.dilate(m.astype(np.uint8), kernel) > 0, err_msg=str((h, w, r)))
        f, bg = (rng.integers(0, 256, (h, w, 3)).astype(np.uint8) for _ in range(2))
        want = f.copy()
        want[m] = bg[m]
        np.testing.assert_array_equal(remove_person(f, m, bg), want)


def test_masks_from_png_folder_and_video(tmp_path):
    import cv2

    _, _, masks = _scene(T=4)
    H, W = masks[0].shape
    (tmp_path / "m").mkdir()
    for i, m in enumerate(masks):
        cv2.imwrite(str(tmp_path / "m" / f"{i:04d}.png"), m.astype(np.uint8) * 255)
    got = list(read_mask_folder(tmp_path / "m", W, H))
    assert len(got) == 4 and all((g == m).all() for g, m in zip(got, masks))
    with pytest.raises(TrackError, match=r"0000.png: mask of frame 0: size 40x32 differs from the video's 42x32"):
        next(read_mask_folder(tmp_path / "m", 42, 32))
    with AudioMp4Writer(tmp_path / "m.mp4", W, H, 10) as w:
        for m in masks:
            w.write(np.repeat(m[..., None], 3, -1).astype(np.uint8) * 255)
    got = list(read_mask_video(tmp_path / "m.mp4", W, H))
    assert len(got) == 4
    assert np.mean([(g != m).mean() for g, m in zip(got, masks)]) < 0.01  # lossy codec at the edges only


# --------------------------------------------------------------------------- compositing

def test_over_is_premultiplied_over():
    rng = np.random.default_rng(0)
    a = rng.random((5, 6, 1)).astype(np.float32)
    rgba = np.concatenate([rng.random((5, 6, 3)).astype(np.float32) * a, a], -1)
    bg = rng.integers(0, 256, (5, 6, 3)).astype(np.uint8)
    want = np.empty((5, 6, 3))
    for i in range(5):
        for j in range(6):
            for c in range(3):
                want[i, j, c] = rgba[i, j, c] * 255 + (1 - rgba[i, j, 3]) * bg[i, j, c]
    got = over(rgba, bg).astype(int)
    ref = np.floor(np.clip(want, 0, 255) + 0.5)
    assert np.abs(got - ref).max() <= 1 and (got == ref).mean() > 0.95  # float32 vs float64 at .5 ties
    assert np.abs(over(rgba, bg.astype(np.float32) / 255).astype(int) - got).max() <= 1
    # alpha 0 shows the background; alpha 1 shows the colour
    clear = np.zeros((5, 6, 4), np.float32)
    np.testing.assert_array_equal(over(clear, bg), bg)
    # in place: the frame itself becomes the composite
    frame = bg.copy()
    assert over(rgba, frame, out=frame) is frame
    np.testing.assert_array_equal(frame, got)
    with pytest.raises(ValueError, match="out"):
        over(rgba, bg, out=np.zeros((5, 6, 3), np.float32))


def test_straight_alpha_layer_round_trips(tmp_path):
    import cv2

    rng = np.random.default_rng(1)
    a = np.round(rng.random((4, 5, 1)) * 255).astype(np.float32) / 255
    a[0, 0] = 0
    rgb = rng.random((4, 5, 3)).astype(np.float32)
    rgba = np.concatenate([rgb * a, a], -1)
    s = straight_rgba(rgba)
    assert (s[0, 0] == 0).all()
    ok = a[..., 0] > 0.2  # un-premultiplying amplifies rounding where alpha is small
    np.testing.assert_allclose(s[..., :3][ok] / 255, rgb[ok], atol=1 / 255 + 1e-6)
    with RgbaPngWriter(tmp_path / "layer") as w:
        w.write(rgba)
        w.write(rgba)
    back = cv2.imread(str(tmp_path / "layer" / "frame_000001.png"), cv2.IMREAD_UNCHANGED)
    assert back.shape == (4, 5, 4)
    np.testing.assert_array_equal(back[..., [2, 1, 0, 3]], s)
    with pytest.raises(VideoError, match="--layer"):
        RgbaPngWriter(tmp_path / "layer")


# --------------------------------------------------------------------------- video I/O

def _source_clip(path, n=12, rate=Fraction(30000, 1001), size=(65, 49), sr=44100, frame=None):
    """A video with an AAC audio track, made with PyAV (H.264 in yuv444p, so odd sizes work too).
    ``frame(i)`` gives frame i as (H, W, 3) uint8 (default: flat grey levels). benchmarks/ uses it too."""
    import av

    W, H = size
    out = av.open(str(path), "w")
    v = out.add_stream("libx264", rate=rate)
    v.width, v.height, v.pix_fmt = W, H, "yuv444p"
    a = out.add_stream("aac", rate=sr)
    a.layout = "mono"
    for i in range(n):
        img = np.full((H, W, 3), (10 + 18 * i) % 256, np.uint8) if frame is None else frame(i)
        f = av.VideoFrame.from_ndarray(img, format="rgb24")
        f.pts = i
        for p in v.encode(f):
            out.mux(p)
    T = int(sr * n / rate)
    sig = (0.3 * np.sin(2 * np.pi * 440 * np.arange(T) / sr)).astype(np.float32)
    for k in range(0, T, 1024):
        af = av.AudioFrame.from_ndarray(sig[None, k:k + 1024], format="fltp", layout="mono")
        af.sample_rate, af.pts = sr, k
        for p in a.encode(af):
            out.mux(p)
    for s in (v, a):
        for p in s.encode():
            out.mux(p)
    out.close()


def _packets(path, kind):
    import av

    with av.open(str(path)) as c:
        s = c.streams.audio[0] if kind == "audio" else c.streams.video[0]
        return [(p.pts, bytes(p)) for p in c.demux(s) if p.size]


def test_video_keeps_rate_and_copies_audio_with_odd_size_padded(tmp_path):
    import av

    src, dst = tmp_path / "src.mp4", tmp_path / "out.mp4"
    _source_clip(src)
    with VideoReader(src) as r:
        assert (r.width, r.height, r.fps, r.has_audio) == (65, 49, Fraction(30000, 1001), True)
        W, H, note = even_size(r.width, r.height)
        assert (W, H) == (66, 50) and "65x49" in note and "padded" in note
        frames = []
        with AudioMp4Writer(dst, W, H, r.fps, audio_from=src, audio_start=r.start_time) as w:
            for f in r:
                g = fit_even(f)
                np.testing.assert_array_equal(g[:49, :65], f)
                np.testing.assert_array_equal(g[49, :65], f[48])
                w.write(g)
                frames.append(f)
    assert len(frames) == 12
    with av.open(str(dst)) as c:
        vs = c.streams.video[0]
        assert vs.average_rate == Fraction(30000, 1001) and (vs.width, vs.height) == (66, 50)
        n = sum(1 for _ in c.decode(vs))
    assert n == 12
    src_audio, out_audio = _packets(src, "audio"), _packets(dst, "audio")
    # copied, not re-encoded: the same packets, up to the end of the last video frame
    assert len(out_audio) >= len(src_audio) - 1 and out_audio == src_audio[:len(out_audio)]
    assert [n for n in os.listdir(tmp_path) if n.startswith(".tmp")] == []


def test_audio_is_trimmed_with_the_frames(tmp_path):
    import av

    src, dst = tmp_path / "src.mp4", tmp_path / "out.mp4"
    _source_clip(src, n=30, rate=Fraction(25), size=(64, 48))
    with VideoReader(src) as r:
        start = 10  # frames 10..19 only
        with AudioMp4Writer(dst, 64, 48, r.fps, audio_from=src, audio_start=r.start_time + start / r.fps) as w:
            for i, f in enumerate(r):
                if start <= i < 20:
                    w.write(f)
    with av.open(str(dst)) as c:
        a = c.streams.audio[0]
        times = [float(p.pts * a.time_base) for p in c.demux(a) if p.size]
    assert -0.03 < times[0] <= 0.0  # the packet straddling the cut is kept
    assert 0.36 <= times[-1] < 0.4  # ten frames at 25 fps = 0.4 s of audio, packets of 23 ms


def test_crop_mode_and_even_sizes():
    assert even_size(64, 48) == (64, 48, None)
    assert even_size(65, 49, "crop")[:2] == (64, 48)
    f = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    np.testing.assert_array_equal(fit_even(f, "crop"), f[:4, :6])


def test_unreadable_videos_are_named(tmp_path):
    p = tmp_path / "broken.mp4"
    p.write_bytes(b"not a video at all")
    with pytest.raises(VideoError, match=r"broken.mp4: VIDEO: not a readable video"):
        VideoReader(p)
    with pytest.raises(VideoError, match=r"nothing.mp4: --background: does not exist"):
        VideoReader(tmp_path / "nothing.mp4", what="--background")

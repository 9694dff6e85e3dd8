"""Motion readers for AMASS, TalkSHOW, AIST++, 3DPW and TRAM, each fed files built in the exact layout
its tool writes: distinctive values land in the right joints, frame rate, up axis and hands come out
right, an AMASS standing pose stands up through the sample avatar, pickles never run code, and bad
input is one line with exit 2 through dwg-play."""
import os
import pickle
import struct

import numpy as np
import pytest

from dwg.runtime.motion import Motion, MotionError, load_motion, make_sample_motion, resample
from dwg.runtime.play import camera_path, main, sample_paths
from dwg.runtime.player import motion_anchor
from dwg.runtime.readers import load_people
from dwg.runtime.readers.smpl import NO_SMPL_MODEL_NOTE, SMPL_MODEL_ENV
from dwg.runtime.readers.world import UP_ROTATIONS, axis_angle_to_rotmat, into_world, rotmat_to_axis_angle

PELVIS, HEAD = 0, 15


def rx(a):
    return axis_angle_to_rotmat(np.array([a, 0.0, 0.0]))


def ry(a):
    return axis_angle_to_rotmat(np.array([0.0, a, 0.0]))


@pytest.fixture(scope="module")
def avatar():
    from dwg.runtime.avatar import Avatar
    return Avatar.load(sample_paths()[0])


def standing_amass(F=3):
    """A person standing in AMASS's Z-up world: the root maps the body's +Y (up the spine) to +Z."""
    poses = np.zeros((F, 165), np.float64)
    poses[:, 0] = np.pi / 2
    trans = np.tile([0.1, -0.2, 0.9], (F, 1))
    return poses, trans


def test_amass_layouts_stand_upright_through_the_sample_avatar(tmp_path, avatar):
    poses, trans = standing_amass()
    F = len(poses)
    expr = np.zeros((F, 10))
    expr[:, 3] = 0.5
    np.savez(tmp_path / "stageii.npz", poses=poses, trans=trans, mocap_frame_rate=np.array(120.0), betas=np.zeros(16),
             gender=np.array("neutral"), surface_model_type=np.array("smplx"), expression=expr)
    np.savez(tmp_path / "split.npz", root_orient=poses[:, :3], pose_body=poses[:, 3:66], pose_hand=poses[:, 75:165],
             pose_jaw=poses[:, 66:69], pose_eye=poses[:, 69:75], trans=trans, mocap_frame_rate=np.array(120.0))
    smplh = np.concatenate([poses[:, :66], poses[:, 75:165]], 1)
    np.savez(tmp_path / "smplh.npz", poses=smplh, trans=trans, mocap_framerate=np.array(120.0), betas=np.zeros(16))
    J0 = avatar.asset.skeleton.rest_joints[PELVIS].astype(np.float64)
    for name in ("stageii.npz", "split.npz", "smplh.npz"):
        m = load_motion(tmp_path / name)
        assert m.fps == 120 and m.up_axis == "z" and m.hands == "flat", name
        joints = avatar.pose(m.params(0, F, avatar.num_expression, rest_pelvis=J0)).joints[0].astype(np.float64)
        pelvis, head = joints[PELVIS], joints[HEAD]
        up = head - pelvis
        assert up[1] > 0.3 and abs(up[0]) < 0.05 and abs(up[2]) < 0.08, (name, up)  # head above pelvis in +Y
        # The pelvis lands where AMASS puts it, (x, y, z) -> (x, z, -y): Q (J0 + t).
        np.testing.assert_allclose(pelvis, UP_ROTATIONS["z"] @ (J0 + trans[0]), atol=2e-5, err_msg=name)
    m = load_motion(tmp_path / "stageii.npz")
    assert m.expression.shape == (F, 10) and np.all(m.expression[:, 3] == np.float32(0.5))
    # Read as if it were Y up (no conversion), the same frame lies along Z: the conversion is what stands it up.
    lying = avatar.pose({"global_orient": poses[:1, :3].astype(np.float32)}).joints[0]
    assert abs(lying[HEAD, 2] - lying[PELVIS, 2]) > 0.3 and abs(lying[HEAD, 1] - lying[PELVIS, 1]) < 0.1


def test_sample_motion_is_y_up_keys_and_stands(avatar):
    m = load_motion(sample_paths()[1])
    assert m.source == "smplx-keys" and m.up_axis == "y" and not m.pelvis_transform.any()
    joints = avatar.pose(m.params(0, 1, avatar.num_expression, rest_pelvis=avatar.asset.skeleton.rest_joints[0])).joints[0]
    assert joints[HEAD, 1] - joints[PELVIS, 1] > 0.3
    assert sorted(np.load(sample_paths()[1]).files) == sorted(make_sample_motion())


# --------------------------------------------------------------------------- TalkSHOW


def talkshow_array(F=4):
    """TalkSHOW's demo output: (F, 265) float32, root ~pi about x, no transl."""
    a = np.zeros((F, 265), np.float32)
    a[:, 0] = 0.21                      # jaw about x
    a[:, 3 + 1] = 0.05                  # leye
    a[:, 6 + 2] = -0.06                 # reye
    a[:, 9] = np.pi                     # global_orient: pi about x
    a[:, 12 + 3 * 17 + 2] = 0.7         # body joint 18 (right elbow) about z
    a[:, 75 + 3 * 2 + 1] = 0.33         # left hand joint 3
    a[:, 120 + 3 * 14 + 0] = -0.44      # right hand joint 15
    a[:, 165:265] = np.linspace(-1, 1, 100)  # expression
    return a


def test_talkshow_npy(tmp_path):
    a = talkshow_array()
    np.save(tmp_path / "talk.npy", a)
    m = load_motion(tmp_path / "talk.npy")
    assert (m.source, m.fps, m.up_axis, m.hands) == ("talkshow", 30.0, "-y", "relative")
    assert np.allclose(m.jaw_pose[:, 0], 0.21) and np.allclose(m.leye_pose[:, 1], 0.05)
    assert np.allclose(m.reye_pose[:, 2], -0.06)
    assert np.allclose(m.body_pose.reshape(-1, 21, 3)[:, 17, 2], 0.7)
    assert np.allclose(m.left_hand_pose.reshape(-1, 15, 3)[:, 2, 1], 0.33)
    assert np.allclose(m.right_hand_pose.reshape(-1, 15, 3)[:, 14, 0], -0.44)
    assert m.expression.shape == (4, 100) and np.allclose(m.expression[0], np.linspace(-1, 1, 100))
    assert np.allclose(axis_angle_to_rotmat(m.global_orient), np.eye(3), atol=1e-6)  # pi about x, turned upright
    mean = (np.full(45, 0.1), np.full(45, -0.2))
    p = m.params(0, 2, rest_pelvis=np.array([0.0, -0.3, 0.0]), hand_mean=mean)
    assert np.allclose(p["left_hand_pose"], m.left_hand_pose[:2] + 0.1)
    assert np.allclose(p["right_hand_pose"], m.right_hand_pose[:2] - 0.2)
    # The root turned about the pelvis: J0 + transl' = R_x(pi) (J0 + 0), i.e. the pelvis at (0, 0.3, 0).
    assert np.allclose(p["transl"][0] + [0.0, -0.3, 0.0], [0.0, 0.3, 0.0], atol=1e-6)
    assert load_motion(tmp_path / "talk.npy", fps=25).fps == 25


@pytest.mark.parametrize("protocol", [2, pickle.HIGHEST_PROTOCOL])
def test_talkshow_pkl(tmp_path, protocol):
    F = 5
    d = {"betas": np.zeros((1, 300), np.float32), "body_pose_axis": np.zeros((F, 21, 3), np.float32),
         "global_orient": np.tile(np.array([[[np.pi, 0, 0]]], np.float32), (F, 1, 1)),
         "jaw_pose": np.zeros((F, 3), np.float32), "leye_pose": np.zeros((F, 3), np.float32),
         "reye_pose": np.zeros((F, 3), np.float32), "expression": np.zeros((F, 100), np.float32),
         "transl": np.tile(np.array([[0.0, 0.1, 2.0]], np.float32), (F, 1)),
         "left_hand_pose": np.full((F, 12), 0.3, np.float32), "right_hand_pose": np.full((F, 12), 0.3, np.float32)}
    d["body_pose_axis"][:, 8, 1] = 0.25   # spine3 about y
    d["jaw_pose"][:, 0] = 0.3
    d["expression"][:, 7] = 1.5
    with open(tmp_path / "talk.pkl", "wb") as f:
        pickle.dump(d, f, protocol=protocol)
    m = load_motion(tmp_path / "talk.pkl")
    assert (m.source, m.fps, m.up_axis, m.hands) == ("talkshow", 30.0, "-y", "relative")
    assert np.allclose(m.body_pose.reshape(F, 21, 3)[:, 8, 1], 0.25) and np.allclose(m.jaw_pose[:, 0], 0.3)
    assert np.allclose(m.expression[:, 7], 1.5) and m.expression.shape == (F, 100)
    assert not m.left_hand_pose.any() and any("PCA" in n for n in m.notes)  # 12 PCA numbers: hands rest, said once
    assert np.allclose(axis_angle_to_rotmat(m.global_orient), np.eye(3), atol=1e-6)
    assert np.allclose(m.transl, [0.0, -0.1, -2.0], atol=1e-6)  # R_x(pi) t


# --------------------------------------------------------------------------- AIST++


def aist_dict(F=6):
    poses = np.zeros((F, 72))
    poses[:, 3 * 1 + 0] = 0.5      # SMPL joint 1 (left hip) -> body_pose joint 0
    poses[:, 3 * 21 + 2] = -0.9    # SMPL joint 21 (right wrist) -> body_pose joint 20
    poses[:, 3 * 22:] = 1.0        # SMPL's hand joints: dropped
    poses[:, 1] = 0.2              # root about y
    trans = np.tile([10.0, 90.0, -20.0], (F, 1))
    return {"smpl_loss": 1.23, "smpl_poses": poses, "smpl_scaling": np.array([100.0]), "smpl_trans": trans}


def test_aist_pkl_with_and_without_smpl_model(tmp_path, monkeypatch):
    with open(tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl", "wb") as f:
        pickle.dump(aist_dict(), f)
    path = tmp_path / "gBR_sBM_cAll_d04_mBR0_ch01.pkl"
    monkeypatch.delenv(SMPL_MODEL_ENV, raising=False)
    m = load_motion(path)
    assert (m.source, m.fps, m.up_axis, m.hands) == ("aist++", 60.0, "y", "flat")
    body = m.body_pose.reshape(-1, 21, 3)
    assert np.allclose(body[:, 0, 0], 0.5) and np.allclose(body[:, 20, 2], -0.9)
    assert not m.left_hand_pose.any() and not m.right_hand_pose.any()
    assert np.allclose(m.global_orient[:, 1], 0.2, atol=1e-6)
    assert np.allclose(m.transl, [0.1, 0.9, -0.2], atol=1e-6)  # trans / scaling
    assert NO_SMPL_MODEL_NOTE in m.notes and not m.pelvis_transform.any()  # Y up, no model: transl kept
    J0x = np.array([0.0, -0.35, 0.01])
    assert np.allclose(m.params(0, 1, rest_pelvis=J0x)["transl"], [0.1, 0.9, -0.2], atol=1e-6)
    # With an SMPL model: transl_x = transl + pelvis_smpl(betas) - pelvis_x.
    rng = np.random.default_rng(0)
    V = 30
    jreg = np.zeros((24, V))
    jreg[0, :3] = 1 / 3
    smpl = {"v_template": rng.normal(size=(V, 3)), "shapedirs": rng.normal(size=(V, 3, 10)), "J_regressor": jreg}
    np.savez(tmp_path / "smpl.npz", **smpl)
    monkeypatch.setenv(SMPL_MODEL_ENV, str(tmp_path / "smpl.npz"))
    m = load_motion(path)
    pelvis = smpl["v_template"][:3].mean(0)  # zero betas
    assert NO_SMPL_MODEL_NOTE not in m.notes
    assert np.allclose(m.params(0, 1, rest_pelvis=J0x)["transl"][0], [0.1, 0.9, -0.2] + pelvis - J0x, atol=1e-5)


# --------------------------------------------------------------------------- 3DPW


class Py2Pickler(pickle._Pickler):
    """Writes str and bytes as Python 2 ``str`` (BINSTRING), as 3DPW's pickles hold them."""
    dispatch = dict(pickle._Pickler.dispatch)

    def save_py2_str(self, obj):
        data = obj.encode("latin1") if isinstance(obj, str) else obj
        if len(data) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(data)]) + data)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(data)) + data)
        self.memoize(obj)

    dispatch[bytes] = save_py2_str
    dispatch[str] = save_py2_str


def write_py2_pickle(path, obj):
    import io
    buf = io.BytesIO()
    Py2Pickler(buf, protocol=2).dump(obj)
    blob = buf.getvalue().replace(b"numpy._core.", b"numpy.core.")  # numpy 1.x module names, as Python 2 wrote
    with open(path, "wb") as f:
        f.write(blob)
    return blob


def pw3d_dict(F=4, root=0.0):
    poses = [np.zeros((F, 72)), np.zeros((F, 72))]
    poses[0][:, 0] = root
    poses[1][:, 0] = root
    poses[1][:, 3 * 4 + 0] = 0.8    # person 1: SMPL joint 4 (left knee) -> body_pose joint 3
    poses[0][:, 3 * 4 + 0] = -0.1
    return {"sequence": "courtyard_dancing_00", "genders": ["m", "f"], "poses": poses,
            "trans": [np.tile([0.0, 0.0, 3.0], (F, 1)), np.tile([1.0, 0.5, 4.0], (F, 1))],
            "betas": [np.zeros(10), np.full(10, 0.5)], "poses_60Hz": [np.zeros((2 * F, 72))] * 2,
            "cam_poses": np.tile(np.eye(4), (F, 1, 1)), "cam_intrinsics": np.eye(3), "img_frame_ids": np.arange(F),
            "campose_valid": [np.ones(F, bool)] * 2}


@pytest.mark.parametrize("root, up", [(0.0, "y"), (np.pi, "-y")])
def test_3dpw_latin1_people_and_up(tmp_path, root, up, monkeypatch):
    monkeypatch.delenv(SMPL_MODEL_ENV, raising=False)
    blob = write_py2_pickle(tmp_path / "courtyard_dancing_00.pkl", pw3d_dict(root=root))
    assert b"numpy.core.multiarray" in blob and pickle.SHORT_BINSTRING in blob
    with pytest.raises(UnicodeDecodeError):  # what a Python 3 default (ASCII) read does with it
        pickle.loads(blob.replace(b"numpy.core.", b"numpy._core."))
    path = tmp_path / "courtyard_dancing_00.pkl"
    m0, m1 = load_motion(path), load_motion(path, person=1)
    assert (m1.source, m1.fps, m1.up_axis, m1.hands) == ("3dpw", 30.0, up, "flat")
    assert np.allclose(m1.body_pose.reshape(-1, 21, 3)[:, 3, 0], 0.8)
    assert np.allclose(m0.body_pose.reshape(-1, 21, 3)[:, 3, 0], -0.1)
    assert np.allclose(axis_angle_to_rotmat(m1.global_orient), np.eye(3), atol=1e-6)  # upright either way
    Q = UP_ROTATIONS[up]
    assert np.allclose(m1.transl, Q @ [1.0, 0.5, 4.0], atol=1e-6)
    assert any("2 people" in n for n in m0.notes)
    people = load_people(path)
    assert len(people) == 2 and np.array_equal(people[1].body_pose, m1.body_pose)
    with pytest.raises(MotionError, match=r"--person: 2 is not one of the 2 people") as e:
        load_motion(path, person=2)
    assert "\n" not in str(e.value)


# --------------------------------------------------------------------------- TRAM


def tram_files(tmp_path, frames=(3, 4, 6), n_video=8, tensors=True):
    """results/<seq>/camera.npy and results/<seq>/hps/hps_track_0.npy as TRAM's np.save writes them:
    the track a dict of CPU torch tensors (``tensors``; False: the same re-saved as numpy arrays), the
    camera a dict of numpy arrays."""
    seq = tmp_path / "results" / "clip"
    (seq / "hps").mkdir(parents=True)
    T = len(frames)
    rot = np.tile(np.eye(3, dtype=np.float32), (T, 24, 1, 1))
    rot[:, 0] = rx(np.pi)                           # upright in the camera's Y-down frame, facing it
    rot[:, 2] = rx(0.3)                             # SMPL joint 2 (right hip) -> body_pose joint 1
    rot[:, 22] = ry(1.0)                            # SMPL hand joint: dropped
    rot[2, 5] = rx(0.6)                             # SMPL joint 5 at the last tracked frame only
    trans = np.array([[[0.0, 0.2, 3.0]], [[0.1, 0.2, 3.0]], [[0.3, 0.2, 3.0]]], np.float32)
    hps = {"pred_cam": np.zeros((T, 3), np.float32), "pred_pose": np.zeros((T, 144), np.float32),
           "pred_shape": np.zeros((T, 10), np.float32), "pred_rotmat": rot.astype(np.float32), "pred_trans": trans,
           "frame": np.array(frames, np.int64)}
    if tensors:
        import torch
        hps = {k: torch.from_numpy(v) for k, v in hps.items()}
    np.save(seq / "hps" / "hps_track_0.npy", hps, allow_pickle=True)
    cam_R = np.tile(ry(np.pi / 2), (n_video, 1, 1)).astype(np.float32)  # camera turned 90 deg about y
    cam_T = np.tile([1.0, 2.0, 3.0], (n_video, 1)).astype(np.float32)
    cam = {"img_focal": np.array(1000.0), "img_center": np.array([640.0, 360.0]), "world_cam_R": cam_R, "world_cam_T": cam_T,
           "pred_cam_R": cam_R, "pred_cam_T": cam_T}
    np.save(seq / "camera.npy", cam, allow_pickle=True)
    return seq / "hps" / "hps_track_0.npy", rot, trans, cam_R, cam_T


@pytest.mark.parametrize("tensors", [True, False])
def test_tram_camera_frame_fills_gaps(tmp_path, monkeypatch, tensors):
    monkeypatch.delenv(SMPL_MODEL_ENV, raising=False)
    path, rot, trans, _, _ = tram_files(tmp_path, tensors=tensors)
    m = load_motion(path, fps=30, frame="camera")
    assert (m.source, m.fps, m.up_axis, m.hands) == ("tram-camera", 30.0, "-y", "flat")
    assert m.num_frames == 4  # video frames 3..6, frame 5 interpolated
    body = m.body_pose.reshape(-1, 21, 3)
    assert np.allclose(body[:, 1], [0.3, 0, 0], atol=1e-5) and not m.left_hand_pose.any()
    assert np.allclose(body[:, 4, 0], [0, 0, 0.3, 0.6], atol=1e-5)  # slerp halfway across the gap
    assert np.allclose(axis_angle_to_rotmat(m.global_orient), np.eye(3), atol=1e-5)
    assert np.allclose(m.transl[2], UP_ROTATIONS["-y"] @ [0.2, 0.2, 3.0], atol=1e-6)
    assert any("3..6" in n for n in m.notes)


def test_tram_world_frame_uses_the_camera(tmp_path, monkeypatch):
    monkeypatch.delenv(SMPL_MODEL_ENV, raising=False)
    path, rot, trans, cam_R, cam_T = tram_files(tmp_path)
    m = load_motion(path, fps=24)  # camera.npy beside hps/: world frame by default
    assert m.source == "tram-world" and m.fps == 24
    # Camera-to-world turns the body's up (-Y in the camera) into world -Y: the estimate says "-y".
    Qup = UP_ROTATIONS[m.up_axis]
    assert m.up_axis == "-y"
    J0 = np.array([0.0, -0.35, 0.01])
    t = m.params(0, 1, rest_pelvis=J0)["transl"][0]
    # The pelvis goes where TRAM's world puts it (SMPL pelvis ~ the avatar's without the SMPL model), turned Y up.
    want = Qup @ (cam_R[3] @ (J0 + trans[0, 0]) + cam_T[3]) - J0
    assert np.allclose(t, want, atol=1e-5)
    R = axis_angle_to_rotmat(m.global_orient[0])
    assert np.allclose(R, Qup @ cam_R[3] @ rot[0, 0], atol=1e-5)
    assert np.allclose(R @ [0, 1, 0], [0, 1, 0], atol=1e-5)  # upright in dwg's world
    # The per-frame pelvis term follows resampling: the camera is fixed here, so every frame's term is equal.
    r = resample(m, 48)
    assert r.pelvis_transform.shape == (r.num_frames, 3, 3) and r.num_frames == 7
    assert np.allclose(r.params(0, 1, rest_pelvis=J0)["transl"][0], want, atol=1e-5)
    assert np.allclose(r.pelvis_transform, m.pelvis_transform[0], atol=1e-6)


# --------------------------------------------------------------------------- pickles never run code


class Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_pickle_that_would_run_code_is_refused_without_running(tmp_path, capsys):
    marker = tmp_path / "pwned"
    with open(tmp_path / "evil.pkl", "wb") as f:
        pickle.dump({"smpl_poses": Evil(marker)}, f)
    with pytest.raises(MotionError, match="system.*refused without running it") as e:
        load_motion(tmp_path / "evil.pkl")
    assert not marker.exists() and "\n" not in str(e.value)
    # A TRAM-style .npy whose pickled payload holds the same thing.
    np.save(tmp_path / "hps_track_0.npy", {"pred_rotmat": Evil(marker)}, allow_pickle=True)
    with pytest.raises(MotionError, match="refused without running it"):
        load_motion(tmp_path / "hps_track_0.npy", fps=30)
    assert not marker.exists()
    # Through dwg-play: one line, exit 2, still nothing run.
    avatar = sample_paths()[0]
    assert main([avatar, str(tmp_path / "evil.pkl"), "-o", str(tmp_path / "o.mp4"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "evil.pkl" in err[0] and "refused" in err[0]
    assert not marker.exists() and not (tmp_path / "o.mp4").exists()


def test_object_arrays_and_other_globals_are_refused(tmp_path):
    with open(tmp_path / "obj.pkl", "wb") as f:
        pickle.dump({"smpl_poses": np.array([{"a": 1}, 2], dtype=object)}, f)
    with open(tmp_path / "glob.pkl", "wb") as f:
        pickle.dump({"smpl_poses": np.zeros((2, 72)), "f": getattr}, f)
    with open(tmp_path / "cls.pkl", "wb") as f:
        pickle.dump({"smpl_poses": np.zeros((2, 72)), "k": Evil}, f)
    for name, match in (("obj.pkl", "dtype object"), ("glob.pkl", "builtins.getattr"), ("cls.pkl", "Evil")):
        with pytest.raises(MotionError, match=match) as e:
            load_motion(tmp_path / name)
        assert "refused" in str(e.value) and "\n" not in str(e.value), name


# --------------------------------------------------------------------------- bad input through dwg-play


def test_bad_source_files_one_line_exit_2(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv(SMPL_MODEL_ENV, raising=False)
    avatar = sample_paths()[0]
    path, *_ = tram_files(tmp_path)
    write_py2_pickle(tmp_path / "pw.pkl", pw3d_dict())
    with open(tmp_path / "aist.pkl", "wb") as f:
        pickle.dump(dict(aist_dict(), smpl_scaling=np.array([0.0])), f)
    with open(tmp_path / "aistnan.pkl", "wb") as f:
        pickle.dump(dict(aist_dict(), smpl_poses=np.full((3, 72), np.nan)), f)
    with open(tmp_path / "keys.pkl", "wb") as f:
        pickle.dump({"hello": np.zeros(3)}, f)
    with open(tmp_path / "list.pkl", "wb") as f:
        pickle.dump([1, 2], f)
    blob = pickle.dumps(aist_dict())
    (tmp_path / "trunc.pkl").write_bytes(blob[: len(blob) // 2])
    np.save(tmp_path / "talk264.npy", np.zeros((3, 264), np.float32))
    with open(tmp_path / "talk.pkl", "wb") as f:
        pickle.dump({"body_pose_axis": np.zeros((3, 20, 3)), "global_orient": np.zeros((3, 1, 3))}, f)
    cases = {
        "tram without fps": ([str(path)], "--motion-fps"),
        "3dpw person": ([str(tmp_path / "pw.pkl"), "--person", "7"], "--person"),
        "aist scaling": ([str(tmp_path / "aist.pkl")], "smpl_scaling"),
        "aist nan": ([str(tmp_path / "aistnan.pkl")], "smpl_poses"),
        "no motion keys": ([str(tmp_path / "keys.pkl")], "no motion keys"),
        "not a dict": ([str(tmp_path / "list.pkl")], "not a dict"),
        "truncated pickle": ([str(tmp_path / "trunc.pkl")], "not a readable data pickle"),
        "264 columns": ([str(tmp_path / "talk264.npy"), "--motion-fps", "30"], "322"),
        "talkshow body": ([str(tmp_path / "talk.pkl")], "body_pose_axis"),
        "person on aist": ([str(tmp_path / "aist.pkl"), "--person", "0"], "--person"),
        "person on an npz": ([sample_paths()[1], "--person", "1"], "--person"),
        "frame on an npz": ([sample_paths()[1], "--motion-frame", "world"], "--motion-frame"),
    }
    for name, (args, match) in cases.items():
        assert main([avatar, *args, "-o", str(tmp_path / "o.mp4"), "--quiet"]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("dwg-play: error:") and match in err[0], (name, err)
        assert not (tmp_path / "o.mp4").exists()
    # --motion-frame world with no camera.npy beside the track says how to go on.
    os.remove(path.parent.parent / "camera.npy")
    assert main([avatar, str(path), "--motion-fps", "30", "--motion-frame", "world", "-o", str(tmp_path / "o.mp4"),
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--motion-frame camera" in err[0]


def test_axis_angle_rotmat_round_trip():
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3))
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, 3.0, (50, 1))
    assert np.allclose(rotmat_to_axis_angle(axis_angle_to_rotmat(v)), v, atol=1e-9)


def test_player_cameras_frame_a_clip_lifted_onto_its_floor(avatar):
    """AMASS puts the floor at 0, so the converted body stands about a metre above the canonical one:
    the player's cameras aim where the clip's first frame puts the pelvis."""
    poses, trans = standing_amass()
    F = len(poses)
    m = Motion(poses[:, :3], poses[:, 3:66], *(np.zeros((F, n)) for n in (3, 3, 3, 45, 45)), np.zeros((F, 0)), trans,
               fps=30.0)
    m = into_world(m, "z")
    J0 = avatar.asset.skeleton.rest_joints[0]
    joints = avatar.pose(m.params(0, 1, rest_pelvis=J0)).joints[0].astype(np.float64)
    anchor = joints[PELVIS] - J0
    assert anchor[1] > 1.0  # lifted onto AMASS's floor

    def pixel(cam, p):
        x = cam.viewmat[:3, :3] @ p + cam.viewmat[:3, 3]
        return (cam.K @ (x / x[2]))[:2]

    assert np.allclose(motion_anchor(avatar, m), anchor, atol=1e-5)  # the player's anchor is that offset
    for kind in ("front", "orbit", "follow"):
        path = camera_path(kind, avatar, 10, 128, anchor=anchor)
        cam = path(0, joints.astype(np.float32)) if callable(path) else next(iter(path))
        for j in (PELVIS, HEAD):
            u, v = pixel(cam, joints[j])
            assert 0 < u < 128 and 0 < v < 128, (kind, j, u, v)
    u, v = pixel(next(iter(camera_path("front", avatar, 10, 128))), joints[HEAD])
    assert v < 0  # without the anchor the head is above the picture


def test_torch_tensors_rebuild_without_torch_and_other_torch_objects_are_refused(tmp_path):
    """A tensor's pickle embeds its storage as a legacy torch.save stream: read as numpy, strides
    and offsets (a transposed slice) kept; torch modules or zip-format storages are refused."""
    import torch
    from dwg.runtime.readers.safepickle import loads
    t = torch.arange(24, dtype=torch.float32).reshape(2, 3, 4)
    d = {"a": t, "view": t.transpose(0, 2)[1], "i": torch.arange(5), "h": t.double(), "empty": torch.zeros(0, 3)}
    got = loads("t.pkl", pickle.dumps(d, protocol=3))
    for k, v in d.items():
        assert got[k].dtype == v.numpy().dtype and np.array_equal(got[k], v.numpy()), k
    with open(tmp_path / "module.pkl", "wb") as f:
        pickle.dump({"pred_rotmat": torch.nn.Linear(2, 2)}, f)
    with pytest.raises(MotionError, match="torch objects other than CPU tensors"):
        load_motion(tmp_path / "module.pkl")
    torch.save({"pred_rotmat": t}, tmp_path / "zip.pkl")  # a zip archive, not a pickle
    with pytest.raises(MotionError, match="zip.pkl"):
        load_motion(tmp_path / "zip.pkl")

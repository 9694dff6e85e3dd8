"""Motion files: every supported layout reads to the same parameters, resampling, bad input, fuzz."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dwg.runtime.motion import Motion, MotionError, load_motion, make_sample_motion, resample
from dwg.runtime.rotations import axis_angle_to_quat, quat_to_axis_angle, slerp


def to_amass(keys):
    """The SMPL-X-keys sample as an AMASS stage-ii dict (same numbers, so read as Z up)."""
    poses = np.concatenate([keys[k].reshape(len(keys["global_orient"]), -1) for k in (
        "global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose", "left_hand_pose", "right_hand_pose")], 1)
    return {"poses": poses, "trans": keys["transl"], "mocap_frame_rate": keys["fps"], "betas": keys["betas"]}


@pytest.fixture
def amass():
    return to_amass(make_sample_motion(seconds=1.0, fps=30.0))


def test_all_layouts_give_the_same_motion(tmp_path, amass):
    """AMASS layouts (Z up) agree with each other; the Y-up layouts agree with each other; the
    root differs between the two groups by exactly R_x(-90 deg), every other joint not at all."""
    from dwg.runtime.readers.world import UP_ROTATIONS, axis_angle_to_rotmat
    poses, trans = amass["poses"], amass["trans"]
    np.savez(tmp_path / "a.npz", **amass)
    ref = load_motion(tmp_path / "a.npz")
    assert ref.up_axis == "z" and ref.source == "amass"
    np.savez(tmp_path / "split.npz", root_orient=poses[:, :3], pose_body=poses[:, 3:66], pose_jaw=poses[:, 66:69],
             pose_eye=poses[:, 69:75], pose_hand=poses[:, 75:165], trans=trans, mocap_frame_rate=30.0)
    np.savez(tmp_path / "keys.npz", global_orient=poses[:, :3], body_pose=poses[:, 3:66].reshape(-1, 21, 3),
             jaw_pose=poses[:, 66:69], leye_pose=poses[:, 69:72], reye_pose=poses[:, 72:75],
             left_hand_pose=poses[:, 75:120], right_hand_pose=poses[:, 120:165], transl=trans, fps=30)
    mx = np.zeros((len(poses), 322), np.float32)
    mx[:, 0:66] = poses[:, :66]
    mx[:, 66:156] = poses[:, 75:165]
    mx[:, 156:159] = poses[:, 66:69]
    mx[:, 309:312] = trans
    np.save(tmp_path / "mx.npy", mx)
    yup = load_motion(tmp_path / "keys.npz")
    for name, kw in (("split.npz", {}), ("keys.npz", {}), ("mx.npy", {"fps": 30})):
        m = load_motion(tmp_path / name, **kw)
        assert m.num_frames == 30 and m.fps == 30
        same = ref if name == "split.npz" else yup
        for f in ("global_orient", "body_pose", "jaw_pose", "left_hand_pose", "right_hand_pose", "transl"):
            assert np.array_equal(getattr(m, f), getattr(same, f)), (name, f)
    assert yup.up_axis == "y" and not yup.pelvis_transform.any()
    Q = UP_ROTATIONS["z"]
    np.testing.assert_allclose(axis_angle_to_rotmat(ref.global_orient), Q @ axis_angle_to_rotmat(poses[:, :3]),
                               atol=1e-6)
    np.testing.assert_allclose(ref.transl, trans @ Q.T, atol=1e-7)
    np.testing.assert_allclose(ref.pelvis_transform, Q - np.eye(3), atol=1e-7)
    assert np.array_equal(ref.body_pose, yup.body_pose)
    assert np.array_equal(ref.leye_pose, poses[:, 69:72])
    assert ref.params(0, 5, num_expression=4)["expression"].shape == (5, 4)


def test_resample_slerp():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(100, 3))
    # axis-angle round trip holds for angles below pi
    v = v / np.linalg.norm(v, axis=1, keepdims=True) * rng.uniform(0, 3.0, (100, 1))
    assert np.allclose(quat_to_axis_angle(axis_angle_to_quat(v)), v, atol=1e-9)
    # slerp halfway about one axis is the half angle
    q0, q1 = axis_angle_to_quat(np.array([0, 0, 0.2])), axis_angle_to_quat(np.array([0, 0, 1.0]))
    assert np.allclose(quat_to_axis_angle(slerp(q0, q1, np.array([0.5]))), [0, 0, 0.6])
    # 30 -> 60 fps puts exact input frames on even outputs and the slerp midpoint on odd ones
    F = 11
    body = np.zeros((F, 63), np.float32)
    body[:, 5] = np.linspace(0, 1, F)
    m = Motion(np.zeros((F, 3)), body, *(np.zeros((F, n)) for n in (3, 3, 3, 45, 45)), np.zeros((F, 0)),
               np.tile(np.linspace(0, 1, F)[:, None], (1, 3)), fps=30.0)
    r = resample(m, 60.0)
    assert r.num_frames == 21 and r.fps == 60
    assert np.allclose(r.body_pose[::2], body, atol=1e-6)
    assert np.allclose(r.body_pose[1::2, 5], 0.5 * (body[1:, 5] + body[:-1, 5]), atol=1e-6)
    assert np.allclose(r.transl[1::2, 0], 0.5 * (m.transl[1:, 0] + m.transl[:-1, 0]), atol=1e-6)
    assert resample(m, 24.0).num_frames == 9  # 10/30 s at 24 fps: frames 0..8


BAD = {
    "missing_body.npz": (dict(global_orient=np.zeros((4, 3)), fps=30), "body_pose"),
    "wrong_shape.npz": (dict(poses=np.zeros((4, 100)), mocap_frame_rate=30), "poses"),
    "nan.npz": (dict(poses=np.full((4, 165), np.nan), mocap_frame_rate=30), "poses"),
    "zero.npz": (dict(poses=np.zeros((0, 165)), mocap_frame_rate=30), "zero frames"),
    "no_rate.npz": (dict(poses=np.zeros((4, 165))), "frame rate is unknown.*--motion-fps"),
    "bad_rate.npz": (dict(poses=np.zeros((4, 165)), mocap_frame_rate=-3), "mocap_frame_rate"),
    "trans_frames.npz": (dict(poses=np.zeros((4, 165)), trans=np.zeros((3, 3)), mocap_frame_rate=30), "trans"),
    "foreign.npz": (dict(hello=np.zeros(3)), "no SMPL-X pose keys"),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_motions_name_file_and_field(tmp_path, name):
    arrays, match = BAD[name]
    np.savez(tmp_path / name, **arrays)
    with pytest.raises(MotionError, match=match) as e:
        load_motion(tmp_path / name)
    assert name in str(e.value) and "\n" not in str(e.value)


def test_truncated_foreign_and_motionx_without_rate(tmp_path, amass):
    np.savez(tmp_path / "a.npz", **amass)
    blob = (tmp_path / "a.npz").read_bytes()
    (tmp_path / "t.npz").write_bytes(blob[: len(blob) // 2])
    (tmp_path / "x.npz").write_bytes(b"not a numpy file at all")
    np.save(tmp_path / "mx.npy", np.zeros((5, 322)))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    for name, match in (("t.npz", "t.npz"), ("x.npz", "not a numpy"), ("mx.npy", "--motion-fps"), ("obj.npy", "pickle"),
                        ("missing.npz", "does not exist")):
        with pytest.raises(MotionError, match=match):
            load_motion(tmp_path / name)


KEYS = ["poses", "trans", "mocap_frame_rate", "root_orient", "pose_body", "pose_hand", "global_orient",
        "body_pose", "expression", "fps", "betas"]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.dictionaries(st.sampled_from(KEYS), st.tuples(
    st.integers(0, 6), st.sampled_from([0, 1, 3, 6, 21, 45, 63, 90, 156, 165, 322]),
    st.sampled_from(["f4", "i4", "U3", "f8"]), st.booleans()), min_size=1, max_size=6), st.data())
def test_fuzz_motion_reader(tmp_path, spec, data):
    arrays = {}
    for k, (f, w, dt, nan) in spec.items():
        a = np.zeros((f, w) if w else (f,), dtype=dt) if dt != "U3" else np.full((f, w), "ab")
        if nan and a.dtype.kind == "f" and a.size:
            a.flat[0] = np.nan
        arrays[k] = a
    p = tmp_path / "fuzz.npz"
    np.savez(p, **arrays)
    try:
        m = load_motion(p, fps=data.draw(st.sampled_from([None, 30.0, 0.0])))
    except MotionError as e:
        assert "fuzz.npz" in str(e)
    else:
        assert m.num_frames > 0 and np.isfinite(m.body_pose).all() and m.fps > 0


def test_object_rate_and_corrupt_deflate_are_one_line_errors(tmp_path, amass):
    # An object-typed member (numpy refuses it without pickle) and a damaged deflate stream
    # surface as other exception types (ValueError from the member read, zlib.error).
    np.savez(tmp_path / "obj_rate.npz", **dict(amass, mocap_frame_rate=np.array(["x"], dtype=object)))
    np.savez_compressed(tmp_path / "c.npz", **amass)
    blob = bytearray((tmp_path / "c.npz").read_bytes())
    start = blob.index(b"poses.npy") + 200  # inside the compressed poses member
    blob[start:start + 100] = bytes(b ^ 0x55 for b in blob[start:start + 100])
    (tmp_path / "corrupt.npz").write_bytes(bytes(blob))
    for name, field in (("obj_rate.npz", "mocap_frame_rate"), ("corrupt.npz", "poses")):
        with pytest.raises(MotionError, match=f"{name}: {field}: cannot be read") as e:
            load_motion(tmp_path / name)
        assert "\n" not in str(e.value)

"""Canonical poses, samplers and the Stage II curriculum (the paper's, with the authors' settings)."""
import numpy as np
import pytest

from dwg.runtime import rotations, smplx_tables
from dwg.train import poses

PI = np.pi


def z(pose, slot):
    return pose[3 * slot + 2]


def test_canonical_poses():
    a = poses.a_pose()
    assert a.shape == (63,)
    assert np.isclose(z(a, 15), -PI / 4) and np.isclose(z(a, 16), PI / 4)
    assert np.isclose(z(a, 0), PI / 30) and np.isclose(z(a, 1), -PI / 30)
    assert np.count_nonzero(a) == 4
    assert not poses.t_pose().any()
    y = poses.y_pose()
    assert z(y, 15) > 0 > z(y, 16)  # left arm up is +z on the left, mirrored on the right


def test_canonical_variants_stay_in_range():
    rng = np.random.default_rng(0)
    s = np.array([poses.canonical_variant(rng) for _ in range(2000)])
    sh, hip = s[:, 3 * 15 + 2], s[:, 2]
    assert sh.min() >= -PI / 4 and sh.max() <= PI / 4 and sh.min() < -0.7 and sh.max() > 0.7
    assert hip.min() >= PI / 30 and hip.max() <= PI / 4
    np.testing.assert_array_equal(s[:, 3 * 16 + 2], -sh)
    np.testing.assert_array_equal(s[:, 3 * 1 + 2], -hip)
    assert np.count_nonzero(s, axis=1).max() == 4


class Hands:  # what random_hand_poses reads from a BodyModel
    def __init__(self, rng):
        self.hands_components = {k: np.linalg.qr(rng.normal(size=(45, 45)))[0] for k in ("left", "right")}
        self.hands_mean = {k: rng.normal(size=45) for k in ("left", "right")}


def test_hand_poses_from_12_pca_coefficients():
    body = Hands(np.random.default_rng(1))
    left, right = poses.random_hand_poses(np.random.default_rng(5), body)
    rng = np.random.default_rng(5)
    c = rng.standard_normal(12)
    np.testing.assert_allclose(left, c @ body.hands_components["left"][:12] + body.hands_mean["left"])
    c = rng.standard_normal(12)
    np.testing.assert_allclose(right, c @ body.hands_components["right"][:12] + body.hands_mean["right"])
    flat = poses.random_hand_pose(np.random.default_rng(5), body.hands_components["left"],
                                  body.hands_mean["left"], flat_hand_mean=True)
    np.testing.assert_allclose(flat + body.hands_mean["left"], left)
    with pytest.raises(poses.PoseError, match="expected"):
        poses.random_hand_pose(np.random.default_rng(0), np.zeros((6, 45)), np.zeros(45))
    e = poses.random_expression(np.random.default_rng(0), 10)
    assert e.shape == (10,) and 0.3 < e.std() < 2


def test_joint_limit_sampler_within_limits_and_biased_to_rest():
    limits = poses.body_pose_limits()
    # Right-side limits mirror the left ones: x kept, y and z negated.
    names = smplx_tables.SMPLX_JOINT_NAMES[1:22]
    for slot, name in enumerate(names):
        if name.startswith("right_"):
            left = limits[names.index(name.replace("right_", "left_"))]
            np.testing.assert_array_equal(limits[slot, 0], left[0])
            np.testing.assert_array_equal(limits[slot, 1:], -left[1:, ::-1])
    sampler = poses.JointLimitSampler()
    rng = np.random.default_rng(2)
    s = np.array([sampler.sample(rng) for _ in range(3000)]).reshape(-1, 21, 3)
    assert (s >= limits[..., 0] - 1e-12).all() and (s <= limits[..., 1] + 1e-12).all()
    span = np.maximum(-limits[..., 0], limits[..., 1])
    wide = span > 0.2
    assert (np.abs(s).mean(0)[wide] / span[wide]).max() < 0.5  # leaning to rest
    reach = limits[..., 1] > 0.2  # and the samples still reach far into every range
    assert (s.max(0)[reach] > 0.7 * limits[..., 1][reach]).all()
    reach = limits[..., 0] < -0.2
    assert (s.min(0)[reach] < 0.7 * limits[..., 0][reach]).all()
    a = poses.JointLimitSampler().sample(np.random.default_rng(7))
    np.testing.assert_array_equal(a, poses.JointLimitSampler().sample(np.random.default_rng(7)))


def test_rotation_conversions_against_scipy():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(3)
    v = rng.normal(size=(200, 3))
    v[:50] *= PI / np.linalg.norm(v[:50], axis=1, keepdims=True) * (1 - rng.uniform(0, 1e-6, (50, 1)))
    v[50:60] *= 1e-9
    R = Rotation.from_rotvec(v).as_matrix()
    got = rotations.matrix_to_axis_angle(R)
    np.testing.assert_allclose(Rotation.from_rotvec(got).as_matrix(), R, atol=1e-9)
    assert np.linalg.norm(got, axis=1).max() <= PI + 1e-9
    M = rotations.six_d_to_matrix(rng.normal(size=(10, 3, 2)))
    np.testing.assert_allclose(M @ np.swapaxes(M, 1, 2), np.broadcast_to(np.eye(3), (10, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(M), 1.0)


def test_vposer_checkpoint_layout(tmp_path):
    import torch
    with pytest.raises(poses.PoseError, match="snapshots"):
        poses.VPoserSampler(tmp_path)
    g = torch.Generator().manual_seed(0)
    state = {f"vp_model.decoder_net.{i}.{p}": torch.randn(*s, generator=g) * 0.1
             for i, (o, n) in {0: (512, 32), 3: (512, 512), 5: (126, 512)}.items()
             for p, s in (("weight", (o, n)), ("bias", (o,)))}
    state["vp_model.encoder_net.0.weight"] = torch.zeros(3)  # ignored
    (tmp_path / "snapshots").mkdir()
    torch.save({"state_dict": state, "epoch": 13}, tmp_path / "snapshots" / "V02_05_epoch=13.ckpt")
    sampler = poses.body_pose_sampler(tmp_path)
    z = np.random.default_rng(0).standard_normal((4, 32))
    got = sampler.decode(z)
    # The decoder by hand, in torch: MLP then Gram-Schmidt of each joint's two columns.
    h = torch.as_tensor(z, dtype=torch.float32)
    for i in (0, 3):
        h = torch.nn.functional.leaky_relu(h @ state[f"vp_model.decoder_net.{i}.weight"].T
                                           + state[f"vp_model.decoder_net.{i}.bias"])
    six = (h @ state["vp_model.decoder_net.5.weight"].T + state["vp_model.decoder_net.5.bias"]).reshape(4, 21, 3, 2)
    from dwg.train.body.model import batch_rodrigues

    R = batch_rodrigues(torch.as_tensor(got.reshape(4, 21, 3)))
    cols = torch.nn.functional.normalize(six[..., 0].double(), dim=-1)
    torch.testing.assert_close(R[..., 0], cols, atol=1e-5, rtol=0)
    assert sampler.sample(np.random.default_rng(1)).shape == (63,)
    state.pop("vp_model.decoder_net.5.bias")
    torch.save({"state_dict": state}, tmp_path / "snapshots" / "V02_05_epoch=13.ckpt")
    with pytest.raises(poses.PoseError, match="decoder_net.5"):
        poses.VPoserSampler(tmp_path)


def test_curriculum_phases():
    body = Hands(np.random.default_rng(4))
    rng = np.random.default_rng(0)
    first = poses.curriculum_pose(0, rng, body)
    np.testing.assert_array_equal(first.body_pose, poses.a_pose())
    np.testing.assert_array_equal(first.left_hand_pose, body.hands_mean["left"])
    assert not first.expression.any() and first.expression.shape == (10,)
    second = [poses.curriculum_pose(5000 + i, rng, body) for i in range(50)]
    assert all(np.count_nonzero(s.body_pose) == 4 for s in second)
    assert len({float(s.body_pose[3 * 15 + 2]) for s in second}) == 50
    third = [poses.curriculum_pose(10000 + i, rng, body) for i in range(400)]
    canonical = np.mean([np.count_nonzero(s.body_pose) == 4 for s in third])
    assert 0.4 < canonical < 0.6
    assert all(s.expression.any() and not np.allclose(s.left_hand_pose, body.hands_mean["left"]) for s in third)
    import torch
    kw = third[0].to_torch()
    assert kw["body_pose"].shape == (1, 63) and kw["body_pose"].dtype == torch.float32


def test_limit_signs_on_the_free_body():
    """The sign conventions written next to the limits, checked by posing the body."""
    import torch
    from dwg.train.body import load_body_model

    model = load_body_model()
    name = smplx_tables.SMPLX_JOINT_NAMES.index
    rest = model().joints[0]

    def moved(slot, axis, angle, joint):
        pose = torch.zeros(1, 63)
        pose[0, 3 * slot + axis] = angle
        return (model(body_pose=pose).joints[0] - rest)[name(joint)]

    assert moved(name("left_knee") - 1, 0, 1.0, "left_ankle")[2] < -0.1  # knee bends back
    assert moved(name("left_hip") - 1, 0, -1.0, "left_knee")[2] > 0.1  # hip flexion: forward
    assert moved(name("left_shoulder") - 1, 2, -0.7, "left_wrist")[1] < -0.1  # lowers the arm
    assert moved(name("left_shoulder") - 1, 1, -0.7, "left_wrist")[2] > 0.1  # forward
    assert moved(name("left_elbow") - 1, 1, -1.0, "left_wrist")[2] > 0.05  # forearm forward
    assert moved(name("right_elbow") - 1, 1, 1.0, "right_wrist")[2] > 0.05
    assert moved(name("spine1") - 1, 0, 0.5, "head")[2] > 0.1  # bends forward


def test_free_body_random_hands_use_a_derived_pca_within_limits():
    """The free body ships identity hand PCA (12 coefficients would turn only index1..middle1): the
    loader derives a real one; random Stage II hands move all 15 joints of each hand, stay within the
    joint limits the PCA was fitted to, and the components are orthonormal. A body with its own PCA
    keeps it."""
    from dwg.train.body import load_body_model
    from dwg.train.body.hand_pca import hand_joint_ids

    body = load_body_model()
    assert body.hand_pca is not None
    rng = np.random.default_rng(0)
    third = [poses.curriculum_pose(10000 + i, rng, body) for i in range(300)]
    rest = body().joints_rest[0].double().numpy()
    for side in ("left", "right"):
        pca = body.hand_pca[side]
        C = body.hands_components[side]
        assert C.shape == (12, 45)
        np.testing.assert_allclose(C @ C.T, np.eye(12), atol=1e-10)
        hands = np.array([getattr(s, f"{side}_hand_pose") for s in third])
        angles = pca.angles(hands)  # (300, 15, 3): flex, spread, twist per joint
        lim = pca.limits
        assert (angles[..., :2] >= lim[:, :, 0] - 1e-9).all() and (angles[..., :2] <= lim[:, :, 1] + 1e-9).all()
        assert np.abs(angles[..., 2]).max() < 1e-9
        turn = np.linalg.norm(hands.reshape(-1, 15, 3), axis=2)  # each joint's rotation angle
        assert turn.std(0).min() > 0.05 and (turn.max(0) > 0.3).all(), turn.std(0)
        # Frames follow the skeleton: each finger bone curls towards the palm (down, -y, at rest).
        ids = hand_joint_ids(side)
        for i in (0, 3, 6, 9):  # index, middle, pinky, ring knuckles
            bone = rest[ids[i] + 1] - rest[ids[i]]
            axis = pca.frames[i, 0]
            curled = bone * np.cos(0.5) + np.cross(axis, bone) * np.sin(0.5)  # Rodrigues (axis _|_ bone)
            assert curled[1] < bone[1] - 0.2 * np.linalg.norm(bone) * np.sin(0.5)
    # Deterministic: a second load derives the same PCA.
    again = load_body_model()
    np.testing.assert_array_equal(again.hands_components["left"], body.hands_components["left"])


def test_body_with_its_own_hand_pca_keeps_it(tmp_path):
    from bodyfixture import write_synthetic_body
    from dwg.train.body import load_body_model

    path = write_synthetic_body(tmp_path / "SMPLX_NEUTRAL.npz", parts=False, num_vertices=9930, shape_columns=20,
                                num_faces=100)
    body = load_body_model(path)
    arrays = np.load(path)
    assert body.hand_pca is None
    np.testing.assert_allclose(body.hands_components["left"], arrays["hands_componentsl"], atol=1e-7)

"""Our SMPL-X layer against the smplx package (dev-only oracle), its kinematics, parts and loader."""
import json

import numpy as np
import pytest
import torch

from bodyfixture import FLAME_RANGE, PART_RANGES, write_part_files, write_synthetic_body
from dwg.runtime import smplx_tables
from dwg.runtime.graphs import PARAM_SIZES
from dwg.train.body import BodyModelError, load_body_model, skin_points
from dwg.train.body.loader import DATA_DIR
from dwg.train.body.model import batch_rodrigues, dynamic_contour_bins, neck_chain

import smplx  # dev extra, the oracle; `make test` installs it (a missing one must fail, not skip)

FREEBODY = DATA_DIR / "freebody.npz"  # package data: these tests must run, never skip

POSE_SIZES = dict(PARAM_SIZES, transl=3)


def random_params(B, num_betas, num_expression, dtype, seed=0, scale=0.5):
    g = torch.Generator().manual_seed(seed)
    p = {k: scale * torch.randn(B, n, generator=g, dtype=dtype) for k, n in POSE_SIZES.items()}
    p["betas"] = torch.randn(B, num_betas, generator=g, dtype=dtype)
    p["expression"] = torch.randn(B, num_expression, generator=g, dtype=dtype)
    return p


def oracle(path, num_betas, num_expression, dtype):
    return smplx.SMPLX(str(path), use_pca=False, flat_hand_mean=True, use_face_contour=True,
                       num_betas=num_betas, num_expression_coeffs=num_expression, dtype=dtype)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return write_synthetic_body(tmp_path_factory.mktemp("synthetic") / "SMPLX_NEUTRAL.npz", seed=1)


def check_parity(path, num_betas, num_expression, dtype, atol, B=3):
    ours = load_body_model(path, num_betas=num_betas, num_expression=num_expression, dtype=dtype)
    ref = oracle(path, num_betas, num_expression, dtype)
    assert (ours.num_betas, ours.num_expression) == (ref.num_betas, ref.num_expression_coeffs)
    params = random_params(B, ours.num_betas, ours.num_expression, dtype)
    out = ours(**params)
    with torch.no_grad():
        want = ref(**params)
    assert out.vertices.shape == (B, ours.num_vertices, 3) and out.joints.shape == (B, 144, 3)
    torch.testing.assert_close(out.vertices, want.vertices, atol=atol, rtol=0)
    torch.testing.assert_close(out.joints, want.joints, atol=atol, rtol=0)
    return ours, params


def test_parity_with_smplx_synthetic_400_columns(synthetic):
    for dtype, atol in ((torch.float32, 1e-5), (torch.float64, 1e-6)):
        model, params = check_parity(synthetic, 300, 100, dtype, atol)
    # The random poses must reach several rows of the dynamic contour table, or the contour
    # parity above would prove little.
    rot = batch_rodrigues(torch.cat([params[k].reshape(3, -1, 3) for k in
                                     ("global_orient", "body_pose")], 1))
    assert len(set(dynamic_contour_bins(rot, neck_chain(smplx_tables.SMPLX_PARENTS)).tolist())) > 1


def test_parity_with_smplx_20_column_layout(tmp_path):
    path = write_synthetic_body(tmp_path / "SMPLX_NEUTRAL.npz", seed=2, shape_columns=20, num_vertices=9930)
    model, _ = check_parity(path, 10, 10, torch.float32, 1e-5)
    assert (model.num_betas, model.num_expression) == (10, 10)
    # Asking for more than the 20-column layout holds gives what it has.
    assert load_body_model(path, num_betas=300, num_expression=100).num_betas == 10


def test_dynamic_contour_follows_head_turn_like_smplx(synthetic):
    ours = load_body_model(synthetic, dtype=torch.float64)
    ref = oracle(synthetic, 10, 10, torch.float64)
    yaw = torch.linspace(-1.2, 1.2, 13, dtype=torch.float64)  # beyond the +-39 degree table ends
    body_pose = torch.zeros(13, 63, dtype=torch.float64)
    body_pose[:, 3 * 11 + 1] = yaw  # neck (joint 12 = body_pose slot 11) about y
    params = {k: torch.zeros(13, n, dtype=torch.float64) for k, n in POSE_SIZES.items()}
    params.update(body_pose=body_pose, betas=torch.zeros(13, 10, dtype=torch.float64),
                  expression=torch.zeros(13, 10, dtype=torch.float64))
    out = ours(**params)
    with torch.no_grad():
        want = ref(**params)
    torch.testing.assert_close(out.joints[:, 127:], want.joints[:, 127:], atol=1e-9, rtol=0)
    rows = dynamic_contour_bins(batch_rodrigues(torch.cat([torch.zeros(13, 1, 3, dtype=torch.float64),
                                                           body_pose.reshape(13, 21, 3)], 1)),
                                neck_chain(smplx_tables.SMPLX_PARENTS))
    # Turning one way fills rows 1..39, the other way 40..78; both ends saturate.
    assert rows[0] == 39 and rows[-1] == 78 and rows[6] == 0 and len(set(rows.tolist())) == 9


def test_parity_with_smplx_free_body():
    check_parity(FREEBODY, 10, 10, torch.float32, 1e-5)


def test_rodrigues_matches_matrix_exponential():
    v = torch.randn(20, 3, dtype=torch.float64)
    v[0] = 0
    hat = torch.zeros(20, 3, 3, dtype=torch.float64)
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    hat = hat - hat.transpose(1, 2)
    torch.testing.assert_close(batch_rodrigues(v), torch.linalg.matrix_exp(hat), atol=1e-12, rtol=0)


def test_gradients_batched_and_finite_difference(synthetic):
    model = load_body_model(synthetic, dtype=torch.float64)
    params = random_params(4, 10, 10, torch.float64, seed=3)
    params["body_pose"][1] = 0.0  # the zero pose must have a gradient too (no NaN at |v| = 0)
    for p in params.values():
        p.requires_grad_(True)
    out = model(**params)
    (out.vertices.sum() + out.joints.sum()).backward()
    for k, p in params.items():
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, k
    # One vertex coordinate against central differences of a few pose parameters.
    vertex, coord = 5120, 1
    base = {k: v.detach()[1:2].clone() for k, v in params.items()}
    eps = 1e-6
    for name, index in (("body_pose", 3 * 15 + 2), ("body_pose", 0), ("global_orient", 1),
                        ("left_hand_pose", 7), ("jaw_pose", 0), ("betas", 2)):
        x = base[name].clone().requires_grad_(True)
        grad, = torch.autograd.grad(model(**{**base, name: x}).vertices[0, vertex, coord], x)
        plus, minus = x.detach().clone(), x.detach().clone()
        plus[0, index] += eps
        minus[0, index] -= eps
        with torch.no_grad():
            fd = (model(**{**base, name: plus}).vertices[0, vertex, coord]
                  - model(**{**base, name: minus}).vertices[0, vertex, coord]) / (2 * eps)
        assert abs(grad[0, index].item() - fd.item()) < 1e-7, (name, index)


def test_transforms_map_rest_joints_and_skin_points_rotation(synthetic):
    model = load_body_model(synthetic, dtype=torch.float64)
    out = model(**random_params(2, 10, 10, torch.float64, seed=4))
    rest_h = torch.cat([out.joints_rest, torch.ones_like(out.joints_rest[..., :1])], -1)
    posed = (out.transforms @ rest_h[..., None])[..., :3, 0]
    torch.testing.assert_close(posed, out.joints[:, :55], atol=1e-12, rtol=0)
    assert torch.equal(out.transforms[:, :, 3], torch.tensor([0.0, 0, 0, 1], dtype=torch.float64).expand(2, 55, 4))
    # Points bound to one joint move rigidly with it: skin_points' 3x3 rotates offsets.
    j = 19
    w = torch.zeros(2, 55, dtype=torch.float64)
    w[:, j] = 1
    d = torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    pts = torch.stack([out.joints_rest[0, j], out.joints_rest[0, j] + d])
    moved, rot = skin_points(pts, w, out.transforms)
    torch.testing.assert_close(moved[0, 0], out.joints[0, j], atol=1e-12, rtol=0)
    torch.testing.assert_close(moved[0, 1] - moved[0, 0], rot[0, 1] @ d, atol=1e-12, rtol=0)
    torch.testing.assert_close(rot[0, 0] @ rot[0, 0].T, torch.eye(3, dtype=torch.float64), atol=1e-12, rtol=0)
    # Skinning v_shaped with zero correctives is what the forward does when posedirs are zero.
    model.posedirs.zero_()
    out = model(**random_params(2, 10, 10, torch.float64, seed=4))
    torch.testing.assert_close(skin_points(out.v_shaped, model.lbs_weights, out.transforms)[0],
                               out.vertices, atol=1e-12, rtol=0)


def test_keypoints_and_unbatched_inputs(synthetic):
    model = load_body_model(synthetic)
    out = model(body_pose=0.3 * torch.ones(63), betas=torch.ones(1, 4))
    assert out.vertices.shape[0] == 1
    for name, idx in (("body", smplx_tables.OPENPOSE_BODY18), ("left_hand", smplx_tables.OPENPOSE_LEFT_HAND21),
                      ("right_hand", smplx_tables.OPENPOSE_RIGHT_HAND21), ("face", smplx_tables.OPENPOSE_FACE68)):
        assert torch.equal(out.keypoints[name], out.joints[:, idx])
    assert [v.shape[1] for v in out.keypoints.values()] == [18, 21, 21, 68]
    with pytest.raises(ValueError, match="body_pose"):
        model(body_pose=torch.zeros(2, 62))


def test_parts_from_segmentation_and_flame_ids(synthetic):
    model = load_body_model(synthetic)
    faces = model.faces.numpy()
    want = {"left_hand": set(range(*PART_RANGES["leftHand"])) | set(range(*PART_RANGES["leftHandIndex1"])),
            "right_hand": set(range(*PART_RANGES["rightHand"])) | set(range(*PART_RANGES["rightHandIndex1"])),
            "face": set(range(*FLAME_RANGE))}
    for name, ids in want.items():
        assert set(model.parts.vertex_ids[name].tolist()) == ids
        inside = np.array([all(int(v) in ids for v in tri) for tri in faces])
        assert np.array_equal(model.parts.face_ids[name], np.flatnonzero(inside))
        assert len(model.parts.face_ids[name]) > 50


def _smplx_flame_files(folder, seed=0):
    """A full FLAME correspondence (5023 SMPL-X ids, as SMPL-X__FLAME_vertex_ids.npy) and its masks (as
    FLAME_masks.pkl: a protocol-2 pickle of a dict of numpy id arrays, the real file's layout)."""
    import pickle

    rng = np.random.default_rng(seed)
    corr = rng.choice(np.arange(3000, 9930), 5023, replace=False).astype(np.int64)
    np.save(folder / "SMPL-X__FLAME_vertex_ids.npy", corr)
    masks = {"face": np.sort(rng.choice(np.arange(1400, 5023), 1700, replace=False)), "scalp": np.arange(0, 900),
             "left_ear": np.arange(900, 1000), "neck": np.arange(1000, 1400)}
    (folder / "FLAME_masks").mkdir(exist_ok=True)
    with open(folder / "FLAME_masks" / "FLAME_masks.pkl", "wb") as f:
        pickle.dump(masks, f, protocol=2)
    return corr, masks


def test_smplx_face_part_is_flames_face_region(tmp_path):
    """A full FLAME correspondence is cut to FLAME_masks.pkl's 'face' region (not scalp, ears, neck)."""
    path = write_synthetic_body(tmp_path / "SMPLX_NEUTRAL.npz", seed=2, num_vertices=9930, shape_columns=20)
    corr, masks = _smplx_flame_files(tmp_path)
    for given in (path, tmp_path):  # the npz named directly (mask one folder down) or the folder
        model = load_body_model(given)
        face = model.parts.vertex_ids["face"]
        assert set(face.tolist()) == set(corr[masks["face"]].tolist())
        assert len(face) == len(masks["face"]) < 5023
        assert not set(face.tolist()) & set(corr[masks["scalp"]].tolist())
        inside = np.isin(model.faces.numpy(), face).all(1)
        assert np.array_equal(model.parts.face_ids["face"], np.flatnonzero(inside))
    # Hands are untouched by the mask.
    assert set(model.parts.vertex_ids["left_hand"].tolist()) == (set(range(*PART_RANGES["leftHand"]))
                                                               | set(range(*PART_RANGES["leftHandIndex1"])))


def test_missing_or_foreign_face_mask_is_one_line(tmp_path):
    import pickle

    path = write_synthetic_body(tmp_path / "SMPLX_NEUTRAL.npz", seed=2, num_vertices=9930, shape_columns=20)
    _smplx_flame_files(tmp_path)
    mask = tmp_path / "FLAME_masks" / "FLAME_masks.pkl"
    mask.unlink()
    model = load_body_model(path)  # loads; the parts say what is missing when asked for
    assert not model.has_parts
    with pytest.raises(BodyModelError) as e:
        model.parts
    msg = str(e.value)
    assert "\n" not in msg and "SMPL-X__FLAME_vertex_ids.npy" in msg and "FLAME_masks.pkl" in msg and "5023" in msg

    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    cases = [({"face": Evil()}, "refers to code"), ({"scalp": np.arange(3)}, "no 'face' entry"),
             ({"face": np.array([0, 6000])}, "FLAME has 5023"), ([1, 2], "no 'face' entry"),
             ({"face": np.zeros((2, 2), np.int64)}, "not a list of FLAME vertex ids")]
    for payload, match in cases:
        with open(mask, "wb") as f:
            pickle.dump(payload, f, protocol=2)
        with pytest.raises(BodyModelError, match=match) as e:
            load_body_model(path)
        assert str(mask) in str(e.value) and "\n" not in str(e.value)
    assert not marker.exists()  # the crafted pickle never ran
    mask.write_bytes(b"not a pickle")
    with pytest.raises(BodyModelError, match="not a readable pickle"):
        load_body_model(path)


# --- loader -----------------------------------------------------------------------------------

def test_folder_layouts_env_var_and_meta(tmp_path, monkeypatch, synthetic):
    for layout in ("models/smplx", "smplx", "."):
        root = tmp_path / layout.replace("/", "_").replace(".", "flat")
        (root / layout).mkdir(parents=True)
        (root / layout / "SMPLX_NEUTRAL.npz").symlink_to(synthetic)
        write_part_files(root)  # part files at the top of the download folder
        model = load_body_model(root)
        assert model.meta["name"] == "synthetic" and model.meta["is_smplx"] is False
        assert len(model.parts.face_ids["face"]) > 0
        monkeypatch.setenv("DWG_SMPLX_DIR", str(root))
        assert load_body_model().meta["path"] == str(root / layout / "SMPLX_NEUTRAL.npz").replace("/./", "/")
    # Without dwg_meta the file is what the SMPL-X site ships and reads as SMPL-X.
    plain = write_synthetic_body(tmp_path / "plain" / "SMPLX_NEUTRAL.npz", meta=None, parts=False,
                                 num_vertices=9930, shape_columns=20)
    model = load_body_model(plain)
    assert model.meta["name"] == "SMPL-X" and model.meta["is_smplx"] is True
    assert not model.has_parts
    with pytest.raises(BodyModelError, match="vert_segmentation.json"):
        model.parts
    monkeypatch.setenv("DWG_SMPLX_DIR", str(tmp_path / "nowhere"))
    with pytest.raises(BodyModelError, match="DWG_SMPLX_DIR=.*nowhere"):
        load_body_model()


def test_meta_as_one_element_array_and_bad_meta(tmp_path):
    meta = {"name": "x", "source": "free body, test", "is_smplx": False}
    small = dict(parts=False, num_vertices=9930, shape_columns=20, num_faces=100, meta=None)
    path = write_synthetic_body(tmp_path / "a.npz", overrides={"dwg_meta": np.array([json.dumps(meta)])}, **small)
    assert load_body_model(path).meta["source"] == "free body, test"
    path = write_synthetic_body(tmp_path / "b.npz", overrides={"dwg_meta": np.array("{not json")}, **small)
    with pytest.raises(BodyModelError, match="dwg_meta"):
        load_body_model(path)


def test_missing_folder_lists_expected_files(tmp_path):
    (tmp_path / "SMPLX_MALE.npz").write_bytes(b"")
    with pytest.raises(BodyModelError) as e:
        load_body_model(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg
    for needle in ("SMPLX_NEUTRAL.npz", "smplx_vert_segmentation.json", "SMPL-X__FLAME_vertex_ids.npy",
                   "https://smpl-x.is.tue.mpg.de", "SMPLX_MALE.npz"):
        assert needle in msg
    with pytest.raises(BodyModelError, match="no such file"):
        load_body_model(tmp_path / "missing.npz")


@pytest.mark.parametrize("override, drop, match", [
    ({"weights": np.full((9930, 54), 1 / 54, np.float32)}, (),
     r"key 'weights' has shape \(9930, 54\), expected \(9930, 55\)"),
    ({"posedirs": np.zeros((9930, 3, 10), np.float32)}, (), r"key 'posedirs' has shape \(9930, 3, 10\)"),
    ({}, ("lmk_bary_coords",), "missing key.*lmk_bary_coords"),
    ({"kintree_table": np.zeros((2, 55), np.int64)}, (), "kintree_table"),
    ({"f": np.full((100, 3), 99999, np.int64)}, (), "key 'f' has vertex ids"),
])
def test_malformed_model_names_key_and_shape(tmp_path, override, drop, match):
    path = write_synthetic_body(tmp_path / "bad.npz", parts=False, num_vertices=9930, shape_columns=20,
                                num_faces=100, overrides=override, drop=drop)
    with pytest.raises(BodyModelError, match=match):
        load_body_model(path)


def test_malformed_part_file(tmp_path, synthetic):
    (tmp_path / "SMPLX_NEUTRAL.npz").symlink_to(synthetic)
    write_part_files(tmp_path)
    (tmp_path / "smplx_vert_segmentation.json").write_text(json.dumps({"leftHand": [1, 2]}))
    with pytest.raises(BodyModelError, match="leftHandIndex1"):
        load_body_model(tmp_path)


# --- the free body ------------------------------------------------------------------------------

def test_free_body_rest_geometry():
    model = load_body_model()
    assert model.meta["is_smplx"] is False and "free body" in (model.meta["source"] + model.meta["name"]).lower()
    out = model()
    J = out.joints_rest[0]
    name = smplx_tables.SMPLX_JOINT_NAMES.index
    assert J[name("left_wrist"), 0] > 0.3 > -0.3 > J[name("right_wrist"), 0]  # body's left on +x
    assert J[name("head"), 1] > J[name("neck"), 1] > J[name("pelvis"), 1] > J[name("left_knee"), 1]
    kp = out.keypoints
    assert kp["body"][0, 0, 2] > J[name("head"), 2]  # nose in front of the head joint (faces +z)
    assert kp["left_hand"][0, :, 0].min() > 0.3 and kp["right_hand"][0, :, 0].max() < -0.3
    face = kp["face"][0]
    assert (face[:, 1] > J[name("neck"), 1]).all() and (face[:, 2] > J[name("head"), 2] - 0.02).all()
    assert set(model.parts.vertex_ids) == {"left_hand", "right_hand", "face"}


def test_free_body_shoulder_moves_only_its_arm():
    model = load_body_model()
    pose = torch.zeros(1, 63)
    pose[0, 3 * smplx_tables.BODY_POSE_RIGHT_SHOULDER + 2] = 0.8
    rest, posed = model().joints[0], model(body_pose=pose).joints[0]
    moved = (posed - rest).norm(dim=-1)
    name = smplx_tables.SMPLX_JOINT_NAMES.index
    assert moved[name("right_elbow")] > 0.05 and moved[name("right_wrist")] > 0.1
    left_arm = [name(n) for n in ("left_shoulder", "left_elbow", "left_wrist")] + list(range(25, 40))
    assert moved[left_arm].max() < 1e-6
    out = model(body_pose=pose, transl=torch.tensor([[0.1, 0.2, 0.3]]))
    rest_h = torch.cat([out.joints_rest, torch.ones_like(out.joints_rest[..., :1])], -1)
    torch.testing.assert_close((out.transforms @ rest_h[..., None])[..., :3, 0], out.joints[:, :55],
                               atol=1e-5, rtol=0)

"""The committed free body (train/body/data/freebody*): format, skeleton, hard-coded ids, landmarks,
parts, metadata, and that the smplx package (dev oracle) reads it. Needs neither anny nor SMPL-X."""
import json
import zipfile

import numpy as np
import pytest

from dwg.runtime.smplx_tables import (EXTRA_JOINT_VERTEX_IDS, SMPLX_EXTRA_JOINTS, SMPLX_JOINT_NAMES,
                                      SMPLX_PARENTS)
from dwg.train.body import freebody

DATA = freebody.DATA_DIR
J = {n: i for i, n in enumerate(SMPLX_JOINT_NAMES)}
EXTRA = dict(SMPLX_EXTRA_JOINTS)
# iBUG-68 left/right pairs among points 17..67 (the 51 static landmarks), by iBUG number.
MIRROR = {17: 26, 18: 25, 19: 24, 20: 23, 21: 22, 31: 35, 32: 34, 36: 45, 37: 44, 38: 43, 39: 42,
          40: 47, 41: 46, 48: 54, 49: 53, 50: 52, 59: 55, 58: 56, 60: 64, 61: 63, 67: 65}
MIDLINE = (27, 28, 29, 30, 33, 51, 57, 62, 66)


@pytest.fixture(scope="module")
def model():
    with np.load(DATA / "freebody.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.fixture(scope="module")
def joints(model):
    return model["J_regressor"].astype(np.float64) @ model["v_template"].astype(np.float64)


@pytest.fixture(scope="module")
def seg():
    return json.loads((DATA / "freebody_vert_segmentation.json").read_text())


def _landmarks(model, faces_idx, bary):
    tri = model["v_template"][model["f"][faces_idx]]
    return np.einsum("...k,...kc->...c", bary, tri)


def test_keys_shapes_and_types(model):
    V, F = model["v_template"].shape[0], model["f"].shape[0]
    assert V >= EXTRA_JOINT_VERTEX_IDS.max() + 1 and V == 13718 and F == 27420
    expect = {"v_template": (V, 3), "f": (F, 3), "shapedirs": (V, 3, 400), "posedirs": (V, 3, 486),
              "J_regressor": (55, V), "weights": (V, 55), "kintree_table": (2, 55),
              "hands_componentsl": (45, 45), "hands_componentsr": (45, 45), "hands_meanl": (45,),
              "hands_meanr": (45,), "lmk_faces_idx": (51,), "lmk_bary_coords": (51, 3),
              "dynamic_lmk_faces_idx": (79, 17), "dynamic_lmk_bary_coords": (79, 17, 3)}
    for k, shape in expect.items():
        assert model[k].shape == shape, k
    for k in ("f", "kintree_table", "lmk_faces_idx", "dynamic_lmk_faces_idx"):
        assert np.issubdtype(model[k].dtype, np.integer), k
    assert model["f"].min() == 0 and model["f"].max() == V - 1
    np.testing.assert_array_equal(model["kintree_table"][0], SMPLX_PARENTS)
    np.testing.assert_array_equal(model["kintree_table"][1], np.arange(55))
    assert not model["posedirs"].any()
    sd = model["shapedirs"]
    assert np.abs(sd[:, :, :6]).max(axis=(0, 1)).min() > 1e-3   # six phenotype directions
    assert not sd[:, :, 6:300].any() and not sd[:, :, 352:].any()
    assert np.abs(sd[:, :, 300:352]).max(axis=(0, 1)).min() > 1e-4  # 52 facial actions
    np.testing.assert_array_equal(model["hands_componentsl"], np.eye(45))
    assert not model["hands_meanl"].any() and not model["hands_meanr"].any()


def test_weights_are_a_partition_of_unity(model):
    w = model["weights"].astype(np.float64)
    assert w.min() >= 0
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-5)
    assert (w.max(0) > 0.4).all(), "every joint drives some vertex"


def test_regressed_joints_sit_on_the_skeleton(model, joints):
    np.testing.assert_allclose(model["J_regressor"].sum(1), 1.0, atol=1e-4)
    j = joints
    np.testing.assert_allclose(j[J["pelvis"]], freebody.PELVIS_AT, atol=1e-4)
    hips = j[[J["left_hip"], J["right_hip"]]]
    assert abs(hips[:, 0].mean() - j[0, 0]) < 1e-3 and hips[0, 0] > 0.05 > -0.05 > hips[1, 0]
    for name in SMPLX_JOINT_NAMES:
        if name.startswith("left_"):
            r = j[J["right_" + name[5:]]]
            assert j[J[name], 0] > 0.01, name
            np.testing.assert_allclose(j[J[name]], r * [-1, 1, 1], atol=1e-4, err_msg=name)
    order = ["pelvis", "spine1", "spine2", "spine3", "neck", "head"]
    assert np.all(np.diff(j[[J[n] for n in order], 1]) > 0), "spine rises to the head"
    for s, sx in (("left", 1), ("right", -1)):
        arm = j[[J[f"{s}_{n}"] for n in ("shoulder", "elbow", "wrist", "middle1")]]
        assert np.all(np.diff(sx * arm[:, 0]) > 0.04)
        assert np.ptp(arm[:, 1]) < 0.01 and np.ptp(arm[:, 2]) < 0.01, "T-pose: arms along x"
        leg = j[[J[f"{s}_{n}"] for n in ("hip", "knee", "ankle")]]
        assert np.all(np.diff(leg[:, 1]) < -0.3)
        hand = np.nonzero(np.argmax(model["weights"], 1) >= 25)[0]
        tip = model["v_template"][hand, 0].max() if sx > 0 else -model["v_template"][hand, 0].min()
        assert sx * arm[2, 0] < tip < sx * arm[2, 0] + 0.25, "hands end the arms"
    height = np.ptp(model["v_template"][:, 1])
    assert height > 1.6 and height < 1.85, f"an adult's height in metres, got {height:.3f}"


def test_hard_coded_vertex_ids_sit_on_matching_anatomy(model, joints):
    v = model["v_template"].astype(np.float64)
    part = np.argmax(model["weights"], 1)
    head = np.nonzero(part == J["head"])[0]
    nose = v[EXTRA["nose"]]
    assert EXTRA["nose"] in head and nose[2] >= v[head, 2].max() - 1e-6 and abs(nose[0]) < 0.003
    for s, sx in (("left", 1), ("right", -1)):
        eye = v[EXTRA[f"{s}_eye_tip"]]
        assert np.linalg.norm(eye - joints[J[f"{s}_eye"]]) < 0.02 and sx * eye[0] > 0.02
        ear = v[EXTRA[f"{s}_ear"]]
        assert sx * ear[0] > 0.06 and abs(ear[1] - joints[J[f"{s}_eye"], 1]) < 0.06
        ankle = joints[J[f"{s}_ankle"]]
        heel, big, small = (v[EXTRA[f"{s}_{n}"]] for n in ("heel", "big_toe", "small_toe"))
        assert heel[2] < ankle[2] < big[2] - 0.1 and heel[1] < ankle[1] - 0.03
        assert sx * big[0] < sx * small[0], "big toe inside the small toe"
        for finger in ("thumb", "index", "middle", "ring", "pinky"):
            tip = v[EXTRA[f"{s}_{finger}_tip"]]
            j3 = joints[J[f"{s}_{finger}3"]]
            j2 = joints[J[f"{s}_{finger}2"]]
            assert 0.01 < np.linalg.norm(tip - j3) < 0.04, finger
            assert (tip - j3) @ (j3 - j2) > 0, f"{finger} tip beyond its last joint"
            d = np.linalg.norm(joints[25:] - tip, axis=1)
            assert 25 + np.argmin(d) == J[f"{s}_{finger}3"], finger


def test_landmarks_lie_on_the_face_and_are_symmetric(model, joints):
    lm = _landmarks(model, model["lmk_faces_idx"], model["lmk_bary_coords"])
    np.testing.assert_allclose(model["lmk_bary_coords"].sum(1), 1.0, atol=1e-5)
    assert (model["lmk_bary_coords"] >= -1e-6).all()
    head, eye_l = joints[J["head"]], joints[J["left_eye"]]
    assert (lm[:, 2] > head[2]).all() and (lm[:, 1] > joints[J["neck"], 1] + 0.03).all()
    assert (np.abs(lm[:, 0]) < 0.07).all()
    at = {k + 17: p for k, p in enumerate(lm)}
    for r, l in MIRROR.items():
        np.testing.assert_allclose(at[r], at[l] * [-1, 1, 1], atol=2e-3, err_msg=f"{r}-{l}")
        assert at[l][0] > 0, f"iBUG {l} on the body's left (+x)"
    for k in MIDLINE:
        assert abs(at[k][0]) < 2e-3, k
    assert at[21][1] > eye_l[1] > at[30][1] > at[33][1] > at[51][1] > at[57][1], "brows, eyes, nose, mouth"
    assert at[36][0] < at[39][0] < 0 < at[42][0] < at[45][0]
    assert at[48][0] < at[60][0] < 0 < at[64][0] < at[54][0]
    nose = model["v_template"][EXTRA["nose"]]
    assert abs(at[30][1] - nose[1]) < 0.01


def test_dynamic_contour_is_the_jaw_line(model, joints):
    c = _landmarks(model, model["dynamic_lmk_faces_idx"], model["dynamic_lmk_bary_coords"])
    front = c[0]
    np.testing.assert_allclose(front, front[::-1] * [-1, 1, 1], atol=3e-3)
    assert front[0, 0] < 0 < front[16, 0], "contour runs from the body's right to its left"
    assert front[8, 1] < front[0, 1] - 0.05 and abs(front[8, 0]) < 3e-3, "chin at the bottom"
    assert (front[:, 1] < joints[J["left_eye"], 1]).all()
    # Turning the head moves the silhouette: the bins are not all the same.
    assert np.abs(c[39] - c[0]).max() > 0.005 and np.abs(c[78] - c[0]).max() > 0.005


def test_part_files(model, seg):
    V = model["v_template"].shape[0]
    for name in ("leftHand", "leftHandIndex1", "rightHand", "rightHandIndex1", "head", "hips", "leftArm",
                 "rightForeArm", "leftFoot", "rightToeBase", "neck", "spine2"):
        assert len(seg[name]) > 0, name
    disjoint = [k for k in seg if k != "eyeballs"]
    all_ids = np.concatenate([seg[k] for k in disjoint])
    assert len(all_ids) == len(np.unique(all_ids)) == V, "parts partition the vertices"
    x = model["v_template"][:, 0]
    assert (x[seg["leftHandIndex1"]] > 0.65).all() and (x[seg["rightHand"]] < -0.6).all()
    flame = np.load(DATA / "freebody_FLAME_vertex_ids.npy")
    assert flame.ndim == 1 and np.issubdtype(flame.dtype, np.integer) and len(flame) > 500
    assert set(flame.tolist()) <= set(seg["head"]), "face ids lie in the head part"
    assert not set(flame.tolist()) & set(seg["eyeballs"])
    assert EXTRA["nose"] in set(flame.tolist())


def test_metadata_says_free_body(model):
    meta = json.loads(str(model["dwg_meta"]))
    assert meta["name"] == "freebody" and meta["is_smplx"] is False
    assert meta["source"] == "free body, from Anny/MakeHuman CC0"
    assert meta["builder"] == "dwg.train.body.freebody" and meta["anny_version"]
    assert len(meta["expression_names"]) == 52 and meta["expression_names"][24] == "jawOpen"


def test_npz_writer_is_deterministic(tmp_path, model):
    small = {k: model[k] for k in ("kintree_table", "lmk_bary_coords", "dwg_meta")}
    freebody.write_npz(tmp_path / "a.npz", small)
    freebody.write_npz(tmp_path / "b.npz", small)
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()
    with np.load(tmp_path / "a.npz") as z:
        for k in small:
            np.testing.assert_array_equal(z[k], small[k])
    with zipfile.ZipFile(DATA / "freebody.npz") as z:
        assert {i.date_time for i in z.infolist()} == {freebody.ZIP_DATE}, "committed npz made by write_npz"


def test_smplx_package_loads_and_poses_it(model, joints):
    import smplx  # dev extra: the oracle for the format
    import torch

    m = smplx.SMPLX(str(DATA / "freebody.npz"), use_pca=False, use_face_contour=True, num_betas=300,
                    num_expression_coeffs=100, ext="npz")
    with torch.no_grad():
        out = m()
        np.testing.assert_allclose(out.joints[0, :55].numpy(), joints, atol=1e-5)
        np.testing.assert_allclose(out.vertices[0].numpy(), model["v_template"], atol=1e-6)
        np.testing.assert_allclose(out.joints[0, 55:76].numpy(), model["v_template"][EXTRA_JOINT_VERTEX_IDS],
                                   atol=1e-6)
        lm = _landmarks(model, model["lmk_faces_idx"], model["lmk_bary_coords"])
        np.testing.assert_allclose(out.joints[0, 76:127].numpy(), lm, atol=1e-5)
        pose = torch.zeros(1, 63)
        pose[0, 3 * (J["left_shoulder"] - 1) + 2] = -np.pi / 2   # left arm down
        posed = m(body_pose=pose)
    pj = posed.joints[0].numpy()
    wrist = pj[J["left_wrist"]]
    assert wrist[1] < joints[J["left_shoulder"], 1] - 0.4 and abs(wrist[0] - joints[J["left_shoulder"], 0]) < 0.05
    np.testing.assert_allclose(pj[J["right_wrist"]], joints[J["right_wrist"]], atol=1e-5)

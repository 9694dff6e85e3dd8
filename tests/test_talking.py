"""Talking avatars: jaw, eyes and expressions from motion files drive the face."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dwg.runtime.avatar import Avatar, expression_note, static_feeds
from dwg.runtime.motion import load_motion
from dwg.runtime.play import sample_paths
from dwg.runtime.player import face_camera
from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES
from dwg.usd import read_avatar

JAW = SMPLX_JOINT_NAMES.index("jaw")


@pytest.fixture(scope="module")
def asset():
    return read_avatar(sample_paths()[0])


@pytest.fixture(scope="module")
def avatar(asset):
    return Avatar(asset)


def talkshow_clip(path, F=5, jaw_open=0.4, expression=0.0):
    """TalkSHOW's (F, 265) demo output whose jaw opens over the clip (root pi about x, its frame)."""
    a = np.zeros((F, 265), np.float32)
    a[:, 0] = np.linspace(0.0, jaw_open, F)  # jaw about x: positive opens
    a[:, 9] = np.pi
    a[:, 165] = expression
    np.save(path, a)
    return load_motion(path)


def test_talkshow_jaw_opening_moves_the_mouth_and_little_else(tmp_path, avatar):
    m = talkshow_clip(tmp_path / "talk.npy")
    posed = avatar.pose(avatar.motion_params(m, 0, m.num_frames))
    moved = np.linalg.norm(posed.means[-1] - posed.means[0], axis=1)
    jaw = posed.joints[0, JAW]
    dist = np.linalg.norm(posed.means[0] - jaw, axis=1)
    mouth = moved > 0.003
    assert mouth.sum() > 30                                     # the mouth region moves...
    assert dist[mouth].max() < 0.2                              # ...and it is all around the jaw
    assert moved[dist > 0.3].max() < 1e-4                       # the rest of the body stays put
    # The chin goes down as the jaw opens (positive rotation about x), the skull does not.
    chin = mouth & (posed.means[0, :, 1] < jaw[1])
    assert chin.sum() > 10 and (posed.means[-1, chin, 1] - posed.means[0, chin, 1]).mean() < -0.003
    assert np.allclose(posed.joints[-1, SMPLX_JOINT_NAMES.index("head")],
                       posed.joints[0, SMPLX_JOINT_NAMES.index("head")], atol=1e-6)


def test_flame_expressions_weight_the_smplx_blend_shapes_and_not_the_free_body(tmp_path, asset, avatar):
    m = talkshow_clip(tmp_path / "talk.npy", F=2, jaw_open=0.0, expression=1.0)
    m = dataclasses.replace(m, global_orient=np.zeros_like(m.global_orient), transl=np.zeros_like(m.transl),
                            pelvis_transform=np.zeros((3, 3), np.float32))
    smplx = Avatar(dataclasses.replace(asset, body_model_is_free=False))
    base = smplx.pose({"global_orient": np.zeros((1, 3), np.float32)})
    posed = smplx.pose(smplx.motion_params(m, 0, 1))
    assert smplx.motion_params(m, 0, 1)["expression"][0, 0] == 1.0
    # Rest pose: a mesh-bound Gaussian moves by the barycentric blend of its triangle's first blend shape.
    f = static_feeds(smplx.asset)
    corners = f["bound_triangles"][f["bound_triangle_index"]]
    want = np.einsum("mk,mkc->mc", f["bound_barycentrics"], f["part_exprdirs"][0][corners])
    got = (posed.means - base.means)[0, asset.num_free:]
    assert np.abs(want).max() > 1e-3 and np.allclose(got, want, atol=2e-5)
    # The free body's blend shapes are ARKit actions: FLAME coefficients are not applied, and a note says so.
    free_params = avatar.motion_params(m, 0, 1)["expression"]
    assert free_params.shape == (1, avatar.num_expression) and not free_params.any()  # the graph's width kept
    free = avatar.pose(avatar.motion_params(m, 0, 1))
    assert np.allclose(free.means, avatar.pose({"global_orient": np.zeros((1, 3), np.float32)}).means, atol=1e-6)
    assert "FLAME" in expression_note(asset, m) and expression_note(smplx.asset, m) is None
    assert expression_note(asset, dataclasses.replace(m, expression=np.zeros_like(m.expression))) is None


def test_motionx_face_columns_pass_through(tmp_path):
    a = np.zeros((3, 322), np.float32)
    a[:, 156] = 0.31          # jaw about x
    a[:, 159:209] = np.linspace(-0.5, 0.5, 50)
    np.save(tmp_path / "mx.npy", a)
    m = load_motion(tmp_path / "mx.npy", fps=30)
    assert np.allclose(m.jaw_pose[:, 0], 0.31) and np.allclose(m.expression[1], np.linspace(-0.5, 0.5, 50))


def test_face_camera_frames_the_face_from_the_front(tmp_path, avatar):
    m = talkshow_clip(tmp_path / "talk.npy", F=1, jaw_open=0.0)
    params = avatar.motion_params(m, 0, 1)
    params["global_orient"] = np.array([[0.0, np.pi / 2, 0.0]], np.float32)  # turned to face +X
    posed = avatar.pose(params)
    cam = face_camera(256)(0, posed.joints[0])
    assert np.allclose(cam.centre[[1, 2]] - posed.joints[0, JAW, [1, 2]], [0.03, 0.0], atol=0.05)
    assert cam.centre[0] - posed.joints[0, JAW, 0] > 0.5       # in front of the turned face (+X)
    uv, z = cam.project(posed.joints[0, [JAW, JAW + 1, JAW + 2]].astype(np.float64))
    assert (z > 0).all() and np.all(np.abs(uv - 128) < 60)      # the face in the middle of the picture
    head = SMPLX_JOINT_NAMES.index("pelvis")
    uv, _ = cam.project(posed.joints[0, [head]].astype(np.float64))
    assert uv[0, 1] > 256                                      # the pelvis below the frame

"""Export: the ONNX skinning matches its torch twin, the player matches the body layer, dwg-export writes
a clean .usdz and a standard PLY. One graph export per session (the graphs hold no per-avatar data)."""
import os

import numpy as np
import pytest
import torch

from dwg.export.cli import main as export_main
from dwg.export.skinning import pose_torch
from dwg.export.template_avatar import template_avatar
from dwg.train.avatar.posing import forward_kinematics, rodrigues
from dwg.runtime.avatar import Avatar, dense_weights, free_blocks, free_shapedirs
from dwg.runtime.graphs import PARAM_SIZES
from dwg.train.body import load_body_model
from dwg.train.body.model import batch_rodrigues, kinematic_chain, skin_points
from dwg.usd import read_avatar, validate_package, write_avatar


@pytest.fixture(scope="module")
def body():
    return load_body_model(None, num_expression=10)


@pytest.fixture(scope="module")
def exported(body, tmp_path_factory):
    asset = template_avatar(body, num_free=400, seed=1)
    path = tmp_path_factory.mktemp("export") / "a.usdz"
    write_avatar(asset, path)
    return asset, path


def random_params(F=4, E=10, seed=0, scale=0.4):
    rng = np.random.default_rng(seed)
    p = {n: (scale * rng.normal(size=(F, w))).astype(np.float32) for n, w in PARAM_SIZES}
    p["expression"] = rng.normal(size=(F, E)).astype(np.float32)
    p["transl"] = rng.normal(size=(F, 3)).astype(np.float32)
    p["global_orient"][0] = [0.0, 3.1, 0.0]  # near a half turn: where quaternion signs flip
    p["body_pose"][1] = 0.0  # the exact zero vector (Rodrigues guard)
    return p


def qerr(a, b):
    return np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1)).max()


def test_fk_and_rodrigues_match_the_body_layer():
    rng = np.random.default_rng(0)
    v = torch.as_tensor(rng.normal(size=(3, 55, 3)), dtype=torch.float64)
    v[0, 3] = 0
    assert torch.allclose(rodrigues(v), batch_rodrigues(v), atol=1e-9)
    rest = torch.as_tensor(rng.normal(size=(55, 3)), dtype=torch.float64)
    from dwg.runtime.smplx_tables import SMPLX_PARENTS
    G = forward_kinematics(batch_rodrigues(v), rest, SMPLX_PARENTS)
    joints, A = kinematic_chain(batch_rodrigues(v), rest[None].expand(3, 55, 3), [int(p) for p in SMPLX_PARENTS])
    assert torch.allclose(G[:, :, :3, 3], joints, atol=1e-9)
    assert torch.allclose(G[:, :, :3, :3], A[:, :, :3, :3], atol=1e-12)


def test_onnx_matches_torch(exported):
    asset, path = exported
    avatar = Avatar.load(path)
    params = random_params()
    betas = np.random.default_rng(5).normal(size=(4, 10)).astype(np.float32)
    posed = avatar.pose(params, betas=betas)
    with torch.no_grad():
        fp, fq, bp, bq, joints, body = (t.numpy() for t in pose_torch(asset, params, betas=betas))
    N = asset.num_free
    assert np.abs(posed.body_vertices - body).max() < 1e-5
    assert np.abs(posed.means[:, :N] - fp).max() < 1e-5
    assert np.abs(posed.means[:, N:] - bp).max() < 1e-5
    assert np.abs(posed.joints - joints).max() < 1e-5
    assert qerr(posed.quats[:, :N], fq) < 1e-5
    assert qerr(posed.quats[:, N:], bq) < 1e-5
    assert np.allclose(np.linalg.norm(posed.quats, axis=-1), 1, atol=1e-5)


def test_free_blocks_hold_the_dense_weights_and_the_stored_order_needs_few_joints(exported):
    """Each block of free Gaussians carries exactly its rows of the dense weights on the joints it uses
    (two at least) and its shape directions; blocks tile the Gaussians. The template stores them by
    strongest joint, so a block uses far fewer joints than the same Gaussians shuffled."""
    import dataclasses

    asset, _ = exported
    N = asset.num_free
    dense = dense_weights(asset.free.joint_indices, asset.free.joint_weights, 55)
    dirs = free_shapedirs(asset)
    blocks = free_blocks(asset, 64)
    assert [b.lo for b in blocks] == list(range(0, 64 * len(blocks), 64)) and blocks[-1].hi == N
    assert N // 64 == len(blocks) and blocks[-1].hi - blocks[-1].lo < 128
    for b in blocks:
        rows = np.zeros((b.hi - b.lo, 55), np.float32)
        rows[:, b.joints] = b.weights
        assert len(b.joints) >= 2 and np.array_equal(b.joints, np.unique(b.joints))
        np.testing.assert_allclose(rows, dense[b.lo:b.hi], rtol=0, atol=1e-7)
        np.testing.assert_array_equal(b.shapedirs, dirs[:, b.lo:b.hi])
    shuffled = np.random.default_rng(0).permutation(N)
    free = dataclasses.replace(asset.free, joint_indices=asset.free.joint_indices[shuffled],
                               joint_weights=asset.free.joint_weights[shuffled],
                               body_triangles=asset.free.body_triangles[shuffled],
                               body_barycentrics=asset.free.body_barycentrics[shuffled])
    mixed = free_blocks(dataclasses.replace(asset, free=free), 64)
    used, shuffled_used = (np.mean([len(b.joints) for b in bs]) for bs in (blocks, mixed))
    assert 1.5 * used < shuffled_used, (used, shuffled_used)


def test_player_matches_the_body_layer(body, exported):
    """Independent of our graph: bound Gaussians = barycentric blend of the body's posed vertices,
    joints = the body's joints, free Gaussians = the body layer's own LBS with the same weights."""
    asset, path = exported
    assert not body.posedirs.abs().max() > 0, "the free body has no pose correctives"
    avatar = Avatar.load(path)
    params = random_params(F=3, seed=2)
    params["expression"][:] = 0  # rest joints here do not follow expression (documented)
    posed = avatar.pose(params)
    with torch.no_grad():
        out = body(**{k: torch.as_tensor(v) for k, v in params.items()})
        W = torch.as_tensor(dense_weights(asset.free.joint_indices, asset.free.joint_weights, 55))
        free, _ = skin_points(torch.as_tensor(asset.free.positions), W, out.transforms)
    verts = out.vertices.numpy()
    vid = np.concatenate([body.parts.vertex_ids[n] for n in ("left_hand", "right_hand", "face")])
    _, tris = asset.part_triangles()
    ref = np.einsum("mk,fmkc->fmc", asset.bound.barycentrics, verts[:, vid][:, tris[asset.bound.triangles]])
    N = asset.num_free
    assert np.abs(posed.means[:, N:] - ref).max() < 2e-5
    assert np.abs(posed.joints[:, :76] - out.joints[:, :76].numpy()).max() < 2e-5
    assert np.abs(posed.means[:, :N] - free.numpy()).max() < 2e-5
    # with expression, the face moves exactly as the body layer's does (part vertices follow it)
    params["expression"] = np.random.default_rng(3).normal(size=(3, 10)).astype(np.float32)
    posed = avatar.pose(params)
    with torch.no_grad():
        out = body(**{k: torch.as_tensor(v) for k, v in params.items()})
    ref = np.einsum("mk,fmkc->fmc", asset.bound.barycentrics,
                    out.vertices.numpy()[:, vid][:, tris[asset.bound.triangles]])
    moved = np.abs(ref - posed.means[:, N:]).max()
    assert moved < 0.02  # joint shift from expression only (J_regressor of the expression offsets)


def test_template_layout(exported, body):
    asset, _ = exported
    T = sum(len(body.parts.face_ids[n]) for n in ("left_hand", "right_hand", "face"))
    assert asset.num_bound == 6 * T
    assert np.allclose(asset.bound.barycentrics[:6].sum(1), 1) and np.allclose(asset.bound.scales[:, 2], 0)
    assert np.allclose(asset.bound.barycentrics[:6], [[2/3, 1/6, 1/6], [1/6, 2/3, 1/6], [1/6, 1/6, 2/3],
                                                      [1/6, 5/12, 5/12], [5/12, 1/6, 5/12], [5/12, 5/12, 1/6]])
    assert asset.free.joint_indices.shape[1] == 8 and np.allclose(asset.free.joint_weights.sum(1), 1, atol=1e-6)
    assert asset.body_model_is_free and asset.body_model == body.meta["name"]


def test_cli_writes_clean_usdz_and_ply(tmp_path):
    out, ply = tmp_path / "cli.usdz", tmp_path / "cli.ply"
    assert export_main(["-o", str(out), "--gaussians", "300", "--ply", str(ply), "--prompt", "a test",
                        "--ply-frame", "yup"]) == 0
    asset = read_avatar(out)
    assert asset.prompt == "a test" and asset.num_free == 300
    assert validate_package(out) == []
    blob = ply.read_bytes()
    head, body = blob.split(b"end_header\n", 1)
    props = [l.split()[-1].decode() for l in head.splitlines() if l.startswith(b"property")]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[-8:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    assert props[9:-8] == [f"f_rest_{i}" for i in range(45)]  # Inria's load_ply default degree 3
    n = asset.num_free + asset.num_bound
    data = np.frombuffer(body, "<f4").reshape(n, len(props))
    assert np.array_equal(data[:300, :3], asset.free.positions)
    assert np.allclose(np.exp(data[:300, -7:-4]), asset.free.scales, rtol=1e-5)
    assert np.allclose(1 / (1 + np.exp(-data[:300, -8])), asset.free.opacities, atol=1e-6)
    assert np.allclose(data[:300, -4:], asset.free.orientations)


def test_cli_bad_paths_exit_2_and_leave_nothing(tmp_path, capsys):
    assert export_main(["-o", str(tmp_path / "x.usdz"), "--gaussians", "300",
                        "--ply", str(tmp_path / "no" / "x.ply")]) == 2
    assert export_main(["-o", str(tmp_path / "no" / "x.usdz"), "--gaussians", "300"]) == 2
    assert export_main(["-o", str(tmp_path / "y.usdz"), "--smplx", str(tmp_path / "missing.npz")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(l.startswith("dwg-export: error:") for l in err)
    assert os.listdir(tmp_path) == []


def test_quaternions_from_matrices_take_the_first_largest_branch():
    """The graph's Shepperd construction (0/1 branch factors on per-component rows) against the numpy
    twin's argmax over stacked candidates: general matrices and the ties of exact half-turns."""
    from dwg.runtime.rotations import quat_from_rotmat
    from dwg.train.avatar.posing import quat_from_matrix
    rng = np.random.default_rng(4)
    half_turns = [2 * np.outer(a, a) / np.dot(a, a) - np.eye(3) for a in
                  ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, -1, 0], [0, 1, -1], [-1, 0, 1], [1, -1, 1])]
    m = np.concatenate([rng.normal(size=(2000, 3, 3)), np.eye(3)[None], np.stack(half_turns)])
    got = quat_from_matrix(torch.as_tensor(m)).numpy()
    assert np.abs(got - quat_from_rotmat(m)).max() < 1e-12  # the same candidate, so the same sign


def test_skinned_gaussians_match_the_plain_blend():
    """Per-component skinning of free Gaussians against the (N, 3, 4) blend written out directly."""
    from dwg.runtime.gaussians import quat_multiply
    from dwg.runtime.rotations import quat_from_rotmat
    from dwg.train.avatar.posing import skin_gaussians
    rng = np.random.default_rng(5)
    F, N, J = 3, 50, 55
    w = rng.random((N, J)) ** 8
    w /= w.sum(1, keepdims=True)
    S = rng.normal(size=(F, J, 3, 4))
    pos, rot, t = rng.normal(size=(F, N, 3)), rng.normal(size=(F, N, 4)), rng.normal(size=(F, 1, 3))
    rot /= np.linalg.norm(rot, axis=-1, keepdims=True)
    L = np.einsum("nj,fjrc->fnrc", w, S)
    got_p, got_q = (a.numpy() for a in skin_gaussians(*(torch.as_tensor(a) for a in (w, S, pos, rot, t))))
    assert np.abs(got_p - (np.einsum("fnrc,fnc->fnr", L[..., :3], pos) + L[..., 3] + t)).max() < 1e-12
    assert np.abs(got_q - quat_multiply(quat_from_rotmat(L[..., :3]), rot)).max() < 1e-12

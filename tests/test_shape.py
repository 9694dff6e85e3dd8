"""Shape editing and pose correctives through the skinning graph, against the body layer's own forward
pass: the body mesh, the mesh-bound and the free Gaussians follow new betas; zero betas change nothing."""
import copy

import numpy as np
import onnxruntime as ort
import pytest
import torch

from dwg.export.skinning import _example_inputs, export_bound_skinning, export_free_skinning, export_skinning
from dwg.export.template_avatar import template_avatar
from dwg.runtime.avatar import Avatar
from dwg.runtime.graphs import (BOUND_SKINNING_INPUTS, BOUND_SKINNING_OUTPUTS, FREE_SKINNING_INPUTS,
                                FREE_SKINNING_OUTPUTS, PARAM_SIZES, SKINNING_INPUTS, SKINNING_OUTPUTS)
from dwg.train.avatar.posing import BoundSkinning, FreeSkinning, Skinning
from dwg.train.body import load_body_model
from dwg.usd import write_avatar

PART_NAMES = ("left_hand", "right_hand", "face")


@pytest.fixture(scope="module")
def body():
    return load_body_model(None, num_expression=10)


def _avatar(asset, tmp_path_factory, name):
    path = tmp_path_factory.mktemp(name) / "a.usdz"
    write_avatar(asset, path)
    return Avatar.load(path)


@pytest.fixture(scope="module")
def shaped(body, tmp_path_factory):
    asset = template_avatar(body, num_free=500, seed=3)
    return asset, _avatar(asset, tmp_path_factory, "shape")


def _params(F, seed, scale=0.3, expression=False):
    rng = np.random.default_rng(seed)
    p = {n: (scale * rng.normal(size=(F, w))).astype(np.float32) for n, w in PARAM_SIZES}
    p["transl"] = rng.normal(size=(F, 3)).astype(np.float32)
    if expression:
        p["expression"] = rng.normal(size=(F, 10)).astype(np.float32)
    return p


def _forward(body, params, betas):
    with torch.no_grad():
        return body(betas=torch.as_tensor(betas), **{k: torch.as_tensor(v) for k, v in params.items()})


def _on_surface(asset, verts, faces):
    """Points at the free Gaussians' binding barycentrics on per-frame vertices (F, V, 3)."""
    corners = verts[:, faces[asset.free.body_triangles]]  # (F, N, 3, 3)
    return np.einsum("nk,fnkc->fnc", asset.free.body_barycentrics, corners)


def _bound_reference(asset, body, verts):
    vid = np.concatenate([body.parts.vertex_ids[n] for n in PART_NAMES])
    _, tris = asset.part_triangles()
    return np.einsum("mk,fmkc->fmc", asset.bound.barycentrics, verts[:, vid][:, tris[asset.bound.triangles]])


def test_a_pose_without_the_body_mesh_changes_no_other_number(shaped):
    """body=False (the player's pose: it renders no body mesh) leaves the posed body out and every
    Gaussian and joint bit for bit as with it, on new betas too."""
    _, avatar = shaped
    params = _params(4, seed=2, expression=True)
    betas = np.linspace(-1, 1, 10).astype(np.float32)
    a, b = avatar.pose(params, betas=betas), avatar.pose(params, betas=betas, body=False)
    assert b.body_vertices is None and a.body_vertices.shape[1] > 1000
    for x, y in ((a.means, b.means), (a.quats, b.quats), (a.scales, b.scales), (a.joints, b.joints)):
        assert np.array_equal(x, y)


def test_zero_betas_change_nothing(shaped):
    _, avatar = shaped
    params = _params(3, seed=1, expression=True)
    a, b = avatar.pose(params), avatar.pose(params, betas=np.zeros(10, np.float32))
    for x, y in ((a.means, b.means), (a.quats, b.quats), (a.joints, b.joints), (a.body_vertices, b.body_vertices)):
        assert np.array_equal(x, y)
    moved = avatar.pose(params, betas=np.eye(10, dtype=np.float32)[:3])
    assert np.abs(moved.means - a.means).max() > 1e-3  # and non-zero ones do move it


def test_betas_shapes_and_limits(shaped):
    _, avatar = shaped
    params = _params(2, seed=2)
    b = np.linspace(-1, 1, 10).astype(np.float32)
    assert np.array_equal(avatar.pose(params, betas=b).means, avatar.pose(params, betas=np.stack([b, b])).means)
    short = avatar.pose(params, betas=b[:4]).means  # fewer betas: the rest are zero
    assert np.array_equal(short, avatar.pose(params, betas=np.concatenate([b[:4], np.zeros(6, np.float32)])).means)
    with pytest.raises(ValueError, match="11 betas given, the avatar carries 10"):
        avatar.pose(params, betas=np.zeros(11))
    with pytest.raises(ValueError, match="betas must be finite"):
        avatar.pose(params, betas=np.full(10, np.nan))


def test_body_mesh_and_free_gaussians_follow_new_betas(body, shaped):
    """Rest pose: every point is exact (no skinning blend), so the free Gaussians must sit on the
    reshaped surface where they were sampled; posed: the body mesh is the body layer's."""
    asset, avatar = shaped
    rng = np.random.default_rng(4)
    betas = (1.5 * rng.normal(size=(3, 10))).astype(np.float32)
    faces = avatar.body_faces
    rest = {"transl": rng.normal(size=(3, 3)).astype(np.float32)}
    out = _forward(body, rest, betas)
    posed = avatar.pose(rest, betas=betas)
    ref = _on_surface(asset, out.vertices.numpy(), faces)
    N = asset.num_free
    assert np.abs(ref - asset.free.positions - rest["transl"][:, None]).max() > 0.01  # the betas matter
    assert np.abs(posed.means[:, :N] - ref).max() < 1e-3  # the bound: 1 mm
    assert np.abs(posed.means[:, :N] - ref).max() < 2e-5  # and in fact float32-exact
    assert np.abs(posed.body_vertices - out.vertices.numpy()).max() < 2e-5

    params = _params(3, seed=5)
    out = _forward(body, params, betas)
    posed = avatar.pose(params, betas=betas)
    assert np.abs(posed.body_vertices - out.vertices.numpy()).max() < 2e-5
    assert np.abs(posed.joints[:, :55] - out.joints[:, :55].numpy()).max() < 2e-5
    assert np.abs(posed.means[:, N:] - _bound_reference(asset, body, out.vertices.numpy())).max() < 2e-5
    # Posed, a free Gaussian blends its triangle's skin weights (and keeps 8) where the surface blends
    # skinned vertices: a millimetre apart in these random poses, with or without new betas.
    err = np.abs(posed.means[:, :N] - _on_surface(asset, out.vertices.numpy(), faces)).max()
    plain = _forward(body, params, np.zeros_like(betas))
    err0 = np.abs(avatar.pose(params).means[:, :N] - _on_surface(asset, plain.vertices.numpy(), faces)).max()
    assert err < 2e-3 and err < 1.5 * err0 + 2e-4


def test_pose_correctives_follow_the_body_layer(body, shaped, tmp_path_factory):
    """A body model with pose correctives on a scattered subset of vertices (the free body has none):
    the body mesh and the mesh-bound Gaussians move as the body layer's forward pass moves them."""
    asset, _ = shaped
    model = copy.deepcopy(body)
    rng = np.random.default_rng(6)
    pd = np.zeros(tuple(model.posedirs.shape), np.float32)
    some = rng.choice(model.num_vertices, model.num_vertices // 5, replace=False)
    some = np.union1d(some, model.parts.vertex_ids["left_hand"][::2])
    pd[some] = 2e-3 * rng.normal(size=(len(some),) + pd.shape[1:])
    model.posedirs = torch.as_tensor(pd)
    corrected = template_avatar(model, num_free=300, seed=3, graphs=asset.graphs)
    assert corrected.body.corrective_vertices.shape == (len(some),)
    avatar = _avatar(corrected, tmp_path_factory, "correctives")
    params = _params(3, seed=7, scale=0.5)
    betas = rng.normal(size=(3, 10)).astype(np.float32)
    out = _forward(model, params, betas)
    posed = avatar.pose(params, betas=betas)
    plain = _forward(body, params, betas).vertices.numpy()
    assert np.abs(out.vertices.numpy() - plain).max() > 5e-3  # the correctives matter here
    assert np.abs(posed.body_vertices - out.vertices.numpy()).max() < 2e-5
    N = corrected.num_free
    assert np.abs(posed.means[:, N:] - _bound_reference(corrected, model, out.vertices.numpy())).max() < 2e-5


def test_graph_matches_torch_on_random_inputs():
    """Random values in every input (not an avatar): ONNX and torch agree to 1e-5."""
    args = _example_inputs(frames=3)
    # Distinct corners: the example's random triangles may repeat a vertex (no frame to compare).
    args[SKINNING_INPUTS.index("bound_triangles")] = torch.arange(8)[:, None] + torch.arange(3)
    sess = ort.InferenceSession(export_skinning(), providers=["CPUExecutionProvider"])
    got = sess.run(None, {n: a.numpy() for n, a in zip(SKINNING_INPUTS, args)})
    with torch.no_grad():
        want = [t.numpy() for t in Skinning()(*args)]
    for name, g, w in zip(SKINNING_OUTPUTS, got, want):
        err = np.abs(g - w).max(-1)
        if "rotations" in name:  # q and -q are the same rotation
            err = np.minimum(err, np.abs(g + w).max(-1))
        assert g.shape == w.shape and err.max() < 1e-5 * max(1.0, np.abs(w).max()), name


def test_free_graph_matches_torch_and_a_block_of_used_joints_is_the_dense_sum():
    """free_skinning on random inputs agrees with FreeSkinning to 1e-5; and a block fed only the joints
    its weights use (their transforms and weight columns) gives the posing of all 55 dense columns."""
    rng = np.random.default_rng(3)
    F, n, J, S = 3, 40, 55, 4
    q = rng.normal(size=(F, n, 4))
    x = {"skinning_transforms": rng.normal(size=(F, J, 12)), "transl": rng.normal(size=(F, 3)),
         "betas": rng.normal(size=(F, S)), "free_positions": rng.normal(size=(F, n, 3)),
         "free_rotations": q / np.linalg.norm(q, axis=-1, keepdims=True), "free_weights": np.zeros((n, J)),
         "free_shapedirs": 0.1 * rng.normal(size=(S, n, 3))}
    used = np.array([0, 3, 9, 30])
    x["free_weights"][:, used] = rng.dirichlet(np.ones(len(used)), n)
    x = {k: v.astype(np.float32) for k, v in x.items()}
    sess = ort.InferenceSession(export_free_skinning(), providers=["CPUExecutionProvider"])
    got = sess.run(None, x)
    with torch.no_grad():
        want = [t.numpy() for t in FreeSkinning()(*(torch.as_tensor(x[k]) for k in FREE_SKINNING_INPUTS))]
    block = sess.run(None, dict(x, skinning_transforms=np.ascontiguousarray(x["skinning_transforms"][:, used]),
                                free_weights=np.ascontiguousarray(x["free_weights"][:, used])))
    for name, g, w, b in zip(FREE_SKINNING_OUTPUTS, got, want, block):
        assert g.shape == w.shape == b.shape == ((F, n, 3) if "positions" in name else (F, n, 4))
        assert np.abs(g - w).max() < 1e-5 * max(1.0, np.abs(w).max()), name
        assert np.abs(b - g).max() < 1e-5 * max(1.0, np.abs(g).max()), name
    assert np.abs(got[0] - x["free_positions"]).max() > 0.1  # it moved them


def test_bound_graph_matches_torch_and_a_block_of_its_triangles_is_the_whole():
    """bound_skinning on random inputs agrees with BoundSkinning to 1e-5; and a block of Gaussians fed
    only the run of triangles it uses (ids shifted into the run) gives the same numbers bit for bit."""
    rng = np.random.default_rng(5)
    F, T, m = 3, 30, 50
    q = rng.normal(size=(F, T, 4))
    table = np.concatenate([q / np.linalg.norm(q, axis=-1, keepdims=True), rng.normal(size=(F, T, 9))], -1)
    lq = rng.normal(size=(m, 4))
    x = {"bound_triangle_frames": table.astype(np.float32), "transl": rng.normal(size=(F, 3)).astype(np.float32),
         "bound_triangle_index": np.sort(rng.integers(0, T, m)),
         "bound_barycentrics": rng.dirichlet(np.ones(3), m).astype(np.float32),
         "bound_local_rotations": (lq / np.linalg.norm(lq, axis=-1, keepdims=True)).astype(np.float32)}
    sess = ort.InferenceSession(export_bound_skinning(), providers=["CPUExecutionProvider"])
    got = sess.run(None, x)
    with torch.no_grad():
        want = [t.numpy() for t in BoundSkinning()(*(torch.as_tensor(x[k]) for k in BOUND_SKINNING_INPUTS))]
    lo, hi = 10, 37
    first, last = x["bound_triangle_index"][lo], x["bound_triangle_index"][hi - 1] + 1
    block = sess.run(None, {"bound_triangle_frames": np.ascontiguousarray(table[:, first:last], np.float32),
                            "transl": x["transl"], "bound_triangle_index": x["bound_triangle_index"][lo:hi] - first,
                            "bound_barycentrics": x["bound_barycentrics"][lo:hi],
                            "bound_local_rotations": x["bound_local_rotations"][lo:hi]})
    assert 0 < first and last < T  # a run inside the table
    for name, g, w, b in zip(BOUND_SKINNING_OUTPUTS, got, want, block):
        assert g.shape == w.shape == ((F, m, 3) if "positions" in name else (F, m, 4))
        assert np.abs(g - w).max() < 1e-5 * max(1.0, np.abs(w).max()), name
        np.testing.assert_array_equal(b, g[:, lo:hi], err_msg=name)
    corners = table[:, x["bound_triangle_index"], 4:].reshape(F, m, 3, 3)
    on_triangle = np.einsum("mk,fmkc->fmc", x["bound_barycentrics"], corners) + x["transl"][:, None]
    assert np.abs(got[0] - on_triangle).max() < 1e-5  # at its barycentrics on its triangle, moved by transl


def test_bound_blocks_change_no_number(shaped, monkeypatch):
    """The mesh-bound Gaussians posed in uneven blocks (shared out between workers for one frame, in
    frame groups for more) are those of one block over all of them, bit for bit."""
    import dwg.runtime.avatar as avatar_module

    asset, _ = shaped
    M = asset.num_bound
    monkeypatch.setattr(avatar_module, "_BOUND_BLOCK", 10 * M)
    whole = Avatar(asset, threads=2)
    monkeypatch.setattr(avatar_module, "_BOUND_BLOCK", M // 7 + 5)
    cut = Avatar(asset, threads=2)
    assert len(whole._bound_blocks) == 1 and len(cut._bound_blocks) == 6
    assert all(b.last - b.first < M // 7 for b in cut._bound_blocks)  # each reads a short run of triangles
    for F in (1, 4):
        p = _params(F, seed=7, expression=True)
        a, b = whole.pose(p, betas=np.full(10, 0.5, np.float32)), cut.pose(p, betas=np.full(10, 0.5, np.float32))
        for name in ("means", "quats", "scales"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert np.abs(a.means[:, asset.num_free:] - a.means[:1, asset.num_free:]).max() > 1e-3 or F == 1


def test_dwg_play_betas_interpolate_over_the_clip(tmp_path, capsys):
    """--betas/--betas-to: frame i gets b0 + (b1 - b0) i / (n - 1); the CLI's frames are the API's."""
    from dwg.runtime.motion import load_motion, resample
    from dwg.runtime.play import betas_path, main, sample_paths
    from dwg.runtime.player import front_cameras, motion_anchor, render_frames

    path = betas_path("0,1", "2,1,4", 5, 10)
    assert np.allclose(path(0), [0, 1, 0]) and np.allclose(path(2), [1, 1, 2]) and np.allclose(path(4), [2, 1, 4])
    assert np.array_equal(betas_path("1,2", None, 5, 10), [1, 2]) and betas_path(None, None, 5, 10) is None
    for argv, match in ((["--betas-to", "1"], "--betas-to: give --betas too"),
                        (["--betas", "1,x"], "--betas: '1,x' is not a comma-separated list"),
                        (["--betas", ",".join(["1"] * 11)], "--betas: 11 coefficients given, the avatar carries 10")):
        assert main(["--sample", "--png-dir", str(tmp_path / "bad"), "--size", "32", "--quiet"] + argv) == 2
        err = capsys.readouterr().err
        assert match in err and err.count("\n") == 1
    assert not (tmp_path / "bad").exists()

    out = tmp_path / "frames"
    assert main(["--sample", "--png-dir", str(out), "--size", "48", "--max-frames", "3", "--quiet",
                 "--betas=2,0,-2", "--betas-to=-2,0,2"]) == 0
    import cv2
    got = [cv2.imread(str(out / f"frame_{i:06d}.png"))[..., ::-1] for i in range(3)]
    avatar_path, motion_path = sample_paths()
    from dwg.runtime.avatar import Avatar
    avatar = Avatar.load(avatar_path)
    motion = resample(load_motion(motion_path), 30.0)
    b = betas_path("2,0,-2", "-2,0,2", 3, 10)
    cams = front_cameras(avatar, 48, anchor=motion_anchor(avatar, motion))  # what --camera front plays
    want = list(render_frames(avatar, motion, cams, max_frames=3, betas=b))
    plain = list(render_frames(avatar, motion, cams, max_frames=3))
    assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert np.abs(want[0].astype(int) - plain[0].astype(int)).mean() > 0.5  # the shape shows

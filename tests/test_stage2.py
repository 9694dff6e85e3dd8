"""Stage II model: KNN-smoothed LBS weights, mesh-bound Gaussians, NRDeform, extraction, a few steps."""
import numpy as np
import pytest
import torch
import trimesh

from dwg.train.avatar.extraction import ExtractionConfig, extract_free_points, lattice_points
from dwg.train.avatar.h3ga import H3GA
from dwg.train.avatar.lbs import smooth_weights
from dwg.train.avatar.nearest import nearest_triangles
from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig
from dwg.train.body import load_body_model
from dwg.train.nerf.field import NGPField
from dwg.train.poses import a_pose

TINY_GRID = NRDeformConfig(num_levels=2, log2_table_size=8, base_resolution=4, finest_resolution=8.0)
TINY_FIELD = dict(num_levels=2, log2_table_size=8, base_resolution=4, finest_resolution=16.0, hidden_dim=16,
                  num_hidden_layers=1)


@pytest.fixture(scope="module")
def body():
    return load_body_model()


def with_posedirs(body, scale=0.003, seed=0):
    """The free body with random small pose correctives (it has none; a real SMPL-X has them)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        body.posedirs.copy_(scale * torch.randn(body.posedirs.shape, generator=g))
    return body


@pytest.fixture(scope="module", params=["free body", "posedirs"])
def any_body(request):
    b = load_body_model()
    return with_posedirs(b) if request.param == "posedirs" else b


def quat_to_matrix(q):
    w, x, y, z = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(q.shape[:-1] + (3, 3))


def direct_smoothing(W, pts, d2, passes, k, min_distance):
    """The paper's update written out point by point with brute-force neighbours."""
    W = W.astype(np.float64).copy()
    for _ in range(passes):
        new = W.copy()
        for g in range(len(pts)):
            if d2[g] <= min_distance ** 2:
                continue
            dng = ((pts - pts[g]) ** 2).sum(1)
            dng[g] = np.inf
            nb = np.argsort(dng)[:k]
            c = 1.0 / (dng[nb] * d2[nb])
            new[g] = (c / c.sum()) @ W[nb]
        W = new
    return W


def test_knn_smoothing_equals_the_paper_formula():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-1, 1, (80, 3))
    W0 = rng.random((80, 7))
    W0 /= W0.sum(1, keepdims=True)
    d2 = rng.uniform(0, 0.05, 80) ** 2  # about half within 0.01 m of the template: those keep W0
    got = smooth_weights(W0, pts, d2, passes=3, k=6, min_distance=0.01)
    want = direct_smoothing(W0, pts, d2, 3, 6, 0.01)
    assert np.abs(got - want).max() < 1e-5
    frozen = d2 <= 1e-4
    assert 10 < frozen.sum() < 70 and np.abs(got[frozen] - W0[frozen]).max() < 1e-6
    assert np.abs(got[~frozen] - W0[~frozen]).max() > 1e-2  # the others did move


def exhaustive_nearest(mesh, pts):
    """Closest point over every (point, triangle) pair: (closest (n, 3), distance (n,), triangle (n,))."""
    T = len(mesh.faces)
    c = trimesh.triangles.closest_point(np.tile(mesh.triangles, (len(pts), 1, 1)), np.repeat(pts, T, axis=0))
    d = np.linalg.norm(c - np.repeat(pts, T, axis=0), axis=1).reshape(len(pts), T)
    best = d.argmin(1)
    rows = np.arange(len(pts))
    return c.reshape(len(pts), T, 3)[rows, best], d[rows, best], best


def test_nearest_triangles_match_an_exhaustive_query():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    pts = np.random.default_rng(1).uniform(-1.5, 1.5, (300, 3))
    near = nearest_triangles(mesh.vertices, mesh.faces, pts)
    closest, dist, _ = exhaustive_nearest(mesh, pts)
    assert np.abs(np.sqrt(near.sq_distance) - dist).max() < 1e-9
    on = np.einsum("nk,nkc->nc", near.barycentrics, mesh.vertices[mesh.faces[near.triangle]])
    assert np.abs(on - closest).max() < 1e-9


def sphere_template():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    centroids = mesh.triangles_center
    parts = {"left_hand": np.flatnonzero(centroids[:, 0] > 0.2), "face": np.flatnonzero(centroids[:, 1] > 0.25)}
    return mesh, parts


def test_extraction_keeps_the_dense_sphere_minus_the_parts():
    mesh, parts = sphere_template()
    centre = np.array([0.1, -0.2, 0.0])
    mesh.apply_translation(centre)
    dens = lambda x: 20.0 * ((x - torch.as_tensor(centre, dtype=x.dtype)).norm(dim=-1) < 0.55).to(x.dtype)  # noqa: E731
    cfg = ExtractionConfig(resolution=21, bound=1.0, chunk=1000)
    ext = extract_free_points(dens, mesh.vertices, mesh.faces, parts, cfg, centre=centre)
    R = cfg.resolution
    grid = lattice_points(np.arange(R ** 3), R, 1.0, centre).astype(np.float64)
    inside = np.linalg.norm(grid - centre, axis=1) < 0.55
    assert abs(ext.threshold - 20.0 * inside.mean()) < 1e-5 and ext.above_threshold == inside.sum()
    pts = grid[inside]
    _, dist, tri = exhaustive_nearest(mesh, pts)
    hand, face = np.isin(tri, parts["left_hand"]), np.isin(tri, parts["face"])
    keep = ~((hand & (dist < 0.1)) | (face & (dist < 0.01)))
    assert 0 < (~keep).sum() < len(keep)
    want = {tuple(np.round(p, 5)) for p in pts[keep]}
    assert {tuple(np.round(p, 5)) for p in ext.positions.astype(np.float64)} == want


def tiny_h3ga(body, n=64, seed=0):
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        canon = body(body_pose=torch.as_tensor(a_pose(), dtype=torch.float32)[None])
    ids = rng.choice(body.num_vertices, n, replace=False)
    pos = canon.vertices[0, ids].numpy() + rng.normal(0, 0.01, (n, 3))
    W = body.lbs_weights[ids].numpy()
    return H3GA(body, NGPField(**TINY_FIELD), pos, W, NRDeform(TINY_GRID, centre=canon.joints[0, 0]), a_pose())


def random_params(body, F=2, seed=3):
    g = torch.Generator().manual_seed(seed)
    p = {n: 0.3 * torch.randn(F, w, generator=g) for n, w in
         (("global_orient", 3), ("body_pose", 63), ("jaw_pose", 3), ("leye_pose", 3), ("reye_pose", 3),
          ("left_hand_pose", 45), ("right_hand_pose", 45), ("transl", 3))}
    p["expression"] = torch.randn(F, body.num_expression, generator=g)
    return p


def test_bound_gaussians_stay_on_their_triangles(any_body):
    """With zero hand betas the part vertices are the body model's own forward (pose, expression, jaw,
    pose correctives when the body has them); hand betas reshape the hands; the Gaussians sit at their
    barycentrics on the posed triangles."""
    body = any_body
    model = tiny_h3ga(body)
    p = random_params(body)
    vid = model.part_vertex_ids
    tri = model.bound.triangles[model.bound.triangle_index]
    with torch.no_grad():
        model.bound.barycentric_logits.add_(0.5 * torch.randn_like(model.bound.barycentric_logits))
        plain = body(**p).vertices[:, vid].double()
        got0 = model(p).means[:, model.num_free:].double()
        model.hand_betas.copy_(torch.linspace(-1.5, 1.5, body.num_betas))
        out = model(p)
        pp, F = model._params(p)
        pose = torch.cat([pp[n] for n in ("global_orient", "body_pose", "jaw_pose", "leye_pose", "reye_pose",
                                          "left_hand_pose", "right_hand_pose")], 1).reshape(F, -1, 3)
        from dwg.train.avatar.posing import skinning_transforms

        _, S64 = skinning_transforms(pose, model.rest_joints, model.bind_inverse, model.parents)
        verts = model.part_vertices(pp, F, S64)[0] + pp["transl"][:, None].double()
    bary = model.bound.barycentrics().double()[None, :, :, None]
    # The body model runs in float32 from the zero pose; the model skins float32 canonical vertices.
    assert torch.abs(got0 - (bary * plain[:, tri]).sum(2)).max() < 2e-4
    hand_moved = (verts - plain).norm(dim=-1)
    assert float(hand_moved[:, model.part_is_hand].max()) > 1e-3 and float(hand_moved[:, ~model.part_is_hand].max()) < 2e-4
    corners = verts[:, tri]  # (F, M, 3, 3)
    want = (bary * corners).sum(2)
    got = out.means[:, model.num_free:].double()
    assert torch.abs(got - want).max() < 1e-5
    assert model.part_is_hand.any() and (~model.part_is_hand).any()
    # Flat along the triangle normal, which the Gaussian's third axis follows.
    n = torch.linalg.cross(corners[:, :, 1] - corners[:, :, 0], corners[:, :, 2] - corners[:, :, 0])
    n = n / n.norm(dim=-1, keepdim=True)
    axis3 = quat_to_matrix(out.quats[:, model.num_free:].double())[..., 2]
    assert torch.abs(axis3 - n).max() < 1e-3
    assert float(out.scales[:, model.num_free:, 2].abs().max()) == 0.0
    # The jaw moves the face and expressions change it; neither moves the hands.
    with torch.no_grad():
        q = dict(p, jaw_pose=p["jaw_pose"] + 0.3)
        moved = (model(q).means - out.means)[:, model.num_free:].norm(dim=-1)
    face = ~model.part_is_hand[tri[:, 0]]
    assert float(moved[:, face].max()) > 1e-3
    if not body.posedirs.any():  # random correctives tie every joint to every vertex
        assert float(moved[:, ~face].max()) < 1e-6


def test_nrdeform_offsets_are_applied_in_canonical_space(body):
    model = tiny_h3ga(body)
    d = torch.tensor([0.02, -0.01, 0.03])
    with torch.no_grad():
        model.nrdeform.heads.bias[:3] = d / model.nrdeform.cfg.position_scale
        model.nrdeform.heads.bias[3:6] = 0.5 / model.nrdeform.cfg.scale_scale * 1e-3
        p = random_params(body)
        out = model(p)
        canon = body(body_pose=torch.as_tensor(a_pose(), dtype=torch.float32)[None]).transforms.double()
        posed = body(**{k: v for k, v in p.items() if k != "expression"}).transforms.double()
    S = posed @ torch.linalg.inv(canon)  # (F, J, 4, 4): canonical -> posed, from the body layer's own kinematics
    x = (model.free_positions.detach().double() + d.double())
    x = torch.cat([x, torch.ones_like(x[:, :1])], 1)
    want = torch.einsum("nj,fjrc,nc->fnr", model.free_weights.double(), S[:, :, :3], x)
    assert torch.abs(out.means[:, :model.num_free].double() - want).max() < 1e-5
    assert torch.allclose(out.scales[:, :model.num_free], torch.full_like(out.scales[:, :model.num_free], 0.0015))


def test_nrdeform_split_first_layer_equals_the_concatenated_layer():
    torch.manual_seed(0)
    net = NRDeform(TINY_GRID, centre=(0.1, 0.0, 0.0))
    with torch.no_grad():
        for prm in net.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
        x, pose = 0.8 * torch.rand(50, 3) - 0.4, torch.randn(3, 63)
        dp, ds, dq = net(x, pose)
        enc = net.encoding(x - net.centre)
        h = torch.cat([enc[None].expand(3, -1, -1), pose[:, None].expand(-1, 50, -1)], -1)
        h = torch.nn.functional.leaky_relu(net.first(h), 0.01)
        for layer in net.hidden:
            h = torch.nn.functional.leaky_relu(layer(h), 0.01)
        o = net.heads(h)
    assert dp.shape == (3, 50, 3) and dq.shape == (3, 50, 4)
    scale = float(o.abs().max())  # float32 round-off relative to the largest output
    assert torch.abs(dp - 0.01 * o[..., :3]).max() < 1e-6 * 0.01 * scale
    assert torch.abs(ds - 0.001 * o[..., 3:6]).max() < 1e-6 * 0.001 * scale
    assert torch.abs(dq - o[..., 6:]).max() < 1e-6 * scale
    assert float(o.abs().max()) > 1e-2


@pytest.fixture(scope="module")
def standin(tmp_path_factory):
    from dwg.train.guidance.loading import load_guidance_models
    from dwg.train.guidance.standin import build_standin

    sd, cn = build_standin(tmp_path_factory.mktemp("standin"))
    return load_guidance_models(str(sd), str(cn))


def test_stage2_steps_run_and_reach_every_trained_part(body, standin, tmp_path):
    from dwg.train.config import apply_overrides
    from dwg.train.poses import Curriculum
    from dwg.train.stage2 import Stage2Config, Stage2System

    # Hands only (no face mesh) keeps the bound Gaussians at 38k, the CPU cost of a step.
    cfg = Stage2Config(prompt="a knight", device="cpu", steps=3, resolution=32, nrdeform=TINY_GRID,
                       curriculum=Curriculum(stage_steps=1), expressions=False)
    apply_overrides(cfg, {"extraction.resolution": 14, "lbs.passes": 2, "guidance.resolution": 32,
                          "camera.face_prob": 0.0, "camera.radius_range": [2.6, 2.6], "camera.fovy_range": [50.0, 50.0],
                          "camera.elevation_range": [90.0, 90.0], "camera.azimuth_range": [-20.0, 20.0]})
    torch.manual_seed(0)
    system = Stage2System(cfg, NGPField(**TINY_FIELD), body, guidance_models=standin)
    assert system.build_stats["free"] > 50 and system.model.num_bound > 1000
    m = system.model
    before = m.free_positions.detach().clone(), m.hand_betas.detach().clone()
    from dwg.train.run import LoopConfig, RunLoop

    loop = RunLoop(system, tmp_path, {}, LoopConfig(), progress=False)
    records = [loop.train_step()]
    loop.step = 2
    records.append(loop.train_step())
    assert [r["phase"] for r in records] == ["canonical", "random"]
    assert all(np.isfinite(r["loss"]) and not r["skipped"] for r in records)
    for name, prm in (("free_positions", m.free_positions), ("free_log_scales", m.free_log_scales),
                      ("hand_betas", m.hand_betas), ("nrdeform.heads", m.nrdeform.heads.weight),
                      ("nrdeform.first", m.nrdeform.first.weight), ("barycentrics", m.bound.barycentric_logits),
                      ("field", next(m.field.mlp.parameters()))):
        assert prm.grad is not None and float(prm.grad.abs().max()) > 0, name
    assert float((m.free_positions.detach() - before[0]).abs().max()) > 0
    assert float((m.hand_betas.detach() - before[1]).abs().max()) > 0
    assert system.position_lr(0) == pytest.approx(1.6e-4) and system.position_lr(3) == pytest.approx(1.6e-6)

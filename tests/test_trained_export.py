"""A trained avatar's export: field and NRDeform graphs against their torch modules, baked colours
against the field graph, the torch render of the trained H3GA against the runtime render of its .usdz,
and the smoke run dwg-train --stage all -> dwg-export --run -> dwg-play end to end."""
import json

import numpy as np
import onnxruntime as ort
import pytest
import torch

from dwg.runtime.cameras import spherical_camera

SMOKE = ["--set", "pretrain.steps=3", "--set", "sds_steps=2", "--set", "march.warmup_steps=2",
         "--set", "stage2.steps=3", "--set", "stage2.extraction.resolution=20", "--set", "stage2.resolution=32",
         "--set", "stage2.lbs.passes=5", "--set", "stage2.curriculum.stage_steps=1", "--set", "stage2.checkpoint_every=2"]


def _session(data: bytes):
    return ort.InferenceSession(data, providers=["CPUExecutionProvider"])


def _poses(n=5, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        p = {"global_orient": 0.3 * rng.standard_normal((1, 3)), "body_pose": 0.3 * rng.standard_normal((1, 63)),
             "left_hand_pose": 0.3 * rng.standard_normal((1, 45)), "right_hand_pose": 0.3 * rng.standard_normal((1, 45)),
             "jaw_pose": 0.1 * rng.standard_normal((1, 3)), "transl": 0.05 * rng.standard_normal((1, 3))}
        if i == 0:
            p = {k: np.zeros_like(v) for k, v in p.items()}
        out.append({k: v.astype(np.float32) for k, v in p.items()})
    return out


def psnr(a, b):
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return 10 * np.log10(1.0 / max(mse, 1e-20))


def test_nrdeform_graph_in_blocks_equals_the_module():
    """NRDeformGraph's blocked convolutions (torch and its ONNX export) against NRDeform.from_features, for
    counts below, at and between whole blocks, several frames, trained-like (non-zero) heads."""
    from dwg.export.trained_graphs import export_nrdeform
    from dwg.train.avatar.graph_modules import ROW, NRDeformGraph
    from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig

    torch.manual_seed(0)
    net = NRDeform(NRDeformConfig(num_levels=2, log2_table_size=8, base_resolution=4, finest_resolution=8.0))
    with torch.no_grad():
        for prm in net.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
    sess = _session(export_nrdeform(net))
    for n in (2, 5, ROW, 2 * ROW + 3):
        feats, pose = torch.randn(n, net.first.out_features), torch.randn(3, 63)
        with torch.no_grad():
            want = net.from_features(feats, net.pose_features(pose))
            graph = NRDeformGraph(net)(feats, pose)
        got = sess.run(None, {"deform_features": feats.numpy(), "body_pose": pose.numpy()})
        for g, t, w in zip(got, graph, want):
            assert g.shape == t.shape == w.shape == (3, n, w.shape[-1])
            assert float(w.abs().max()) > 1e-3  # the offsets are not trivially zero
            np.testing.assert_allclose(t.numpy(), w.numpy(), atol=1e-6, rtol=0)
            np.testing.assert_allclose(g, w.numpy(), atol=1e-5, rtol=0)


def check_graphs(model, asset, rng):
    """field and nrdeform graphs vs their torch modules, at the avatar's own and at random inputs."""
    from dwg.train.avatar.graph_modules import FieldGraph, NRDeformGraph

    field, nrd = _session(asset.graphs["field"].onnx), _session(asset.graphs["nrdeform"].onnx)
    own = np.concatenate([asset.free.positions, asset.bound.positions])
    rand = (own[rng.integers(0, len(own), 300)] + 0.05 * rng.standard_normal((300, 3))).astype(np.float32)
    for x in (own, rand):
        with torch.no_grad():
            want = FieldGraph(model)(torch.as_tensor(x))
        got = field.run(None, {"positions": x})
        for g, w in zip(got, want):
            np.testing.assert_allclose(g.reshape(w.shape), w.numpy(), atol=1e-5, rtol=0)
    feats = field.run(["deform_features"], {"positions": asset.free.positions})[0]
    pose = (0.5 * rng.standard_normal((3, 63))).astype(np.float32)
    with torch.no_grad():
        want = model.nrdeform(torch.as_tensor(asset.free.positions), torch.as_tensor(pose))  # concatenated layer
        split = NRDeformGraph(model.nrdeform)(torch.as_tensor(feats), torch.as_tensor(pose))
    got = nrd.run(None, {"deform_features": feats, "body_pose": pose})
    for g, w, s in zip(got, want, split):
        np.testing.assert_allclose(g, w.numpy(), atol=1e-5, rtol=0)
        np.testing.assert_allclose(s.numpy(), w.numpy(), atol=1e-6, rtol=0)
    # float16 hash tables (dwg-export --half-field): within 1e-3 of the float32 module.
    from dwg.export.trained_graphs import export_field

    half = _session(export_field(model, half=True)).run(None, {"positions": own})
    with torch.no_grad():
        want = FieldGraph(model)(torch.as_tensor(own))
    for g, w in zip(half, want):
        assert float(np.abs(g.reshape(w.shape) - w.numpy()).max()) <= 1e-3
    # Baked colours and opacities are the field graph's at the Gaussians' canonical positions.
    _, colours, opacities = field.run(None, {"positions": own})
    sh = np.concatenate([asset.free.sh, asset.bound.sh])[:, 0]
    from dwg.runtime.splat import SH_C0

    np.testing.assert_allclose(0.5 + SH_C0 * sh, colours, atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.concatenate([asset.free.opacities, asset.bound.opacities]), opacities.reshape(-1),
                               atol=1e-5, rtol=0)


def check_renders(model, avatar_path, size=64):
    """The torch render of the H3GA vs the runtime render of its package in 5 poses: PSNR >= 50 dB."""
    from dwg.runtime import Avatar
    from dwg.runtime.splat import splat
    from dwg.train.render import rasterize

    avatar = Avatar.load(avatar_path)
    scores = []
    for i, p in enumerate(_poses()):
        cam = spherical_camera(2.4, 40.0 * i, 90.0, 50.0, (0.0, 0.0, 0.0), size, size)
        with torch.no_grad():
            g = model({k: torch.as_tensor(v) for k, v in p.items()})
            ref = rasterize(g.means[0], g.quats[0], g.scales[0], g.opacities, g.colours,
                            torch.as_tensor(cam.viewmat, dtype=torch.float32), torch.as_tensor(cam.K, dtype=torch.float32),
                            size, size, background=torch.ones(3))["rgb"].numpy()
        posed = avatar.pose(p)
        got = splat(posed.means[0], posed.quats[0], posed.scales[0], posed.opacities, posed.colors, cam.viewmat, cam.K,
                    size, size, background=np.ones(3), sh_degree=posed.sh_degree)[..., :3]
        assert (ref < 0.9).mean() > 0.02  # the avatar is in view
        scores.append(psnr(ref, got))
    assert min(scores) >= 50.0, scores
    return scores


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """dwg-train --stage all --preset smoke, shortened further (a few steps per stage)."""
    from dwg.train.cli import main

    out = tmp_path_factory.mktemp("smoke") / "run"
    args = ["--prompt", "a dancer", "--out", str(out), "--stage", "all", "--preset", "smoke", "--no-progress",
            "--set", "guidance.standin_dir=" + str(out.parent / "si"), "--set",
            "stage2.guidance.standin_dir=" + str(out.parent / "si")] + SMOKE
    assert main(args) == 0
    return out


def test_smoke_train_export_play(smoke_run, tmp_path, capsys):
    from dwg.export.cli import main as export_main
    from dwg.runtime.play import main as play_main
    from dwg.runtime.play import sample_paths
    from dwg.train.avatar.io import load_avatar
    from dwg.train.body import load_body_model
    from dwg.usd import read_avatar

    logs = [json.loads(r) for r in (smoke_run / "stage2_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logs] == [0, 1, 2] and all(np.isfinite(r["loss"]) for r in logs)
    usdz, ply = tmp_path / "avatar.usdz", tmp_path / "avatar.ply"
    assert export_main(["--run", str(smoke_run), "-o", str(usdz), "--ply", str(ply)]) == 0
    assert ply.stat().st_size > 0
    asset = read_avatar(usdz)
    assert set(asset.graphs) == {"skinning", "free_skinning", "bound_skinning", "nrdeform", "field"}
    from dwg.runtime.graphs import GRAPH_INTERFACES
    assert {n: g.interface_version for n, g in asset.graphs.items()} == {n: GRAPH_INTERFACES[n] for n in asset.graphs}
    model, _ = load_avatar(smoke_run, load_body_model())
    assert float(model.nrdeform.heads.weight.abs().max()) > 0  # Stage II trained NRDeform
    check_graphs(model, asset, np.random.default_rng(1))
    check_renders(model, usdz)
    video = tmp_path / "play.mp4"
    assert play_main([str(usdz), str(sample_paths()[1]), "--max-frames", "3", "--size", "48", "-o", str(video), "--quiet"]) == 0
    assert video.stat().st_size > 0


def test_stage2_resume_is_exact(smoke_run, tmp_path):
    """Stage II stopped after its checkpoint at step 2 and resumed repeats step 2's loss."""
    import shutil

    from dwg.train.cli import main

    part = tmp_path / "run"
    shutil.copytree(smoke_run, part)
    for f in ("avatar.pt", "stage2_log.jsonl", "checkpoints/stage2_last.pt"):
        (part / f).unlink()
    from dwg.train.stage2 import build_stage2_config, train_stage2

    over = {a.split("=", 1)[0][len("stage2."):]: a.split("=", 1)[1] for a in SMOKE[1::2] if a.startswith("stage2.")}
    over = {k: json.loads(v) if v[0].isdigit() else v for k, v in over.items()}
    over["guidance.standin_dir"] = str(smoke_run.parent / "si")
    cfg = build_stage2_config("smoke", overrides=dict(over, prompt="a dancer"))
    train_stage2(cfg, part, progress=False, stop_at=2)
    assert main(["--out", str(part), "--stage", "2", "--resume", "--no-progress", "--preset", "smoke"]) == 0
    a = {r["step"]: r["loss"] for r in map(json.loads, (smoke_run / "stage2_log.jsonl").read_text().splitlines())}
    b = {r["step"]: r["loss"] for r in map(json.loads, (part / "stage2_log.jsonl").read_text().splitlines())}
    assert sorted(b) == [0, 1, 2] and b == a


def test_bad_runs_fail_with_one_line(smoke_run, tmp_path, capsys):
    """--stage 2 without a field, a field of another body, a corrupt or crafted checkpoint: one line, exit 2."""
    import pickle
    import shutil

    from dwg.train.cli import main
    from dwg.train.run import CheckpointError, load_checkpoint

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["--out", str(empty), "--stage", "2", "--preset", "smoke", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "field.pt" in err and str(empty) in err

    other = tmp_path / "other"
    shutil.copytree(smoke_run, other)
    data = torch.load(other / "field.pt", weights_only=True)
    data["body"]["sha256"] = "0" * 64
    torch.save(data, other / "field.pt")
    assert main(["--out", str(other), "--stage", "2", "--preset", "smoke", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "field.pt" in err and "trained on body model" in err

    # A checkpoint that would run code when unpickled: refused, and the code never runs.
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    ck = other / "checkpoints" / "stage2_last.pt"
    with open(ck, "wb") as f:
        pickle.dump({"format": "dwg.train.checkpoint", "x": Evil()}, f)
    with pytest.raises(CheckpointError, match="needs code to load"):
        load_checkpoint(ck)
    assert not marker.exists()
    data["body"] = torch.load(smoke_run / "field.pt", weights_only=True)["body"]
    torch.save(data, other / "field.pt")
    for content in (b"garbage", None):
        if content is None:
            torch.save({"weights": torch.zeros(2)}, ck)
        else:
            ck.write_bytes(content)
        assert main(["--out", str(other), "--stage", "2", "--resume", "--preset", "smoke", "--no-progress"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and str(ck) in err and "checkpoint" in err
    assert not marker.exists()


@pytest.fixture(scope="module")
def exported(smoke_run):
    """(the smoke run's H3GA on the free body, its AvatarAsset with graphs), exported once."""
    from dwg.export.trained_avatar import trained_avatar
    from dwg.train.avatar.io import load_avatar
    from dwg.train.body import load_body_model

    model, _ = load_avatar(smoke_run, load_body_model())
    return model, trained_avatar(model)


def test_pose_correctives_parity(smoke_run, exported, tmp_path):
    """On a body with pose correctives (the free body with random small posedirs standing in for SMPL-X's)
    the trained H3GA moves its mesh-bound Gaussians by them, and the exported asset (posedirs in canonical
    space) poses the same Gaussians: positions within 1e-4 m, renders >= 50 dB in 5 poses."""
    from dwg.export.trained_avatar import trained_avatar
    from dwg.runtime import Avatar
    from dwg.train.avatar.io import load_avatar
    from dwg.train.body import load_body_model
    from dwg.usd import write_avatar

    plain, asset = exported
    body = load_body_model()
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        body.posedirs.copy_(0.003 * torch.randn(body.posedirs.shape, generator=g))
    model, _ = load_avatar(smoke_run, body)
    path = tmp_path / "posedirs.usdz"
    write_avatar(trained_avatar(model, graphs=asset.graphs), path)  # the same trained networks
    avatar = Avatar.load(path)
    N = model.num_free
    moved = 0.0
    for p in _poses():
        with torch.no_grad():
            want = model({k: torch.as_tensor(v) for k, v in p.items()}).means[0, N:].numpy()
            before = plain({k: torch.as_tensor(v) for k, v in p.items()}).means[0, N:].numpy()
        got = avatar.pose(p).means[0][N:]
        assert float(np.abs(got - want).max()) < 1e-4
        moved = max(moved, float(np.abs(want - before).max()))
    assert moved > 5e-3  # the correctives do move the bound Gaussians
    check_renders(model, path)


def test_betas_reshape_a_trained_avatar(exported, tmp_path):
    """Shape editing of a trained avatar in the runtime: new betas move the bound Gaussians with the
    posed part mesh (they stay at their barycentrics on it) and the free ones with their binding points
    on the Body mesh; the runtime's reshaped Body mesh is the body model's own forward with those betas
    (torch): exact on the torso and head, within 1 cm (99%) elsewhere for a 27 cm reshape."""
    from dwg.runtime import Avatar
    from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES
    from dwg.usd import write_avatar

    model, asset = exported
    body = model.body
    path = tmp_path / "shape.usdz"
    write_avatar(asset, path)
    avatar = Avatar.load(path)
    N = model.num_free
    betas = np.zeros(body.num_betas, np.float32)
    betas[:4] = [1.0, -1.0, 0.8, -0.6]
    p = _poses()[2]
    a, b = avatar.pose(p), avatar.pose(p, betas=betas)
    faces = body.faces.numpy()
    tri_ids = model.part_vertex_ids.numpy()[model.bound.triangles.numpy()[model.bound.triangle_index.numpy()]]
    bary = asset.bound.barycentrics.astype(np.float64)
    for posed in (a, b):
        on_mesh = np.einsum("mk,mkc->mc", bary, posed.body_vertices[0][tri_ids])
        assert float(np.abs(posed.means[0][N:] - on_mesh).max()) < 1e-4
    assert float(np.abs(b.means[0][N:] - a.means[0][N:]).max()) > 5e-3  # the betas did move them

    fb = asset.free.body_barycentrics
    corners = faces[asset.free.body_triangles]
    binding = lambda posed: np.einsum("nk,nkc->nc", fb, posed.body_vertices[0][corners])  # noqa: E731
    d_bind = binding(b) - binding(a)
    d_free = b.means[0][:N] - a.means[0][:N]
    scale = np.linalg.norm(d_bind, axis=1)
    assert np.median(scale) > 5e-3
    rel = np.linalg.norm(d_free - d_bind, axis=1) / np.maximum(scale, 1e-6)
    assert np.median(rel) < 0.1  # measured 0.035 (the free weights are smoothed, the Gaussians off the skin)

    with torch.no_grad():
        q = {k: torch.as_tensor(v) for k, v in p.items()}
        want = body(betas=torch.as_tensor(betas)[None], **q).vertices[0].numpy()
    W = body.lbs_weights.numpy()
    torso = [SMPLX_JOINT_NAMES.index(n) for n in ("pelvis", "spine1", "spine2", "spine3", "neck", "head", "jaw",
                                                 "left_eye", "right_eye")]
    core = W[:, torso].sum(1) > 0.999
    err = np.abs(b.body_vertices[0] - want).max(1)
    hands = np.zeros(len(W), bool)
    hands[np.concatenate([body.parts.vertex_ids[n] for n in ("left_hand", "right_hand")])] = True
    moved = np.abs(want - np.asarray(a.body_vertices[0])).max(1)
    assert moved.max() > 0.1 and core.sum() > 1000
    assert err[core].max() < 5e-4  # measured 8e-5
    # Off the torso, exact where a vertex's joints share a bind rotation; blend zones of turned and
    # unturned joints (collar/shoulder) are off by up to ~1 cm for a 27 cm reshape (the hands carry
    # the learnt hand betas, which the plain body model does not).
    assert np.quantile(err[~hands], 0.99) < 1e-2 and err[~hands].max() < 3e-2


def test_nrdeform_blocks_and_field_parts_change_no_number(exported, tmp_path, monkeypatch):
    """A trained avatar's field runs in parts, one per core, and its NRDeform over blocks of Gaussians
    inside the free Gaussians' blocks (a one-frame pose shares those out between the cores): the
    numbers of one call over each free block, for uneven parts and blocks; and free blocks of other
    sizes (other joints per block) give the same numbers to float32 rounding."""
    import dwg.runtime.avatar as avatar_module
    from dwg.runtime import Avatar
    from dwg.usd import write_avatar

    model, asset = exported
    path = tmp_path / "blocks.usdz"
    write_avatar(asset, path)
    N = model.num_free
    monkeypatch.setattr(avatar_module, "_DEFORM_ROWS", 10 * N)  # one NRDeform call per free block
    one_block = Avatar.load(path, threads=1)
    monkeypatch.setattr(avatar_module, "_FREE_BLOCK", N // 3)  # three free blocks, one per worker
    whole = Avatar.load(path, threads=1)
    assert len(one_block._free_blocks) == 1 and len(whole._free_blocks) == 3
    two = {k: np.concatenate([a, b]) for (k, a), b in zip(_poses(3)[1].items(), _poses(3)[2].values())}
    for p in (_poses(2)[1], two):
        a, b = one_block.pose(p), whole.pose(p)
        for name in ("means", "quats", "scales"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=2e-6, err_msg=name)
    poses = [_poses(2)[1], {k: np.repeat(v, 2, 0) for k, v in _poses(2)[1].items()}]  # 1 frame, 2 frames
    want = [whole.pose(p) for p in poses]
    block = N // 12 + 3
    monkeypatch.setattr(avatar_module, "_DEFORM_ROWS", block)
    monkeypatch.setattr(avatar_module, "_DEFORM_MIN_BLOCK", 1)
    monkeypatch.setattr(avatar_module, "_FIELD_PART", N // 5)
    cut = Avatar.load(path, threads=3)
    assert N > 3 * (N // 5) > 0 and N // block >= 9  # three parts, and NRDeform blocks in each free block
    np.testing.assert_array_equal(whole.deform_features, cut.deform_features)
    for p, a in zip(poses, want):
        b = cut.pose(p)
        assert float(np.abs(a.means[0, :N] - asset.free.positions).max()) > 1e-4  # NRDeform and skinning moved them
        for name in ("means", "quats", "scales"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_offsets_kernel_is_numpys_formula():
    """The runtime's one-pass offsets kernel against the formula in numpy (float64): positions add,
    rotations add and normalise, scales add and clamp at zero, written at the block's rows only."""
    from dwg.runtime._deform_kernels import apply_offsets

    rng = np.random.default_rng(4)
    F, n, b, first, row = 3, 50, 20, 17, 5
    pos, scale = rng.normal(size=(n, 3)).astype(np.float32), rng.uniform(0, 0.01, (n, 3)).astype(np.float32)
    quat = rng.normal(size=(n, 4)).astype(np.float32)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    dpos, dquat = rng.normal(size=(F, b, 3)).astype(np.float32), 0.3 * rng.normal(size=(F, b, 4)).astype(np.float32)
    dscale = rng.uniform(-0.01, 0.01, (F, b, 3)).astype(np.float32)  # some scales go negative: clamped
    out_pos, out_quat = np.full((F, n, 3), 7.0, np.float32), np.full((F, n, 4), 7.0, np.float32)
    out_scale = np.full((F, row + n, 3), 7.0, np.float32)
    apply_offsets(pos, quat, scale, dpos, dscale, dquat, first, out_pos, out_quat, out_scale, row)
    g = slice(first, first + b)
    q = quat[g].astype(np.float64) + dquat
    np.testing.assert_allclose(out_pos[:, g], pos[g] + dpos.astype(np.float64), rtol=0, atol=1e-6)
    np.testing.assert_allclose(out_quat[:, g], q / np.linalg.norm(q, axis=-1, keepdims=True), rtol=0, atol=1e-6)
    want = np.maximum(scale[g].astype(np.float64) + dscale, 0)
    assert (want == 0).any() and (want > 0).any()
    np.testing.assert_allclose(out_scale[:, row + first:row + first + b], want, rtol=0, atol=1e-8)
    for out, rows in ((out_pos, g), (out_quat, g), (out_scale, slice(row + first, row + first + b))):
        rest = np.ones(out.shape[1], bool)
        rest[rows] = False
        assert (out[:, rest] == 7.0).all()  # nothing outside the block's rows

"""Stage I loop: template pretraining, local geometry loss, resume, NaN handling, configs, CLI smoke."""
import json

import numpy as np
import pytest
import torch
import trimesh

from dwg.train.body import load_body_model
from dwg.train.poses import a_pose

from dwg.runtime.cameras import spherical_camera
from dwg.train.cameras import view_prompt
from dwg.train.config import ConfigError, apply_overrides, build_stage1_config, parse_set, to_dict
from dwg.train.nerf.field import NGPField
from dwg.train.nerf.geometry import PartSurfaceSampler, local_geometry_loss
from dwg.train.stage1 import Stage1Trainer, TrainingDiverged
from dwg.train.template_mesh import Template


@pytest.fixture(scope="module")
def template():
    """The built-in free body in the canonical A-pose, as Stage I trains against it by default."""
    from dwg.train.config import Stage1Config
    from dwg.train.stage1 import load_template

    return load_template(Stage1Config())


@pytest.fixture(scope="module")
def standin(tmp_path_factory):
    from dwg.train.guidance.loading import load_guidance_models
    from dwg.train.guidance.standin import build_standin

    sd, cn = build_standin(tmp_path_factory.mktemp("standin"))
    return load_guidance_models(str(sd), str(cn))


def tiny_cfg(**over):
    base = {"prompt": "a knight", "pretrain.steps": 3, "sds_steps": 3, "pretrain.resolution": 16,
            "resolution_schedule": [[0, 16]], "march.max_steps": 64, "march.grid_resolution": 16,
            "march.warmup_steps": 2, "march.update_every": 2, "checkpoint_every": 2, "snapshot_every": 3,
            "geometry.num_points": 64, "geometry.pool_size": 500, "guidance.resolution": 32}
    base.update(over)
    return build_stage1_config("smoke", overrides=base)


def _iou(trainer, cam):
    mask, _ = trainer.template.render_mask_depth(cam)
    with torch.no_grad():
        op = trainer.render(cam, jitter=False)["opacity"].numpy()
    a, b = op > 0.5, mask > 0.5
    return (a & b).sum() / (a | b).sum()


def test_template_pretraining_reaches_silhouette_iou(template, tmp_path):
    """Pretraining on the free body reaches silhouette IoU >= 0.9 at 64x64 from four unseen views.

    Test override: the learning rates are raised from the paper's 1e-2 (grid) / 1e-3 (MLP) to 5e-2 / 1e-2,
    so ~100 CPU steps at 48x48 stand in for the paper's ~5000; the paper preset keeps the paper's numbers.
    """
    cfg = tiny_cfg(**{"pretrain.steps": PRETRAIN_STEPS, "sds_steps": 0, "pretrain.resolution": 64,
                      "march.max_steps": 128, "march.grid_resolution": 32, "march.warmup_steps": 4,
                      "march.update_every": 8, "snapshot_every": 0, "checkpoint_every": 0,
                      "optim.lr_grid": 5e-2, "optim.lr_mlp": 1e-2})
    assert build_stage1_config("paper").optim.lr_grid == 1e-2 and build_stage1_config("paper").optim.lr_mlp == 1e-3
    tr = Stage1Trainer(cfg, tmp_path, template=template, progress=False)
    # Whole-body views (the pelvis-centred body spans y -0.9 .. 0.8) at azimuths the IoU is measured from.
    cams = [spherical_camera(2.4, az, 90.0, 50.0, (0.0, -0.05, 0.0), 64, 64) for az in (0, 70, 160, 250)]
    before = [_iou(tr, c) for c in cams]
    tr.run()
    ious = [_iou(tr, c) for c in cams]
    assert max(before) < 0.1 and min(ious) >= 0.9, (before, ious)


PRETRAIN_STEPS = 100


def test_trainer_defaults_to_the_free_body_in_the_a_pose(tmp_path):
    """Without a template the loop poses the built-in body in the A-pose, with its part meshes and landmarks."""
    from dwg.train.cameras import landmarks_from_body18

    model = load_body_model()
    tr = Stage1Trainer(tiny_cfg(), tmp_path, progress=False)
    with torch.no_grad():
        pelvis = model(body_pose=torch.as_tensor(a_pose(), dtype=torch.float32)[None]).joints[0, 0]
        out = model(body_pose=torch.as_tensor(a_pose(), dtype=torch.float32)[None], transl=-pelvis[None])
    assert torch.allclose(out.joints[0, 0], torch.zeros(3), atol=1e-6)  # canonical space: pelvis at the origin
    np.testing.assert_allclose(tr.template.vertices, out.vertices[0].numpy(), atol=1e-6)
    np.testing.assert_allclose(tr.template.keypoints["body"], out.keypoints["body"][0].numpy(), atol=1e-6)
    for part in ("left_hand", "right_hand", "face"):
        assert np.array_equal(tr.template.part_faces[part], model.parts.face_ids[part])
    want = landmarks_from_body18(out.keypoints["body"][0].numpy())
    assert tr.landmarks["ankle_y"] == pytest.approx(want["ankle_y"], abs=1e-6)
    np.testing.assert_allclose(tr.landmarks["ears_mid"], want["ears_mid"], atol=1e-6)
    # The A-pose lowers the arms: the hands end well below the shoulders (T-pose: level with them).
    assert tr.template.keypoints["body"][4, 1] < tr.template.keypoints["body"][2, 1] - 0.3


def test_local_geometry_loss_pulls_density_to_the_part_surface():
    sphere = trimesh.creation.icosphere(4, 0.1)  # fine enough that facets sit < 0.5 mm inside the sphere
    sampler = PartSurfaceSampler(sphere.vertices, sphere.faces, {"face": np.arange(len(sphere.faces))},
                                 parts=("face",), pool_size=2000)
    d = np.linalg.norm(sampler.negatives, axis=1)
    assert (np.abs(d - 0.1) > 0.004).all() and (np.abs(d - 0.1) < 0.026).all()
    torch.manual_seed(0)
    field = NGPField(num_levels=6, log2_table_size=12, base_resolution=8, finest_resolution=256, bound=2.0,
                     hidden_dim=32)
    opt = torch.optim.Adam(field.param_groups(5e-2, 1e-2), betas=(0.9, 0.99), eps=1e-15)
    rng = np.random.default_rng(0)
    pos_eval, neg_eval = (torch.tensor(a, dtype=torch.float32) for a in sampler.sample(np.random.default_rng(9), 500))

    def gap():
        with torch.no_grad():
            return float(field(pos_eval)[0].mean()), float(field(neg_eval)[0].mean())

    p0, n0 = gap()
    for _ in range(120):
        pos, neg = (torch.tensor(a, dtype=torch.float32) for a in sampler.sample(rng, 256))
        loss = local_geometry_loss(lambda x: field(x)[0], pos, neg, -15.0, 15.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    p1, n1 = gap()
    # Positives rise towards tau_max, negatives sink towards tau_min: a gap opens at the surface.
    assert p1 > p0 + 5 and n1 < n0 and p1 - n1 > 15, (p0, n0, p1, n1)


def _losses(out):
    return {r["step"]: r["loss"] for r in map(json.loads, (out / "log.jsonl").read_text().splitlines())}


def test_resume_reproduces_the_next_step(template, standin, tmp_path):
    cfg = tiny_cfg()
    full = tmp_path / "full"
    Stage1Trainer(cfg, full, template=template, guidance_models=standin, progress=False).run()
    part = tmp_path / "part"
    Stage1Trainer(cfg, part, template=template, guidance_models=standin, progress=False).run(stop_at=4)
    assert sorted(_losses(part)) == [0, 1, 2, 3]
    # A run killed after its checkpoint logged steps that the resumed run does again: they must not repeat.
    with open(part / "log.jsonl", "a") as log:
        log.write(json.dumps({"step": 4, "loss": -1.0}) + "\n")
    Stage1Trainer(cfg, part, template=template, guidance_models=standin, progress=False).run(resume=True)
    steps = [json.loads(r)["step"] for r in (part / "log.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) == list(range(6))
    a, b = _losses(full), _losses(part)
    assert len(a) == 6 and b[4] == a[4] and b[5] == a[5]  # step 4 is SDS (3 pretrain steps)
    assert (full / "field.pt").exists() and (full / "config.yaml").exists()
    assert any((full / "snapshots").glob("*.png"))


def test_field_file_round_trip_and_bad_files(template, tmp_path):
    """load_field reads back the trained field (same outputs), from the run dir or the file; bad files fail clearly."""
    from dwg.train.nerf import FieldFileError, load_field, load_occupancy

    cfg = tiny_cfg(**{"sds_steps": 0, "pretrain.steps": 4})
    tr = Stage1Trainer(cfg, tmp_path / "run", template=template, progress=False)
    tr.run()
    x = torch.rand(500, 3, generator=torch.Generator().manual_seed(3)) * 4 - 2
    with torch.no_grad():
        want = tr.field(x)
        for src in (tmp_path / "run", tmp_path / "run" / "field.pt"):
            field = load_field(src)
            assert not field.training and field.encoding.num_levels == cfg.nerf.num_levels
            got = field(x)
            assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    occ = load_occupancy(tmp_path / "run")
    assert torch.equal(occ.occupied, tr.grid.occupied) and occ.resolution == cfg.march.grid_resolution
    (tmp_path / "empty").mkdir()
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    (tmp_path / "text.pt").write_text("not a torch file")
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    torch.save({"format": "x", "evil": Evil()}, tmp_path / "evil.pt")
    for bad, msg in [(tmp_path / "empty", "no field.pt"), (tmp_path / "nope.pt", "no such file"),
                     (tmp_path / "foreign.pt", "not a Stage I field file"),
                     (tmp_path / "text.pt", "Stage I field file: "),
                     (tmp_path / "evil.pt", "Stage I field file: it needs code to load")]:
        with pytest.raises(FieldFileError, match=msg) as info:
            load_field(bad)
        assert str(bad) in str(info.value) and "\n" not in str(info.value)
    assert not marker.exists()  # the crafted file never ran


def test_sds_prompts_follow_the_camera(template, standin, tmp_path):
    cfg = tiny_cfg(**{"pretrain.steps": 0, "sds_steps": 6, "geometry.enabled": False})
    tr = Stage1Trainer(cfg, tmp_path, template=template, guidance_models=standin, progress=False)
    recs = [tr.train_step() for _ in range(6)]
    for r in recs:
        assert r["prompt"] == view_prompt("a knight", r["azimuth"], r["elevation"])
    # The last step's skeleton: the template's keypoints seen from the render's camera, occlusion-culled.
    from dwg.train.occlusion import OcclusionCuller
    from dwg.train.openpose import skeleton_image
    from dwg.train.stage1 import scaled_camera

    cam = scaled_camera(tr._last["_cam"], cfg.guidance.resolution)
    want = skeleton_image(template.keypoints, template.vertices, template.faces, cam, cull=True,
                          culler=OcclusionCuller(template.vertices, template.faces))
    assert np.array_equal(tr._last["_skel"], want) and want.any()
    cam_front = {"azimuth": 10.0, "elevation": 90.0}
    cam_back = {"azimuth": 180.0, "elevation": 90.0}
    assert view_prompt("p", **{"azimuth_deg": cam_front["azimuth"], "elevation_deg": 90}).startswith("front")
    assert view_prompt("p", cam_back["azimuth"], cam_back["elevation"]).startswith("back")


def test_nan_loss_is_skipped_then_stops(template, tmp_path):
    cfg = tiny_cfg(**{"max_consecutive_bad_steps": 3, "march.warmup_steps": 100})
    tr = Stage1Trainer(cfg, tmp_path, template=template, progress=False)
    before = [p.detach().clone() for p in tr.field.parameters()]
    real = tr.pretrain_loss
    tr.pretrain_loss = lambda cam: (real(cam)[0] * float("nan"), {})
    rec = tr.train_step()
    assert rec["skipped"] and tr.bad_steps == 1
    assert all(torch.equal(a, b) for a, b in zip(before, tr.field.parameters()))
    tr.train_step()
    with pytest.raises(TrainingDiverged, match="3 consecutive"):
        tr.train_step()


def test_config_yaml_overrides_and_errors(tmp_path):
    y = tmp_path / "c.yaml"
    y.write_text("nerf:\n  num_levels: 4\nguidance:\n  t_range: [0.1, 0.9]\n")
    cfg = build_stage1_config("paper", y, parse_set(["sds_steps=7", "optim.betas=[0.8, 0.9]"]))
    assert cfg.nerf.num_levels == 4 and cfg.guidance.t_range == (0.1, 0.9) and cfg.sds_steps == 7
    assert cfg.optim.betas == (0.8, 0.9) and cfg.nerf.log2_table_size == 19 and cfg.march.grid_resolution == 128
    assert cfg.resolution_at(0) == 64 and cfg.resolution_at(5000) == 128 and cfg.resolution_at(12000) == 512
    with pytest.raises(ConfigError, match="nerf.num_levelz"):
        apply_overrides(cfg, {"nerf.num_levelz": 3})
    with pytest.raises(ConfigError, match="sds_steps"):
        apply_overrides(cfg, {"sds_steps": "many"})


def test_cli_smoke_run(tmp_path, capsys):
    """The CLI end to end on the smoke preset: its default body (the free body), the stand-in guidance."""
    from dwg.train.cli import main

    out = tmp_path / "run"
    args = ["--prompt", "a dancer", "--out", str(out), "--stage", "1", "--preset", "smoke", "--no-progress",
            "--set", "pretrain.steps=3", "--set", "sds_steps=3", "--set", "guidance.standin_dir=" + str(tmp_path / "si")]
    assert main(args) == 0
    assert len(_losses(out)) == 6
    assert main(["--out", str(out), "--stage", "1", "--resume", "--no-progress"]) == 0  # already finished
    assert main(["--out", str(out), "--prompt", "x", "--set", "nerf.bogus=1"]) == 2
    assert "nerf.bogus" in capsys.readouterr().err


def test_local_geometry_parts_are_hands_unless_expressions_are_trained(tmp_path):
    """L_geo on the hands by default (the authors' setting); hands and face when dwg-train --stage all
    goes on to train expressions (the paper preset does; the smoke preset and stage2.expressions=false
    do not); a parts list the user sets is kept."""
    from dwg.train.cli import _stage1_config, build_parser, geometry_overrides
    from dwg.train.config import parse_set

    hands, both = ("left_hand", "right_hand"), ("left_hand", "right_hand", "face")

    def parts(*argv):
        args = build_parser().parse_args(["--prompt", "p", "--out", str(tmp_path / "r"), *argv])
        over = parse_set(args.set)
        over1 = {k: v for k, v in over.items() if not k.startswith("stage2.")}
        over2 = {k[len("stage2."):]: v for k, v in over.items() if k.startswith("stage2.")}
        return _stage1_config(args, tmp_path / "r", geometry_overrides(args, tmp_path / "r", over1, over2)).geometry.parts

    assert build_stage1_config("paper").geometry.parts == hands
    assert parts("--stage", "1") == hands
    assert parts("--stage", "all") == both
    assert parts("--stage", "all", "--set", "stage2.expressions=false") == hands
    assert parts("--stage", "all", "--preset", "smoke") == hands
    assert parts("--stage", "all", "--preset", "smoke", "--set", "stage2.expressions=true") == both
    assert parts("--stage", "all", "--set", "geometry.parts=[left_hand]") == ("left_hand",)


def test_loop_settings_are_one_section_with_flat_keys_kept(tmp_path):
    """Both stages hold the run loop's settings as one LoopConfig (``loop``); the documented flat keys
    (--set log_every=..., stage2.checkpoint_every=...) and older flat config.yaml files still set it."""
    from dwg.train.run import LoopConfig
    from dwg.train.stage2 import build_stage2_config

    flat = build_stage1_config("paper", overrides=parse_set(["log_every=3", "checkpoint_every=7"]))
    nested = build_stage1_config("paper", overrides=parse_set(["loop.log_every=3", "loop.checkpoint_every=7"]))
    assert flat.loop == nested.loop == LoopConfig(checkpoint_every=7, log_every=3)
    old = tmp_path / "old.yaml"
    old.write_text("prompt: x\nsnapshot_every: 11\nmax_consecutive_bad_steps: 4\n")
    assert build_stage1_config("paper", old).loop == LoopConfig(snapshot_every=11, max_consecutive_bad_steps=4)
    assert to_dict(flat)["loop"]["log_every"] == 3 and "log_every" not in to_dict(flat)
    s2 = build_stage2_config("smoke", overrides={"checkpoint_every": 2})
    assert isinstance(s2.loop, LoopConfig) and s2.loop.checkpoint_every == 2 and s2.loop.log_every == 1
    with pytest.raises(ConfigError, match="log_every"):
        build_stage1_config("paper", overrides={"log_every": 0})

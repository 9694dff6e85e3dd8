"""Stage I: canonical avatar learning (paper 3.4.1).

Steps 0 .. pretrain.steps - 1 fit the NeRF to the posed template (opacity vs mask, depth vs depth);
the following sds_steps optimise SkelSDS (+ the local geometry loss) in the A-pose, at the render
resolution of ``resolution_schedule``. Every step draws one camera (dwg.train.cameras).

Run directory:
    config.yaml               the resolved config
    checkpoints/last.pt       field, occupancy grid, optimiser, RNG states, counters; every
                              loop.checkpoint_every steps and at the end (atomic rename)
    snapshots/step_XXXXXX.png render | opacity (| skeleton) at loop.snapshot_every
    log.jsonl                 one JSON object per logged step
    field.pt                  the final field + occupancy grid (dwg.train.nerf.load_field reads it)

Resuming restores everything the next step depends on, so step k of a resumed run reproduces step k
of an uninterrupted one. A step whose loss or gradients are not finite is skipped (no update) and
counted; ``loop.max_consecutive_bad_steps`` in a row stop the run with TrainingDiverged. The loop itself
(checkpoints, logs, snapshots, resume) is ``dwg.train.run.RunLoop``; this module is Stage I's system.
The template is the canonical one of ``dwg.train.canonical`` (A-pose, pelvis at the origin).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dwg.runtime.cameras import Camera
from dwg.train.cameras import landmarks_from_body18, sample_camera, view_prompt
from dwg.train.canonical import body_record, canonical_placement
from dwg.train.config import Stage1Config, save_yaml, to_dict
from dwg.train.guidance.sds import build_sds, sds_background
from dwg.train.nerf.field import NGPField
from dwg.train.nerf.geometry import PartSurfaceSampler, local_geometry_loss
from dwg.train.nerf.renderer import OccupancyGrid, render_camera
from dwg.train.checkpoint import numpy_rng_state, set_numpy_rng_state
from dwg.train.run import LoopConfig, RunLoop, TrainingDiverged  # noqa: F401
from dwg.train.run import write_png as _write_png  # noqa: F401 (the snapshot writer's old home)
from dwg.train.template_mesh import Template


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def field_kwargs(cfg: Stage1Config) -> dict:
    n = cfg.nerf
    return dict(num_levels=n.num_levels, features_per_level=n.features_per_level,
                log2_table_size=n.log2_table_size, base_resolution=n.base_resolution,
                finest_resolution=n.finest_per_bound * n.bound, bound=n.bound, init_scale=n.init_scale,
                hidden_dim=n.hidden_dim, num_hidden_layers=n.num_hidden_layers, grid_backend=n.grid_backend,
                density_bias_init=n.density_bias_init)


def load_template(cfg: Stage1Config, model=None) -> Template:
    """The canonical template: the configured body in the A-pose, pelvis at the origin; ``.body`` is
    the record field.pt keeps of it (dwg.train.canonical)."""
    from dwg.train.body import load_body_model

    model = model if model is not None else load_body_model(cfg.body_model or None)
    pose, transl = canonical_placement(model)
    template = Template.from_body_model(model, pose, transl)
    template.body = body_record(model, pose, transl)
    return template


def scaled_camera(cam: Camera, size: int) -> Camera:
    """The same view at size x size pixels (K scaled; square images only)."""
    s = size / cam.width
    K = cam.K.copy()
    K[:2] *= s
    return Camera(cam.viewmat, K, size, size)


class Stage1Trainer:
    """Stage I as a run-loop system (``dwg.train.run``); ``run()`` trains to the end (or ``stop_at``).

    template: the canonical template (default ``load_template(cfg)``); one without a ``body`` record
    (a test's own mesh) leaves field.pt's body record empty."""

    name = "stage 1"

    def __init__(self, cfg: Stage1Config, out_dir, template: Template | None = None, guidance_models=None,
                 progress: bool = True):
        self.cfg = cfg.validate()
        self.out = Path(out_dir)
        self.device = resolve_device(cfg.device)
        self.template = template if template is not None else load_template(cfg)
        self.landmarks = landmarks_from_body18(self.template.keypoints["body"])
        torch.manual_seed(cfg.seed)
        self.field = NGPField(**field_kwargs(cfg)).to(self.device)
        self.grid = OccupancyGrid(cfg.march.grid_resolution, cfg.nerf.bound).to(self.device)
        o = cfg.optim
        self.optim = torch.optim.Adam(self.field.param_groups(o.lr_grid, o.lr_mlp), betas=tuple(o.betas), eps=o.eps)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self._guidance_models = guidance_models
        self._sds = None
        self._culler = None
        self._geo = None
        self.loop = RunLoop(self, self.out, to_dict(cfg), cfg.loop, progress, save_config=lambda out: save_yaml(cfg, out / "config.yaml"))

    # ---- the loop's counters and entry points --------------------------------------------------
    step = property(lambda self: self.loop.step)
    bad_steps = property(lambda self: self.loop.bad_steps)
    checkpoint_path = property(lambda self: self.loop.checkpoint_path)
    _last = property(lambda self: self.loop.last)

    @property
    def total_steps(self) -> int:
        return self.cfg.total_steps

    def train_step(self) -> dict:
        return self.loop.train_step()

    def run(self, resume: bool = False, stop_at: int | None = None) -> dict:
        return self.loop.run(resume, stop_at)

    # ---- lazily built pieces (only the SDS phase needs them) ----------------------------------
    @property
    def sds(self):
        if self._sds is None:
            self._sds = build_sds(self.cfg.guidance, self.device, self._guidance_models, self.out / "standin")
        return self._sds

    @property
    def culler(self):
        if self._culler is None:
            from dwg.train.occlusion import OcclusionCuller

            self._culler = OcclusionCuller(self.template.vertices, self.template.faces)
        return self._culler

    @property
    def geometry(self):
        if self._geo is None:
            g = self.cfg.geometry
            self._geo = PartSurfaceSampler(self.template.vertices, self.template.faces, self.template.part_faces,
                                           g.parts, g.normal_offset, g.min_distance, g.wrist_radius, g.pool_size,
                                           seed=self.cfg.seed)
        return self._geo

    # ---- the system's state (tensors and plain values only: checkpoints load with weights_only) ----
    def parameters(self):
        return self.field.parameters()

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "grid": self.grid.state_dict(), "optim": self.optim.state_dict(),
                "gen": self.gen.get_state(), "rng": numpy_rng_state(self.rng)}

    def load_state_dict(self, d: dict) -> None:
        self.field.load_state_dict(d["field"])
        self.grid.load_state_dict(d["grid"])
        self.optim.load_state_dict(d["optim"])
        self.gen.set_state(d["gen"].cpu())
        set_numpy_rng_state(self.rng, d["rng"])

    def save_checkpoint(self) -> None:
        self.loop.save_checkpoint()

    def load_checkpoint(self, path=None) -> None:
        self.loop.load_checkpoint(path)

    def save_field(self) -> Path:
        from dwg.train.nerf.io import save_field

        return save_field(self.out / "field.pt", self.field, field_kwargs(self.cfg), self.grid, to_dict(self.cfg),
                          self.step, body=getattr(self.template, "body", None) or {})

    def finish(self, out) -> None:
        self.save_field()

    # ---- one step ------------------------------------------------------------------------------
    def render(self, cam: Camera, background=None, jitter=True) -> dict:
        m = self.cfg.march
        return render_camera(self.field.query, cam, self.device, bound=self.cfg.nerf.bound, near=m.near,
                             max_steps=m.max_steps, occupancy=self.grid, jitter=jitter, generator=self.gen,
                             background=background, max_samples_per_chunk=m.max_samples_per_chunk)

    def pretrain_loss(self, cam: Camera) -> tuple[torch.Tensor, dict]:
        mask, depth = self.template.render_mask_depth(cam)
        mask = torch.from_numpy(mask).to(self.device)
        depth = torch.from_numpy(depth).to(self.device)
        out = self.render(cam)
        p = self.cfg.pretrain
        l_mask = F.mse_loss(out["opacity"], mask)
        l_depth = F.mse_loss(out["depth"], depth)
        loss = p.mask_weight * l_mask + p.depth_weight * l_depth
        return loss, {"mask": float(l_mask.detach()), "depth": float(l_depth.detach()), "samples": out["samples"], "_out": out}

    def sds_loss(self, cam: Camera, info: dict) -> tuple[torch.Tensor, dict]:
        from dwg.train.openpose import skeleton_image

        g = self.cfg.guidance
        out = self.render(cam, background=sds_background(self.cfg.background, self.gen, self.device))
        image = out["rgb"].permute(2, 0, 1)[None].clamp(0, 1)
        skel = skeleton_image(self.template.keypoints, self.template.vertices, self.template.faces,
                              scaled_camera(cam, g.resolution), cull=g.cull, culler=self.culler if g.cull else None)
        prompt = view_prompt(self.cfg.prompt, info["azimuth"], info["elevation"])
        res = self.sds(image, skel, prompt, generator=self.gen)
        loss = res["loss"]
        stats = {"sds": float(res["loss"].detach()), "grad_norm": res["grad_norm"], "t": int(res["t"][0]),
                 "prompt": prompt, "azimuth": info["azimuth"], "elevation": info["elevation"],
                 "samples": out["samples"], "_out": out, "_skel": skel}
        geo = self.cfg.geometry
        if geo.enabled and geo.weight > 0:
            pos, neg = self.geometry.sample(self.rng, geo.num_points)
            pos = torch.as_tensor(pos, dtype=torch.float32, device=self.device)
            neg = torch.as_tensor(neg, dtype=torch.float32, device=self.device)
            l_geo = local_geometry_loss(lambda x: self.field(x)[0], pos, neg, geo.tau_min, geo.tau_max)
            loss = loss + geo.weight * l_geo
            stats["geo"] = float(l_geo.detach())
        return loss, stats

    def before_step(self, step: int) -> None:
        """Occupancy grid refresh (Instant-NGP's schedule)."""
        m = self.cfg.march
        if step >= m.warmup_steps and (step - m.warmup_steps) % m.update_every == 0:
            self.field.eval()
            frac = 1.0 if int(self.grid.updates) < m.full_updates else m.update_fraction
            self.grid.update(lambda x: self.field.query(x)[0], m.decay, m.density_threshold, self.gen, fraction=frac)
            self.field.train()

    def losses(self, step: int) -> dict:
        """Step ``step``'s loss and logged values: template pretraining, then SDS (+ local geometry)."""
        cfg = self.cfg
        pretrain = step < cfg.pretrain.steps
        res = cfg.pretrain.resolution if pretrain else cfg.resolution_at(step - cfg.pretrain.steps)
        cam, info = sample_camera(self.rng, cfg.camera, self.landmarks, res, res)
        loss, stats = self.pretrain_loss(cam) if pretrain else self.sds_loss(cam, info)
        return {"loss": loss, "phase": "pretrain" if pretrain else "sds", "res": res,
                "occupancy": self.grid.occupancy_fraction(), **stats, "_cam": cam}

    def snapshot(self, record: dict, last: dict):
        """render | opacity (| skeleton) of the last step, (H, W', 3) uint8."""
        out = last["_out"]
        rgb = (out["rgb"].detach().clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        op = (out["opacity"].detach().clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        tiles = [rgb, np.repeat(op[..., None], 3, axis=2)]
        if "_skel" in last:
            import cv2

            tiles.append(cv2.resize(last["_skel"], (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA))
        return np.concatenate(tiles, axis=1)


def train_stage1(cfg: Stage1Config, out_dir, resume: bool = False, template: Template | None = None,
                 guidance_models=None, progress: bool = True, stop_at: int | None = None) -> dict:
    return Stage1Trainer(cfg, out_dir, template, guidance_models, progress).run(resume, stop_at)

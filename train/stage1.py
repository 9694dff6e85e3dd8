"""Stage I: canonical avatar learning (paper 3.4.1).

Steps 0 .. pretrain.steps - 1 fit the NeRF to the posed template (opacity vs mask, depth vs depth);
the following sds_steps optimise SkelSDS (+ the local geometry loss) in the A-pose, at the render
resolution of ``resolution_schedule``. Every step draws one camera (dwg.train.cameras).

Run directory:
    config.yaml               the resolved config
    checkpoints/last.pt       field, occupancy grid, optimiser, RNG states, counters; every
                              checkpoint_every steps and at the end (atomic rename)
    snapshots/step_XXXXXX.png render | opacity (| skeleton) at snapshot_every
    log.jsonl                 one JSON object per logged step
    field.pt                  the final field + occupancy grid (dwg.train.nerf.load_field reads it)

Resuming restores everything the next step depends on, so step k of a resumed run reproduces step k
of an uninterrupted one. A step whose loss or gradients are not finite is skipped (no update) and
counted; ``max_consecutive_bad_steps`` in a row stop the run with TrainingDiverged.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from dwg.runtime.cameras import Camera
from dwg.train.cameras import landmarks_from_body18, sample_camera, view_prompt
from dwg.train.checkpoint import CheckpointError, numpy_rng_state, safe_torch_load, set_numpy_rng_state
from dwg.train.config import Stage1Config, save_yaml, to_dict
from dwg.train.nerf.field import NGPField
from dwg.train.nerf.geometry import PartSurfaceSampler, local_geometry_loss
from dwg.train.nerf.renderer import OccupancyGrid, render_camera
from dwg.train.template_mesh import Template
from dwg.usd import DwgError, atomic_output


class TrainingDiverged(RuntimeError):
    """Too many consecutive steps produced a NaN/inf loss or gradient."""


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


def load_template(cfg: Stage1Config) -> Template:
    from dwg.train.body import load_body_model

    model = load_body_model(cfg.body_model or None)
    return Template.from_body_model(model)


def scaled_camera(cam: Camera, size: int) -> Camera:
    """The same view at size x size pixels (K scaled; square images only)."""
    s = size / cam.width
    K = cam.K.copy()
    K[:2] *= s
    return Camera(cam.viewmat, K, size, size)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    import cv2

    with atomic_output(path, field="snapshot", suffix=".png") as tmp:
        if not cv2.imwrite(tmp, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise DwgError.at(path, "snapshot", "OpenCV could not write the PNG", "check free space and permissions")


class Stage1Trainer:
    """Holds the state of one Stage I run; ``run()`` trains to the end (or ``stop_at``)."""

    def __init__(self, cfg: Stage1Config, out_dir, template: Template | None = None, guidance_models=None,
                 progress: bool = True):
        self.cfg = cfg.validate()
        self.out = Path(out_dir)
        self.device = resolve_device(cfg.device)
        self.progress = progress
        self.template = template if template is not None else load_template(cfg)
        self.landmarks = landmarks_from_body18(self.template.keypoints["body"])
        torch.manual_seed(cfg.seed)
        self.field = NGPField(**field_kwargs(cfg)).to(self.device)
        self.grid = OccupancyGrid(cfg.march.grid_resolution, cfg.nerf.bound).to(self.device)
        o = cfg.optim
        self.optim = torch.optim.Adam(self.field.param_groups(o.lr_grid, o.lr_mlp), betas=tuple(o.betas), eps=o.eps)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.step = 0
        self.bad_steps = 0
        self.consecutive_bad = 0
        self._guidance_models = guidance_models
        self._sds = None
        self._culler = None
        self._geo = None

    # ---- lazily built pieces (only the SDS phase needs them) ----------------------------------
    @property
    def sds(self):
        if self._sds is None:
            from dwg.train.guidance.loading import load_guidance_models
            from dwg.train.guidance.sds import DEFAULT_NEGATIVE_PROMPT, SkelSDS

            g = self.cfg.guidance
            models = self._guidance_models
            if models is None:
                sd, cn = g.sd_model, g.controlnet_model
                if g.standin:
                    from dwg.train.guidance.standin import ensure_standin

                    sd, cn = ensure_standin(Path(g.standin_dir) if g.standin_dir else self.out / "standin")
                dtype = torch.float16 if (self.device.type == "cuda" and g.fp16) else torch.float32
                models = load_guidance_models(str(sd), str(cn), self.device, dtype, g.local_files_only)
            self._sds = SkelSDS(models, g.guidance_scale, g.conditioning_scale, tuple(g.t_range), g.resolution,
                                g.weight, g.negative_prompt or DEFAULT_NEGATIVE_PROMPT)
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

    # ---- checkpoints ---------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.out / "checkpoints" / "last.pt"

    def state_dict(self) -> dict:
        return {
            "step": self.step, "bad_steps": self.bad_steps, "consecutive_bad": self.consecutive_bad,
            "field": self.field.state_dict(), "grid": self.grid.state_dict(), "optim": self.optim.state_dict(),
            "gen": self.gen.get_state(), "rng": numpy_rng_state(self.rng),
            "torch_rng": torch.random.get_rng_state(),
            "config": to_dict(self.cfg),
        }

    def save_checkpoint(self) -> None:
        self.checkpoint_path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(self.checkpoint_path, field="checkpoint", suffix=".tmp") as tmp:
            torch.save(self.state_dict(), tmp)

    def load_checkpoint(self, path=None) -> None:
        """Restore a :meth:`state_dict` saved by :meth:`save_checkpoint` (weights-only load; a damaged,
        foreign or mismatched checkpoint is one CheckpointError; the trainer is then unusable)."""
        path = path or self.checkpoint_path
        fix = "pass the checkpoints/last.pt this dwg-train wrote for the same config, or drop --resume"
        ck = safe_torch_load(path, map_location=self.device, fix=fix)
        keys = ("step", "bad_steps", "consecutive_bad", "field", "grid", "optim", "gen", "rng", "torch_rng")
        missing = [k for k in keys if not isinstance(ck, dict) or k not in ck]
        if missing:
            raise CheckpointError.at(path, ", ".join(missing[:3]), "missing from the checkpoint", fix)
        try:
            self.field.load_state_dict(ck["field"])
            self.grid.load_state_dict(ck["grid"])
            self.optim.load_state_dict(ck["optim"])
            self.gen.set_state(ck["gen"].cpu())
            set_numpy_rng_state(self.rng, ck["rng"])
            torch.random.set_rng_state(ck["torch_rng"].cpu())
            self.step, self.bad_steps, self.consecutive_bad = (int(ck["step"]), int(ck["bad_steps"]),
                                                               int(ck["consecutive_bad"]))
        except (RuntimeError, ValueError, KeyError, TypeError, AttributeError, IndexError) as e:
            raise CheckpointError.at(path, "state", f"does not fit this run ({type(e).__name__}: "
                                     f"{str(e).splitlines()[0][:120] if str(e) else ''})", fix) from None

    def save_field(self) -> Path:
        from dwg.train.nerf.io import save_field

        return save_field(self.out / "field.pt", self.field, field_kwargs(self.cfg), self.grid, to_dict(self.cfg),
                          self.step)

    # ---- one step ------------------------------------------------------------------------------
    def render(self, cam: Camera, background=None, jitter=True) -> dict:
        m = self.cfg.march
        return render_camera(self.field.query, cam, self.device, bound=self.cfg.nerf.bound, near=m.near,
                             max_steps=m.max_steps, occupancy=self.grid, jitter=jitter, generator=self.gen,
                             background=background, max_samples_per_chunk=m.max_samples_per_chunk)

    def _background(self):
        bg = self.cfg.background
        if bg == "white":
            return torch.ones(3, device=self.device)
        if bg == "black":
            return torch.zeros(3, device=self.device)
        return torch.rand(3, generator=self.gen, device=self.device)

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
        out = self.render(cam, background=self._background())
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

    def train_step(self) -> dict:
        """One optimisation step at self.step; returns the logged record."""
        cfg = self.cfg
        step = self.step
        m = cfg.march
        if step >= m.warmup_steps and (step - m.warmup_steps) % m.update_every == 0:
            self.field.eval()
            frac = 1.0 if int(self.grid.updates) < m.full_updates else m.update_fraction
            self.grid.update(lambda x: self.field.query(x)[0], m.decay, m.density_threshold, self.gen, fraction=frac)
            self.field.train()
        pretrain = step < cfg.pretrain.steps
        res = cfg.pretrain.resolution if pretrain else cfg.resolution_at(step - cfg.pretrain.steps)
        cam, info = sample_camera(self.rng, cfg.camera, self.landmarks, res, res)
        self.optim.zero_grad(set_to_none=True)
        loss, stats = self.pretrain_loss(cam) if pretrain else self.sds_loss(cam, info)
        stats["_cam"] = cam
        ok = bool(torch.isfinite(loss))
        if ok:
            loss.backward()
            ok = all(bool(torch.isfinite(p.grad).all()) for p in self.field.parameters() if p.grad is not None)
        if ok:
            self.optim.step()
            self.consecutive_bad = 0
        else:
            self.optim.zero_grad(set_to_none=True)
            self.bad_steps += 1
            self.consecutive_bad += 1
        record = {"step": step, "phase": "pretrain" if pretrain else "sds", "res": res, "loss": float(loss.detach()),
                  "skipped": not ok, "occupancy": self.grid.occupancy_fraction(),
                  **{k: v for k, v in stats.items() if not k.startswith("_")}}
        self._last = stats
        self.step += 1
        if self.consecutive_bad >= cfg.max_consecutive_bad_steps:
            self.save_checkpoint()
            raise TrainingDiverged(
                f"stage 1 stopped at step {step}: {self.consecutive_bad} consecutive steps had a NaN/inf loss "
                f"or gradient ({self.bad_steps} in all); lower the learning rates (optim.lr_grid, optim.lr_mlp) "
                f"or check the guidance models; the last good state is in {self.checkpoint_path}")
        return record

    def snapshot(self, record: dict) -> None:
        out = self._last["_out"]
        rgb = (out["rgb"].detach().clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        op = (out["opacity"].detach().clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        tiles = [rgb, np.repeat(op[..., None], 3, axis=2)]
        if "_skel" in self._last:
            import cv2

            tiles.append(cv2.resize(self._last["_skel"], (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA))
        d = self.out / "snapshots"
        d.mkdir(parents=True, exist_ok=True)
        _write_png(d / f"step_{record['step']:06d}.png", np.concatenate(tiles, axis=1))

    def _drop_log_after_checkpoint(self):
        """Steps logged after the checkpoint will run again: keep only the records before it."""
        path = self.out / "log.jsonl"
        if not path.exists():
            return
        with open(path, encoding="utf-8") as f:
            kept = [line for line in f if line.strip() and json.loads(line)["step"] < self.step]
        with atomic_output(path, field="log", suffix=".tmp") as tmp:
            Path(tmp).write_text("".join(kept), encoding="utf-8")

    def run(self, resume: bool = False, stop_at: int | None = None) -> dict:
        """Train until the configured end (or step ``stop_at``); returns a summary."""
        cfg = self.cfg
        if resume:
            if not self.checkpoint_path.exists():
                raise CheckpointError.at(self.checkpoint_path, "--resume", "no checkpoint to resume", "drop --resume")
            self.load_checkpoint()
            self._drop_log_after_checkpoint()
        self.out.mkdir(parents=True, exist_ok=True)
        save_yaml(cfg, self.out / "config.yaml")
        end = cfg.total_steps if stop_at is None else min(stop_at, cfg.total_steps)
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=self.step, desc="stage 1", unit="step", dynamic_ncols=True)
        t0, first = time.perf_counter(), self.step
        with open(self.out / "log.jsonl", "a", encoding="utf-8") as log:
            while self.step < end:
                record = self.train_step()
                s = record["step"]
                if s % cfg.log_every == 0 or self.step == end:
                    log.write(json.dumps(record) + "\n")
                    log.flush()
                if cfg.snapshot_every and (s % cfg.snapshot_every == 0 or self.step == cfg.total_steps):
                    self.snapshot(record)
                if cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                    self.save_checkpoint()
                if bar is not None:
                    bar.set_postfix(phase=record["phase"], loss=f"{record['loss']:.4g}", res=record["res"])
                    bar.update(1)
        if bar is not None:
            bar.close()
        self.save_checkpoint()
        if self.step >= cfg.total_steps:
            self.save_field()
        dt = time.perf_counter() - t0
        return {"step": self.step, "bad_steps": self.bad_steps, "seconds": dt,
                "steps_per_second": (self.step - first) / dt if dt > 0 else 0.0, "out": str(self.out)}


def train_stage1(cfg: Stage1Config, out_dir, resume: bool = False, template: Template | None = None,
                 guidance_models=None, progress: bool = True, stop_at: int | None = None) -> dict:
    return Stage1Trainer(cfg, out_dir, template, guidance_models, progress).run(resume, stop_at)

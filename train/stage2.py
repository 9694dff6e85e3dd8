"""Stage II: animatable avatar learning (paper 3.4.2) as a system: it builds the H3GA from Stage I's
field and returns one step's losses as a dict. The run loop (checkpoints, resume, logs, snapshots) is
not here: it drives this system the way it drives Stage I.

Building (``build_h3ga``): free Gaussians cut from the field's density (``avatar.extraction``) around
the canonical pelvis; their LBS weights blended from the nearest template triangle and smoothed
(``avatar.lbs``); mesh-bound Gaussians on the hands (and the face when expressions are trained);
NRDeform. One step (``Stage2System.step``): a pose from the curriculum (A-pose, canonical variants,
then random poses with random hands and expressions), a camera around the posed body, a render by
``dwg.train.render.rasterize``, the ControlNet skeleton of that pose culled against the posed mesh,
and SkelSDS; the position learning rate decays exponentially from position_lr to position_lr_final
over ``steps``, times ``spatial_scale`` (3DGS's schedule). Non-finite steps are skipped (no update).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dwg.runtime.avatar import skinning_order
from dwg.train.avatar.extraction import ExtractionConfig, extract_free_points
from dwg.train.avatar.h3ga import H3GA
from dwg.train.avatar.lbs import barycentric_weights, keep_strongest, smooth_weights
from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig
from dwg.train.cameras import CameraSamplerConfig, landmarks_from_body18, sample_camera, view_prompt
from dwg.train.config import ConfigError, GuidanceConfig, check_background_and_device
from dwg.train.guidance.sds import build_sds, sds_background
from dwg.train.poses import Curriculum, a_pose, body_pose_sampler, curriculum_pose
from dwg.train.run import LoopConfig
from dwg.usd import FREE_INFLUENCES


@dataclass
class LBSConfig:
    """LBS weights of the free Gaussians."""

    k: int = 30  # neighbours per Gaussian in the smoothing
    # Smoothing passes. The authors run 5000; each pass costs K x 55 multiply-adds per updated
    # Gaussian (300k Gaussians: 5e8 per pass), so 5000 passes are ~2.5e12 (benchmarks/stage2_build.py,
    # 300k scattered around the free body, 159k of them updated: 83 ms a pass on a 2-core CPU).
    # Measured on 20k Gaussians scattered 3 cm around the free body: after 100 passes the weights are
    # within 1.6e-2 (total variation, worst Gaussian) of 5000 passes, after 300 within 1e-4; a cloud
    # reaching further from the skin (loose clothes) propagates over more hops and needs more.
    passes: int = 1000
    min_distance: float = 0.01  # metres: Gaussians closer than this to the template keep the template's weights


@dataclass
class Stage2Optim:
    """Adam learning rates (3DGS's for the Gaussians, Instant-NGP's for grids and MLPs)."""

    position_lr: float = 1.6e-4
    position_lr_final: float = 1.6e-6
    spatial_scale: float = 1.0  # multiplies both position rates (3DGS: the scene extent)
    scale_lr: float = 0.0025
    rotation_lr: float = 0.001
    barycentric_lr: float = 0.001  # mesh-bound Gaussians' barycentric logits
    bound_scale_lr: float = 0.0025  # mesh-bound Gaussians' in-plane scale logits
    hand_betas_lr: float = 0.01
    grid_lr: float = 0.01  # hash grids (field and NRDeform)
    mlp_lr: float = 0.001  # MLPs (field and NRDeform)
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15


@dataclass
class Stage2Config:
    """Stage II, with the paper's settings by default."""

    prompt: str = ""  # the avatar's text prompt (view words are appended per camera)
    seed: int = 0  # seeds poses, cameras, backgrounds, SDS noise and NRDeform's initialisation
    device: str = "auto"  # auto | cpu | cuda
    steps: int = 15000  # paper: 15k; also the length of the position learning-rate decay
    resolution: int = 512  # render size (square); the paper keeps 512 throughout Stage II
    background: str = "random"  # random | white | black, behind the SDS renders
    expressions: bool = True  # train random expressions; binds Gaussians to the face mesh too
    vposer_dir: str = ""  # VPoser v2 folder for random body poses; empty: the joint-limit sampler
    init_scale: float = 0.001  # initial free Gaussian scale (metres, all axes)
    curriculum: Curriculum = field(default_factory=Curriculum)  # A-pose, canonical variants, random poses
    extraction: ExtractionConfig = field(default_factory=ExtractionConfig)
    lbs: LBSConfig = field(default_factory=LBSConfig)
    nrdeform: NRDeformConfig = field(default_factory=NRDeformConfig)
    optim: Stage2Optim = field(default_factory=Stage2Optim)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    camera: CameraSamplerConfig = field(default_factory=CameraSamplerConfig)
    # checkpoints/stage2_last.pt, snapshots/stage2_step_XXXXXX.png (render | skeleton), stage2_log.jsonl
    # (flat keys work too: stage2.checkpoint_every=...)
    loop: LoopConfig = field(default_factory=LoopConfig)

    @property
    def parts(self) -> tuple[str, ...]:
        return ("left_hand", "right_hand", "face") if self.expressions else ("left_hand", "right_hand")

    def validate(self) -> "Stage2Config":
        check_background_and_device(self)
        if self.steps < 0 or self.resolution < 1 or self.extraction.resolution < 2 or self.lbs.passes < 0:
            raise ConfigError("steps / resolution / extraction.resolution / lbs.passes: out of range")
        return self


AVATAR_FILE = "avatar.pt"

# Overrides of Stage2Config per preset (dotted keys, as dwg.train.config.apply_overrides takes them).
PRESETS: dict[str, dict] = {
    "paper": {},
    # CPU in seconds: stand-in guidance, a coarse lattice, few smoothing passes, a small NRDeform.
    "smoke": {
        "steps": 12, "resolution": 32, "loop.checkpoint_every": 6, "loop.snapshot_every": 6, "loop.log_every": 1,
        "expressions": False, "curriculum.stage_steps": 4,
        "extraction.resolution": 24, "lbs.passes": 20, "lbs.k": 8,
        "nrdeform.num_levels": 4, "nrdeform.log2_table_size": 12, "nrdeform.finest_resolution": 64.0,
        "nrdeform.hidden_dim": 32,
        "guidance.standin": True, "guidance.resolution": 64,
    },
}


def build_stage2_config(preset: str = "paper", yaml_path=None, overrides: dict | None = None) -> Stage2Config:
    """Preset, then the YAML file, then dotted overrides; validated."""
    from dwg.train.config import build_config

    return build_config(Stage2Config(), PRESETS, preset, yaml_path, overrides)


def canonical_body(body, canonical_pose=None, canonical_transl=(0.0, 0.0, 0.0)):
    """The canonical template (the field's space): BodyOutput of batch 1 with the avatar's shape."""
    pose = a_pose() if canonical_pose is None else canonical_pose
    with torch.no_grad():
        return body(body_pose=torch.as_tensor(np.asarray(pose), dtype=torch.float32)[None],
                    transl=torch.as_tensor(canonical_transl, dtype=torch.float32)[None])


def build_h3ga(cfg: Stage2Config, field_module, body, canonical_pose=None, canonical_transl=(0.0, 0.0, 0.0),
               device="cpu") -> tuple[H3GA, dict]:
    """H3GA from Stage I's field and the body model it was trained with; returns it and build stats."""
    pose = a_pose() if canonical_pose is None else np.asarray(canonical_pose)
    out = canonical_body(body, pose, canonical_transl)
    verts = out.vertices[0].double().cpu().numpy()
    faces = body.faces.cpu().numpy()
    part_faces = {n: body.parts.face_ids[n] for n in cfg.parts}
    pelvis = out.joints[0, 0].double().cpu().numpy()
    ext = extract_free_points(lambda x: field_module.query(x)[0], verts, faces, part_faces, cfg.extraction,
                              centre=pelvis, device=device)
    if len(ext.positions) < 2:
        raise ConfigError(f"extraction kept {len(ext.positions)} points (threshold {ext.threshold:.3g}): the field is "
                          f"empty around the body; check Stage I's field or raise extraction.resolution")
    W0 = barycentric_weights(ext.near, faces, body.lbs_weights.double().cpu().numpy())
    W = smooth_weights(W0, ext.positions, ext.near.sq_distance, cfg.lbs.passes, cfg.lbs.k, cfg.lbs.min_distance,
                       device=device)
    W = keep_strongest(W, FREE_INFLUENCES)
    order = skinning_order(W)  # the order the asset stores them in (the player skins them in blocks)
    nrd = NRDeform(cfg.nrdeform, centre=pelvis)
    model = H3GA(body, field_module, ext.positions[order], W[order], nrd, pose, canonical_transl, cfg.parts,
                 cfg.init_scale)
    stats = {"threshold": ext.threshold, "above_threshold": ext.above_threshold,
             "dropped_near_parts": ext.dropped_near_parts, "free": model.num_free, "bound": model.num_bound}
    return model.to(device), stats


class Stage2System:
    """Stage II as a run-loop system (``dwg.train.run``): the H3GA, its optimiser and samplers;
    ``losses(step)`` renders step ``step`` and returns its SkelSDS loss and logged values.

    field_module: Stage I's NGPField (trained further here); body: the BodyModel it was trained with;
    canonical: (body pose (63,), transl (3,)) of the field's canonical space (field.pt's body record;
    default ``dwg.train.canonical.canonical_placement(body)``); model: a prebuilt H3GA (else
    ``build_h3ga``); guidance_models: prebuilt GuidanceModels (else loaded from cfg.guidance);
    standin_root: where the stand-in guidance is built when cfg.guidance.standin; body_record and
    field_kwargs: field.pt's, carried into avatar.pt (``train_stage2`` passes them).
    """

    name = "stage 2"

    def __init__(self, cfg: Stage2Config, field_module, body, model: H3GA | None = None, guidance_models=None,
                 standin_root=None, canonical=None, body_record: dict | None = None, field_kwargs: dict | None = None):
        from dwg.train.canonical import canonical_placement
        from dwg.train.stage1 import resolve_device

        self.cfg = cfg.validate()
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)
        self.body = body.to(self.device)
        self.canonical = canonical if canonical is not None else canonical_placement(self.body)
        self.body_record = dict(body_record or {})
        self.field_kwargs = dict(field_kwargs or {})  # NGPField arguments, recorded in avatar.pt
        self.build_stats = {}
        if model is None:
            model, self.build_stats = build_h3ga(cfg, field_module.to(self.device), self.body, self.canonical[0],
                                                 self.canonical[1], device=self.device)
        self.model = model
        o = cfg.optim
        self.lr = {"position": o.position_lr * o.spatial_scale, "scale": o.scale_lr, "rotation": o.rotation_lr,
                   "barycentric": o.barycentric_lr, "bound_scale": o.bound_scale_lr, "hand_betas": o.hand_betas_lr,
                   "field_grid": o.grid_lr, "field_mlp": o.mlp_lr, "nrdeform_grid": o.grid_lr,
                   "nrdeform_mlp": o.mlp_lr}
        self.optim = torch.optim.Adam(model.param_groups(self.lr), betas=tuple(o.betas), eps=o.eps)
        self.rng = np.random.default_rng(cfg.seed)
        self.gen = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.pose_sampler = body_pose_sampler(cfg.vposer_dir or None, self.device)
        self._guidance_models = guidance_models
        self._standin_root = standin_root
        self._sds = None

    @property
    def total_steps(self) -> int:
        return self.cfg.steps

    @property
    def sds(self):
        if self._sds is None:
            self._sds = build_sds(self.cfg.guidance, self.device, self._guidance_models, self._standin_root)
        return self._sds

    def position_lr(self, step: int) -> float:
        """Exponential from position_lr to position_lr_final over the run (log-linear), times spatial_scale."""
        o = self.cfg.optim
        t = min(max(step / max(self.cfg.steps, 1), 0.0), 1.0)
        return float(np.exp((1 - t) * np.log(o.position_lr) + t * np.log(o.position_lr_final))) * o.spatial_scale

    def sample_pose(self, step: int):
        E = self.body.num_expression if self.cfg.expressions else 0
        sample = curriculum_pose(step, self.rng, self.body, E, self.pose_sampler, self.cfg.curriculum)
        return sample.to_torch(self.device)

    def render(self, params: dict, cam, background=None) -> dict:
        """Render frame 0 of ``params`` through ``cam`` (a dwg.runtime.cameras.Camera)."""
        from dwg.train.render import rasterize

        g = self.model(params)
        viewmat = torch.as_tensor(cam.viewmat, dtype=torch.float32, device=self.device)
        K = torch.as_tensor(cam.K, dtype=torch.float32, device=self.device)
        return rasterize(g.means[0], g.quats[0], g.scales[0], g.opacities, g.colours, viewmat, K, cam.width,
                         cam.height, background=background)

    # ---- the run loop's interface --------------------------------------------------------------
    def parameters(self):
        return self.model.parameters()

    def before_step(self, step: int) -> None:
        for group in self.optim.param_groups:
            if group["name"] == "position":
                group["lr"] = self.position_lr(step)

    def losses(self, step: int) -> dict:
        """Step ``step``: {loss, sds, grad_norm, t, phase, prompt, position_lr, alpha_mean, ...}."""
        from dwg.train.openpose import skeleton_image
        from dwg.train.stage1 import scaled_camera

        cfg = self.cfg
        params = self.sample_pose(step)
        with torch.no_grad():
            posed = self.body(**params)
        kp = {k: v[0] for k, v in posed.keypoints.items()}
        landmarks = landmarks_from_body18(kp["body"].double().cpu().numpy())
        landmarks["centre_xz"] = posed.joints[0, 0, [0, 2]].double().cpu().numpy()
        cam, info = sample_camera(self.rng, cfg.camera, landmarks, cfg.resolution, cfg.resolution)
        out = self.render(params, cam, sds_background(cfg.background, self.gen, self.device))
        image = out["rgb"].permute(2, 0, 1)[None].clamp(0, 1)
        g = cfg.guidance
        skel = skeleton_image(kp, posed.vertices[0].cpu().numpy(), self.body.faces.cpu().numpy(),
                              scaled_camera(cam, g.resolution), cull=g.cull)
        prompt = view_prompt(cfg.prompt, info["azimuth"], info["elevation"])
        res = self.sds(image, skel, prompt, generator=self.gen)
        phase = ("canonical" if step < cfg.curriculum.stage_steps else
                 "variants" if step < 2 * cfg.curriculum.stage_steps else "random")
        return {"loss": res["loss"], "phase": phase, "sds": float(res["loss"].detach()),
                "grad_norm": res["grad_norm"], "t": int(res["t"][0]), "prompt": prompt,
                "position_lr": self.position_lr(step), "alpha_mean": float(out["alpha"].detach().mean()),
                "_image": out, "_skeleton": skel}

    def snapshot(self, record: dict, last: dict):
        """render | skeleton of the last step, (H, 2W, 3) uint8."""
        import cv2

        rgb = (last["_image"]["rgb"].detach().clamp(0, 1).cpu().numpy() * 255).astype(np.uint8)
        skel = cv2.resize(last["_skeleton"], (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_AREA)
        return np.concatenate([rgb, skel], axis=1)

    def state_dict(self) -> dict:
        from dwg.train.checkpoint import numpy_rng_state

        return {"model": self.model.state_dict(), "optim": self.optim.state_dict(), "gen": self.gen.get_state(),
                "rng": numpy_rng_state(self.rng)}

    def load_state_dict(self, d: dict) -> None:
        from dwg.train.checkpoint import set_numpy_rng_state

        self.model.load_state_dict(d["model"])
        self.optim.load_state_dict(d["optim"])
        self.gen.set_state(d["gen"].cpu())
        set_numpy_rng_state(self.rng, d["rng"])

    def finish(self, out) -> Path:
        from dwg.train.avatar.io import save_avatar

        return save_avatar(Path(out) / AVATAR_FILE, self)


def train_stage2(cfg: Stage2Config, run_dir, resume: bool = False, body=None, guidance_models=None,
                 progress: bool = True, stop_at: int | None = None) -> dict:
    """Stage II in a run directory holding Stage I's field.pt; writes RUN/avatar.pt at the end.

    body: the body model (default: the one field.pt records, by its path); it must be the recorded
    model (BodyMismatch otherwise). Files: stage2_config.yaml, checkpoints/stage2_last.pt,
    stage2_log.jsonl, snapshots/stage2_step_XXXXXX.png (``dwg.train.run``)."""
    from dwg.train.canonical import check_body
    from dwg.train.config import save_yaml, to_dict
    from dwg.train.nerf.io import load_field, read_field_file
    from dwg.train.run import RunLoop

    run_dir = Path(run_dir)
    data = read_field_file(run_dir)
    record = data["body"]
    if body is None:
        from dwg.train.body import load_body_model

        body = load_body_model(record.get("path") or None)
    if record:
        check_body(record, body, data["path"])
    canonical = ((np.asarray(record["canonical_pose"]), np.asarray(record["transl"])) if record else None)
    field_module = load_field(data["path"]).train()
    system = Stage2System(cfg, field_module, body, guidance_models=guidance_models, standin_root=run_dir / "standin",
                          canonical=canonical, body_record=record, field_kwargs=data["kwargs"])
    loop = RunLoop(system, run_dir, to_dict(cfg), cfg.loop, progress, save_config=lambda out: save_yaml(cfg, out / "stage2_config.yaml"), tag="stage2_")
    summary = loop.run(resume, stop_at)
    summary["build"] = system.build_stats
    return summary

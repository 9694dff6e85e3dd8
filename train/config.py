"""Typed configs for training (Stage I), with YAML files and dotted command-line overrides.

Defaults reproduce the paper and the authors' code (Instant-NGP field and marching, SkelSDS guidance,
camera sampling); ``PRESETS["smoke"]`` shrinks everything for a CPU run on
the offline stand-in guidance. Overrides: ``apply_overrides(cfg, {"nerf.num_levels": 8})``; a YAML
file holds the same nested keys (``nerf: {num_levels: 8}``). Unknown keys and ill-typed values raise
ConfigError naming the key.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path

from dwg.train.cameras import CameraSamplerConfig
from dwg.train.run import LoopConfig
from dwg.usd.errors import DwgError


class ConfigError(DwgError):
    """A config file or override is malformed (the message names the key and the fix)."""


@dataclass
class NeRFConfig:
    """Hash grid + MLP (Instant-NGP, at the authors' settings). finest resolution = finest_per_bound * bound."""

    num_levels: int = 16
    features_per_level: int = 2
    log2_table_size: int = 19
    base_resolution: int = 16
    finest_per_bound: float = 2048.0
    bound: float = 2.0
    init_scale: float = 1e-4
    hidden_dim: int = 64
    num_hidden_layers: int = 2
    grid_backend: str = "torch"  # torch | tcnn | auto
    density_bias_init: float = -2.0


@dataclass
class MarchConfig:
    """Occupancy grid and ray marching (Instant-NGP's, at the authors' settings)."""

    grid_resolution: int = 128
    update_every: int = 16
    decay: float = 0.95
    density_threshold: float = 10.0
    # Every cell counts as occupied until this step (Instant-NGP's initial state), so template
    # pretraining sees, and empties, the whole cube before the grid starts culling samples.
    warmup_steps: int = 256
    # The first full_updates updates visit every cell; later ones a random update_fraction of the cells
    # plus as many occupied ones (Instant-NGP), so a 128^3 refresh stops costing 2M field queries.
    full_updates: int = 16
    update_fraction: float = 0.25
    max_steps: int = 1024
    near: float = 0.1
    max_samples_per_chunk: int = 2**22


@dataclass
class OptimConfig:
    lr_grid: float = 1e-2
    lr_mlp: float = 1e-3
    betas: tuple[float, float] = (0.9, 0.99)
    eps: float = 1e-15


@dataclass
class PretrainConfig:
    """Template pretraining: MSE(opacity, mask) + MSE(depth, depth) from random cameras."""

    steps: int = 5000
    resolution: int = 64
    mask_weight: float = 1.0
    depth_weight: float = 1.0


@dataclass
class GuidanceConfig:
    """SkelSDS (the paper's skeleton-guided SDS; models and constants from the authors' code).

    standin: build the tiny offline stack under standin_dir (or the run dir)."""

    sd_model: str = "stable-diffusion-v1-5/stable-diffusion-v1-5"
    controlnet_model: str = "lllyasviel/control_v11p_sd15_openpose"
    standin: bool = False
    standin_dir: str = ""
    local_files_only: bool = False
    resolution: int = 512
    guidance_scale: float = 50.0
    conditioning_scale: float = 1.0
    t_range: tuple[float, float] = (0.02, 0.98)
    weight: float = 1.0
    negative_prompt: str = ""  # empty: the built-in list (dwg.train.guidance.sds.DEFAULT_NEGATIVE_PROMPT)
    fp16: bool = True  # on CUDA only; CPU always runs fp32
    cull: bool = True


@dataclass
class GeometryConfig:
    """Local geometry loss on the hands and face (paper, Stage I; settings from the authors' code), on raw density."""

    enabled: bool = True
    # Hands by default, as the authors; dwg-train --stage all adds "face" when Stage II trains expressions.
    parts: tuple[str, ...] = ("left_hand", "right_hand")
    num_points: int = 5000
    normal_offset: float = 0.025
    min_distance: float = 0.005
    wrist_radius: float = 0.02  # negatives from hand points this close to the wrist cut are dropped
    tau_min: float = -15.0
    tau_max: float = 15.0
    weight: float = 1.0
    pool_size: int = 50000


@dataclass
class Stage1Config:
    prompt: str = ""
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    body_model: str = ""  # empty: the built-in free body (or DWG_SMPLX_DIR)
    sds_steps: int = 15000
    # (first step, render resolution) pairs over the SDS steps: 64 -> 128 -> 256 over 10k, then 512.
    resolution_schedule: tuple[tuple[int, int], ...] = ((0, 64), (3333, 128), (6667, 256), (10000, 512))
    background: str = "random"  # random | white | black, behind the SDS renders
    loop: LoopConfig = field(default_factory=LoopConfig)  # checkpoints, snapshots, logs (flat keys work too)
    nerf: NeRFConfig = field(default_factory=NeRFConfig)
    march: MarchConfig = field(default_factory=MarchConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    pretrain: PretrainConfig = field(default_factory=PretrainConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    camera: CameraSamplerConfig = field(default_factory=CameraSamplerConfig)

    @property
    def total_steps(self) -> int:
        return self.pretrain.steps + self.sds_steps

    def resolution_at(self, sds_step: int) -> int:
        res = self.resolution_schedule[0][1]
        for start, r in self.resolution_schedule:
            if sds_step >= start:
                res = r
        return int(res)

    def validate(self) -> "Stage1Config":
        check_background_and_device(self)
        if not self.resolution_schedule or self.resolution_schedule[0][0] != 0:
            raise ConfigError("resolution_schedule: must start with a (0, resolution) pair")
        if self.march.max_steps < 1 or self.march.grid_resolution < 1:
            raise ConfigError("march.max_steps / march.grid_resolution: must be positive")
        for key, (lo, hi) in RANGES.items():
            value = self
            for part in key.split("."):
                value = getattr(value, part)
            if not lo <= value <= hi:  # also False for NaN
                raise ConfigError(f"{key}={value!r}: must be in {lo:g}..{hi:g}; set it with --set {key}=...")
        for start, res in self.resolution_schedule:
            if not (0 <= start and 8 <= res <= 4096):
                raise ConfigError(f"resolution_schedule: ({start}, {res}) needs a step >= 0 and a resolution "
                                  "in 8..4096")
        return self


def check_background_and_device(cfg) -> None:
    """The ``background`` and ``device`` keys both stages share."""
    if cfg.background not in ("random", "white", "black"):
        raise ConfigError(f"background={cfg.background!r}: use random, white or black")
    if cfg.device not in ("auto", "cpu", "cuda") and not cfg.device.startswith("cuda:"):
        raise ConfigError(f"device={cfg.device!r}: use auto, cpu or cuda")


# Keys whose values are bounded (inclusive): counts that are divided by or looped over must be
# positive, sizes that are allocated are capped, learning rates are positive.
RANGES: dict[str, tuple[float, float]] = {
    "loop.log_every": (1, 10**9), "loop.checkpoint_every": (0, 10**9), "loop.snapshot_every": (0, 10**9),
    "sds_steps": (0, 10**8), "loop.max_consecutive_bad_steps": (1, 10**9),
    "nerf.num_levels": (1, 32), "nerf.features_per_level": (1, 8), "nerf.log2_table_size": (8, 24),
    "nerf.base_resolution": (1, 4096), "nerf.finest_per_bound": (1, 1e6), "nerf.bound": (1e-3, 1e3),
    "nerf.hidden_dim": (1, 4096), "nerf.num_hidden_layers": (0, 64),
    "march.grid_resolution": (1, 512), "march.update_every": (1, 10**9), "march.max_steps": (1, 1 << 16),
    "march.max_samples_per_chunk": (1, 1 << 30),
    "optim.lr_grid": (1e-12, 10.0), "optim.lr_mlp": (1e-12, 10.0), "optim.eps": (0.0, 1.0),
    "pretrain.steps": (0, 10**8), "pretrain.resolution": (8, 4096),
    "guidance.resolution": (8, 4096), "geometry.num_points": (0, 10**7), "geometry.pool_size": (1, 10**8),
}


PRESETS: dict[str, dict] = {
    "paper": {},
    "smoke": {
        "sds_steps": 20, "resolution_schedule": [[0, 32], [10, 48]], "loop.checkpoint_every": 20,
        "loop.snapshot_every": 10, "loop.log_every": 1,
        "nerf.num_levels": 8, "nerf.log2_table_size": 14, "nerf.finest_per_bound": 128.0, "nerf.hidden_dim": 32,
        "march.grid_resolution": 32, "march.max_steps": 96, "march.warmup_steps": 20, "march.update_every": 8,
        "pretrain.steps": 30, "pretrain.resolution": 32,
        "guidance.standin": True, "guidance.resolution": 64,
        "geometry.num_points": 512, "geometry.pool_size": 4000,
    },
}


def _coerce(value, tp, key: str):
    origin = typing.get_origin(tp)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key}: expected true/false, got {value!r}")
    if tp in (int, float, str):
        if tp is float and isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(f"{key}: {value!r} is not a finite number")
            return float(value)
        if tp is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        if tp is str:
            return str(value)
        raise ConfigError(f"{key}: expected {tp.__name__}, got {value!r}")
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], key) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {value!r}")
        return tuple(_coerce(v, a, key) for v, a in zip(value, args))
    return value


def _hints(cls):
    return typing.get_type_hints(cls)


def flat_aliases(cfg) -> dict:
    """Top-level keys that stand for a nested section's: a config with a ``loop`` section (the run loop's
    LoopConfig) also takes its fields flat (``log_every``, as documented and as older config.yaml files
    hold them)."""
    if not dataclasses.is_dataclass(cfg) or "loop" not in {f.name for f in dataclasses.fields(cfg)}:
        return {}
    return {f.name: f"loop.{f.name}" for f in dataclasses.fields(LoopConfig)}


def apply_overrides(cfg, overrides: dict, source: str = "override"):
    """Set dotted keys (or nested dicts) on a config dataclass in place; returns cfg. Keys of
    ``flat_aliases(cfg)`` are read as the nested keys they stand for."""
    flat: dict = {}

    def flatten(prefix, d):
        for k, v in d.items():
            key = f"{prefix}{k}"
            if isinstance(v, dict):
                flatten(key + ".", v)
            else:
                flat[key] = v
    flatten("", overrides)
    aliases = flat_aliases(cfg)
    for key, value in flat.items():
        key = aliases.get(key, key)
        obj = cfg
        parts = key.split(".")
        for p in parts[:-1]:
            if not dataclasses.is_dataclass(obj) or p not in {f.name for f in dataclasses.fields(obj)}:
                raise ConfigError(f"{source}: unknown config key {key!r}")
            obj = getattr(obj, p)
        name = parts[-1]
        if not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
            raise ConfigError(f"{source}: unknown config key {key!r}")
        tp = _hints(type(obj))[name]
        if dataclasses.is_dataclass(tp):
            raise ConfigError(f"{source}: {key!r} is a section; set its fields as {key}.<field>")
        setattr(obj, name, _coerce(value, tp, f"{source}: {key}"))
    if hasattr(cfg, "camera"):
        cfg.camera.__post_init__()
    return cfg


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples as lists) for YAML."""
    def conv(v):
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        return v
    return conv(cfg)


MAX_YAML_BYTES = 1 << 20
MAX_YAML_ALIASES = 64
MAX_YAML_NODES = 100_000


def safe_yaml(text: str, source: str):
    """``yaml.safe_load`` bounded: at most MAX_YAML_ALIASES aliases and MAX_YAML_NODES nodes, so an
    alias bomb ("billion laughs") is refused before it is expanded; any parse error is a ConfigError."""
    import yaml

    class BoundedLoader(yaml.SafeLoader):
        aliases = nodes = 0

        def compose_node(self, parent, index):
            if self.check_event(yaml.AliasEvent):
                BoundedLoader.aliases += 1
                if BoundedLoader.aliases > MAX_YAML_ALIASES:
                    raise ConfigError(f"{source}: more than {MAX_YAML_ALIASES} YAML aliases; write the values out")
            BoundedLoader.nodes += 1
            if BoundedLoader.nodes > MAX_YAML_NODES:
                raise ConfigError(f"{source}: more than {MAX_YAML_NODES} YAML nodes; a config is a few keys")
            return super().compose_node(parent, index)

    if len(text) > MAX_YAML_BYTES:
        raise ConfigError(f"{source}: larger than {MAX_YAML_BYTES} bytes; a config is a few keys")
    try:
        loader = BoundedLoader(text)  # a SafeLoader: only plain data types are built
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ConfigError(f"{source}: not valid YAML{where}; fix the file") from None
    except RecursionError:
        raise ConfigError(f"{source}: YAML nested too deeply; fix the file") from None


def load_yaml(path) -> dict:
    path = Path(path)
    try:
        if not path.is_file():
            raise ConfigError(f"{path}: not a regular file; check the --config path")
        if path.stat().st_size > MAX_YAML_BYTES:
            raise ConfigError(f"{path}: larger than {MAX_YAML_BYTES} bytes; a config is a few keys")
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text; fix the file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the config file ({exc.strerror}); check the --config path") from exc
    data = safe_yaml(text, str(path)) or {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: the top level must be a mapping of config keys")
    return data


def parse_set(items) -> dict:
    """['a.b=3', 'c=[1, 2]'] -> {'a.b': 3, 'c': [1, 2]} (values parsed as YAML scalars/lists)."""
    out = {}
    for item in items or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value")
        k, v = item.split("=", 1)
        out[k.strip()] = safe_yaml(v, f"--set {k.strip()}") if v.strip() else ""
    return out


def build_config(cfg, presets: dict, preset: str = "paper", yaml_path=None, overrides: dict | None = None):
    """A default config ``cfg``, then the preset's overrides, the YAML file, dotted overrides; validated."""
    if preset not in presets:
        raise ConfigError(f"preset {preset!r}: choose one of {', '.join(presets)}")
    cfg = apply_overrides(cfg, presets[preset], f"preset {preset}")
    if yaml_path:
        cfg = apply_overrides(cfg, load_yaml(yaml_path), str(yaml_path))
    if overrides:
        cfg = apply_overrides(cfg, overrides, "--set")
    return cfg.validate()


def build_stage1_config(preset: str = "paper", yaml_path=None, overrides: dict | None = None) -> Stage1Config:
    """Preset, then the YAML file, then dotted overrides; validated."""
    return build_config(Stage1Config(), PRESETS, preset, yaml_path, overrides)


def save_yaml(cfg, path) -> None:
    import yaml

    from dwg.usd.files import atomic_output

    with atomic_output(path, field="config", suffix=".tmp", error=ConfigError) as tmp:
        Path(tmp).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False), encoding="utf-8")

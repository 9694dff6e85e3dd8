"""dwg-train: text prompt -> canonical avatar (Stage I) -> animatable avatar (Stage II).

    dwg-train --prompt "a knight in armour" --out runs/knight --stage all     # both stages
    dwg-train --prompt "a knight in armour" --out runs/knight --stage 1
    dwg-train --out runs/knight --stage 2                  # from runs/knight/field.pt (Stage I's)
    dwg-train --prompt "..." --out runs/smoke --stage all --preset smoke      # CPU, offline stand-in
    dwg-train --out runs/knight --stage 1 --resume                            # continue a stopped run
    dwg-train ... --config my.yaml --set guidance.sd_model=/models/sd15 --set sds_steps=3000
    dwg-train ... --set stage2.steps=3000 --set stage2.lbs.passes=300         # Stage II keys

Bad input exits with status 2 and one line naming the field and the fix.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dwg.usd.cli import ArgumentParser, run_cli


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dwg-train", description=__doc__.split("\n\n")[0])
    p.add_argument("--prompt", default=None, help="text prompt (required unless --resume)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--stage", default="1", choices=["1", "2", "all"],
                   help="1: canonical NeRF (field.pt); 2: the animatable avatar from OUT/field.pt (avatar.pt); all: both")
    p.add_argument("--preset", default="paper", help="config preset: paper (default) or smoke")
    p.add_argument("--config", default=None, help="YAML file of Stage I config keys")
    p.add_argument("--stage2-config", default=None, help="YAML file of Stage II config keys")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="dotted config override (stage2.KEY for Stage II)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/checkpoints/last.pt (Stage II: stage2_last.pt)")
    p.add_argument("--smplx", default=None, help="SMPL-X model file or folder (default: the built-in free body)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _stage1_config(args, out: Path, overrides: dict):
    from dwg.train.config import ConfigError, build_stage1_config

    yaml_path = args.config
    if args.resume and yaml_path is None and (out / "config.yaml").exists():
        yaml_path = out / "config.yaml"  # the run's own resolved config
    if args.prompt is not None:
        overrides["prompt"] = args.prompt
    if args.smplx is not None:
        overrides["body_model"] = args.smplx
    cfg = build_stage1_config(args.preset, yaml_path, overrides)
    if not cfg.prompt and args.resume:
        raise ConfigError(f"{out}: no run to resume there (no config.yaml with a prompt); "
                          f"check --out or drop --resume")
    if not cfg.prompt:
        raise ConfigError("--prompt: a text prompt is required (or --set prompt=...)")
    return cfg


def _stage2_config(args, out: Path, overrides: dict, resume: bool):
    from dwg.train.stage2 import build_stage2_config

    yaml_path = args.stage2_config
    if resume and yaml_path is None and (out / "stage2_config.yaml").exists():
        yaml_path = out / "stage2_config.yaml"
    cfg = build_stage2_config(args.preset, yaml_path, overrides)
    if args.prompt is not None:
        cfg.prompt = args.prompt
    if not cfg.prompt and (out / "config.yaml").exists():  # Stage I's prompt
        from dwg.train.config import load_yaml

        cfg.prompt = str(load_yaml(out / "config.yaml").get("prompt", ""))
    return cfg


def geometry_overrides(args, out: Path, over1: dict, over2: dict) -> dict:
    """Stage I's overrides with the local geometry loss's parts: the hands (the config default, as the
    authors), plus the face when ``--stage all`` goes on to train expressions in Stage II (the face is
    then mesh-bound and animated, so its Stage I geometry must fit the template's). A parts list the
    user gives (--set geometry.parts or a --config file) is kept."""
    if args.stage != "all" or args.config is not None or "geometry.parts" in over1:
        return over1
    if not _stage2_config(args, out, dict(over2), False).expressions:
        return over1
    return dict(over1, **{"geometry.parts": ["left_hand", "right_hand", "face"]})


def train(argv=None) -> int:
    """Parse ``argv`` and train; bad input raises a DwgError (one line, exit 2 through run_cli)."""
    from dwg.train.config import ConfigError, parse_set
    from dwg.train.run import TrainingDiverged

    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if str(args.out).strip() == "" or (out.exists() and not out.is_dir()):
        raise ConfigError(f"{out}: --out: exists and is not a folder; name a new or existing run folder")
    overrides = parse_set(args.set)
    try:
        over1 = {k: v for k, v in overrides.items() if not k.startswith("stage2.")}
        over2 = {k[len("stage2."):]: v for k, v in overrides.items() if k.startswith("stage2.")}
        if args.stage in ("1", "all"):
            from dwg.train.stage1 import train_stage1

            cfg = _stage1_config(args, out, geometry_overrides(args, out, over1, over2))
            summary = train_stage1(cfg, out, resume=args.resume, progress=not args.no_progress)
            print(f"stage 1 done: step {summary['step']}, {summary['bad_steps']} skipped steps, "
                  f"{summary['steps_per_second']:.2f} steps/s -> {summary['out']}")
        if args.stage in ("2", "all"):
            from dwg.train.nerf.io import read_field_file
            from dwg.train.stage2 import train_stage2

            read_field_file(out)  # a missing or foreign field fails here, before any model is built
            resume2 = args.resume and (args.stage == "2" or (out / "checkpoints" / "stage2_last.pt").exists())
            cfg2 = _stage2_config(args, out, over2, resume2)
            body = None
            if args.smplx is not None:
                from dwg.train.body import load_body_model

                body = load_body_model(args.smplx)
            summary = train_stage2(cfg2, out, resume=resume2, body=body, progress=not args.no_progress)
            print(f"stage 2 done: step {summary['step']}, {summary['bad_steps']} skipped steps, "
                  f"{summary['build'].get('free', 0)} free + {summary['build'].get('bound', 0)} bound Gaussians "
                  f"-> {summary['out']}/avatar.pt")
    except TrainingDiverged as exc:  # the run's outcome, not bad input: exit 1, checkpoint kept
        print(f"dwg-train: {exc}", file=sys.stderr)
        return 1
    return 0


def main(argv=None) -> int:
    """``dwg-train``: exit 0, 1 if training diverged, 2 with one line for bad input."""
    return run_cli("dwg-train", train, argv)


if __name__ == "__main__":
    sys.exit(main())

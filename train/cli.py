"""dwg-train: text prompt -> canonical avatar (Stage I).

    dwg-train --prompt "a knight in armour" --out runs/knight --stage 1
    dwg-train --prompt "..." --out runs/smoke --stage 1 --preset smoke        # CPU, offline stand-in
    dwg-train --out runs/knight --stage 1 --resume                            # continue a stopped run
    dwg-train ... --config my.yaml --set guidance.sd_model=/models/sd15 --set sds_steps=3000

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
    p.add_argument("--stage", type=int, default=1, choices=[1], help="training stage (only 1 so far)")
    p.add_argument("--preset", default="paper", help="config preset: paper (default) or smoke")
    p.add_argument("--config", default=None, help="YAML file of config keys")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="dotted config override")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    p.add_argument("--smplx", default=None, help="SMPL-X model file or folder (default: the built-in free body)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def train(argv=None) -> int:
    """Parse ``argv`` and train; bad input raises a DwgError (one line, exit 2 through run_cli)."""
    from dwg.train.config import ConfigError, build_stage1_config, parse_set
    from dwg.train.stage1 import TrainingDiverged, train_stage1

    args = build_parser().parse_args(argv)
    out = Path(args.out)
    if str(args.out).strip() == "" or (out.exists() and not out.is_dir()):
        raise ConfigError(f"{out}: --out: exists and is not a folder; name a new or existing run folder")
    overrides = parse_set(args.set)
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
    try:
        summary = train_stage1(cfg, out, resume=args.resume, progress=not args.no_progress)
    except TrainingDiverged as exc:  # the run's outcome, not bad input: exit 1, checkpoint kept
        print(f"dwg-train: {exc}", file=sys.stderr)
        return 1
    print(f"stage 1 done: step {summary['step']}, {summary['bad_steps']} skipped steps, "
          f"{summary['steps_per_second']:.2f} steps/s -> {summary['out']}")
    return 0


def main(argv=None) -> int:
    """``dwg-train``: exit 0, 1 if training diverged, 2 with one line for bad input."""
    return run_cli("dwg-train", train, argv)


if __name__ == "__main__":
    sys.exit(main())

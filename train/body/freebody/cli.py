"""The builder's command line: rebuild the committed files, or --check them against a rebuild."""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from .anny_model import ANNY_CACHE_ENV, FreeBodyBuildError
from .build import build
from .recipe import DATA_DIR, OUTPUT_FILES
from .writer import sha256s, write_outputs


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m dwg.train.body.freebody",
                                 description="Build the free body (SMPL-X npz format) from Anny's CC0 assets.")
    ap.add_argument("--out", type=Path, default=DATA_DIR, help="output folder (default: the package data)")
    ap.add_argument("--check", action="store_true",
                    help="rebuild into a temporary folder and compare sha256 with the files in --out")
    ap.add_argument("--anny-cache", type=Path, default=None, metavar="DIR",
                    help=f"Anny's model-data cache folder (default: ${ANNY_CACHE_ENV}, else Anny's own default)")
    args = ap.parse_args(argv)
    try:
        arrays, seg, flame_ids = build(anny_cache_dir=args.anny_cache)
    except FreeBodyBuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not args.check:
        write_outputs(args.out, arrays, seg, flame_ids)
        for n, h in sha256s(args.out).items():
            print(f"{h}  {args.out / n}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(tmp, arrays, seg, flame_ids)
        new, old = sha256s(tmp), sha256s(args.out)
    bad = [n for n in OUTPUT_FILES if new[n] != old[n]]
    for n in OUTPUT_FILES:
        print(f"{'ok  ' if n not in bad else 'DIFF'} {n} {new[n][:16]} vs {old[n][:16]}")
    return 1 if bad else 0

"""``dwg-export``: write an avatar .usdz (and optionally a 3DGS PLY).

    dwg-export -o avatar.usdz [--smplx PATH] [--gaussians 20000] [--seed 0] [--prompt TEXT] [--ply out.ply]
    dwg-export --run RUN -o avatar.usdz [--ply avatar.ply] [--half-field]
                                 the trained avatar of a dwg-train run (RUN/avatar.pt, Stage II)
    dwg-export --sample          rebuild the player's built-in sample avatar and motion (package data)
    dwg-export --web DIR (--avatar A.usdz | --run RUN) [--motion M.npz ...] [--fps 30] [--nrdeform]
               [--serve [--port 8000]]
                                 a static folder that plays the avatar in a WebGL2 page (dwg.export.web)

Without --run this writes the template avatar of the body model (the built-in free body unless
--smplx / $DWG_SMPLX_DIR names SMPL-X). Bad input: one line, exit 2.
"""
from __future__ import annotations

import os
import sys

import numpy as np

from dwg.export.ply import PLY_FRAMES

SAMPLE_GAUSSIANS = 12000
# Free Gaussians an exported avatar may have (checked before the template is sampled).
MAX_GAUSSIANS = 2_000_000


def build_parser():
    from dwg.train.body import add_body_model_argument
    from dwg.usd.cli import ArgumentParser
    p = ArgumentParser(prog="dwg-export", description="Write a dwg avatar as one .usdz (and a 3DGS PLY).")
    p.add_argument("-o", "--output", help="output .usdz")
    add_body_model_argument(p)
    p.add_argument("--gaussians", type=int, default=20000, help="free Gaussians on the body surface")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--prompt", default="", help="stored as the avatar's prompt")
    p.add_argument("--ply", default=None, help="also write the canonical Gaussians as a standard 3DGS PLY")
    p.add_argument("--ply-frame", default="3dgs", choices=PLY_FRAMES,
                   help="3dgs (default): the COLMAP frame 3DGS viewers expect (-Y up); yup: the avatar's own")
    p.add_argument("--run", default=None, help="export the trained avatar of this dwg-train run directory (with --web: play it instead of --avatar)")
    p.add_argument("--half-field", action="store_true", help="with --run: store the field's hash tables in float16")
    p.add_argument("--sample", action="store_true", help="rebuild dwg/runtime/data/sample_avatar.usdz + sample_motion.npz")
    web = p.add_argument_group("web player (dwg.export.web)")
    web.add_argument("--web", metavar="DIR", help="write a static web page playing --avatar into this new folder")
    web.add_argument("--avatar", help="with --web: the avatar .usdz to play")
    web.add_argument("--nrdeform", action="store_true",
                     help="with --web: add the NRDeform graph + onnxruntime-web (npm, ~11 MB) for the page's toggle")
    web.add_argument("--motion", action="append", default=[], help="with --web: a motion file (repeat; default the sample)")
    web.add_argument("--fps", type=float, default=30.0, help="with --web: the page's frame rate (motions are resampled)")
    web.add_argument("--motion-fps", type=float, default=None, help="with --web: frame rate of motions that have none")
    web.add_argument("--serve", action="store_true", help="with --web: then serve the folder on 127.0.0.1 until Ctrl-C")
    web.add_argument("--port", type=int, default=8000, help="with --serve: the port")
    return p


def run_web(args) -> None:
    """``--web DIR``: write the folder (and serve it with --serve)."""
    from dwg.export.web import export_web, make_server
    from dwg.usd import AssetError
    if args.run:
        if args.avatar:
            raise AssetError("--run: give --avatar or --run, not both")
        import tempfile

        from dwg.export.trained_avatar import export_run
        from dwg.usd import write_avatar
        asset = export_run(args.run, None, half_field=args.half_field)
        with tempfile.TemporaryDirectory(prefix="dwg-web-") as tmp:
            avatar = f"{tmp}/avatar.usdz"
            write_avatar(asset, avatar)
            folder = export_web(args.web, avatar, args.motion, fps=args.fps, motion_fps=args.motion_fps,
                                nrdeform=args.nrdeform)
    elif not args.avatar:
        raise AssetError("--avatar: --web needs the avatar .usdz to play (or --run RUN)")
    else:
        folder = export_web(args.web, args.avatar, args.motion, fps=args.fps, motion_fps=args.motion_fps,
                            nrdeform=args.nrdeform)
    print(folder)
    if args.serve:
        server = make_server(folder, args.port)
        print(f"serving http://127.0.0.1:{server.server_address[1]}/ (Ctrl-C stops)")
        try:
            server.serve_forever()
        except KeyboardInterrupt:
            pass
        finally:
            server.server_close()


def write_sample(folder=None) -> tuple[str, str]:
    """Build the player's sample avatar (free body, SAMPLE_GAUSSIANS) and sample motion into ``folder``."""
    from importlib import resources

    from dwg.export.template_avatar import template_avatar
    from dwg.runtime.motion import make_sample_motion
    from dwg.runtime.play import SAMPLE_AVATAR, SAMPLE_MOTION
    from dwg.train.body import load_body_model
    from dwg.usd import atomic_output, write_avatar
    folder = str(folder or resources.files("dwg.runtime.data"))
    model = load_body_model(None, num_expression=10)
    asset = template_avatar(model, num_free=SAMPLE_GAUSSIANS, seed=0, prompt="template avatar (free body)")
    avatar_path = os.path.join(folder, SAMPLE_AVATAR)
    write_avatar(asset, avatar_path)
    motion_path = os.path.join(folder, SAMPLE_MOTION)
    with atomic_output(motion_path, suffix=".npz") as tmp:  # the suffix keeps numpy from appending one
        np.savez_compressed(tmp, **make_sample_motion())
    return avatar_path, motion_path


def export(argv=None) -> None:
    """Parse ``argv`` and write what it asks for; bad input raises a DwgError."""
    from dwg.train.body import load_body_model
    from dwg.usd import AssetError, check_output, write_avatar
    args = build_parser().parse_args(argv)
    if args.web:
        run_web(args)
        return
    if args.sample:
        for p in write_sample():
            print(p)
        return
    if not args.output:
        raise AssetError("-o/--output: give the .usdz path to write")
    if not 2 <= args.gaussians <= MAX_GAUSSIANS:
        raise AssetError(f"--gaussians: {args.gaussians} must be 2..{MAX_GAUSSIANS}")
    if args.ply_frame not in PLY_FRAMES:
        raise AssetError(f"--ply-frame: {args.ply_frame!r} is not one of {', '.join(PLY_FRAMES)}")
    smplx = getattr(args, "smplx", None)
    inputs = [smplx] if smplx else []
    # Checked before the template is built (tens of seconds), and --ply so that a bad one
    # leaves no .usdz behind either.
    check_output(args.output, field="-o/--output", inputs=inputs + [args.ply], error=AssetError)
    if args.ply:
        check_output(args.ply, field="--ply", inputs=inputs + [args.output], error=AssetError)
    from dwg.export.ply import write_ply
    if args.run:
        from dwg.export.trained_avatar import export_run
        body = load_body_model(smplx) if smplx else None
        asset = export_run(args.run, body, half_field=args.half_field)
    else:
        from dwg.export.template_avatar import template_avatar
        model = load_body_model(smplx, num_expression=10)
        asset = template_avatar(model, num_free=args.gaussians, seed=args.seed, prompt=args.prompt)
    write_avatar(asset, args.output, inputs=inputs + [args.ply])
    if args.ply:
        write_ply(args.ply, np.concatenate([asset.free.positions, asset.bound.positions]),
                  np.concatenate([asset.free.orientations, asset.bound.orientations]),
                  np.concatenate([asset.free.scales, asset.bound.scales]),
                  np.concatenate([asset.free.opacities, asset.bound.opacities]),
                  np.concatenate([asset.free.sh, asset.bound.sh]), field="--ply", inputs=inputs + [args.output],
                  frame=args.ply_frame)


def main(argv=None) -> int:
    """``dwg-export``: exit 0, or 2 with one line for bad input (see :func:`dwg.usd.cli.run_cli`)."""
    from dwg.usd.cli import run_cli
    return run_cli("dwg-export", export, argv)


if __name__ == "__main__":
    sys.exit(main())

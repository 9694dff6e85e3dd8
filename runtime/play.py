"""``dwg-play``: render an avatar driven by a motion file to an H.264 mp4 (or PNGs) on the CPU.

    dwg-play AVATAR.usdz MOTION -o out.mp4 [--size 512] [--fps 30] [--camera front|orbit|follow]
             [--background white|#rrggbb|r,g,b|IMAGE] [--png-dir DIR] [--motion-fps F] [--sample]
             [--person N] [--motion-frame world|camera]

This module parses and checks the options; ``dwg.runtime.player.play`` runs the loop (it streams:
the motion is posed ``--chunk`` frames at a time and each frame goes straight to the encoder, so
memory stays flat however long the motion is).
Bad input (avatar, motion, output path, options) ends with one line on stderr and exit status 2;
no output is left behind.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys
import time
from importlib import resources

import numpy as np

from dwg.runtime import player
from dwg.runtime.motion import MAX_FPS, MIN_FPS, load_motion, resample
from dwg.runtime.video import Mp4Writer, PngWriter
from dwg.usd.cli import ArgumentParser, run_cli
from dwg.usd.errors import DwgError
from dwg.usd.files import check_output

SAMPLE_AVATAR = "sample_avatar.usdz"
SAMPLE_MOTION = "sample_motion.npz"
NAMED_COLOURS = {"white": (1.0, 1.0, 1.0), "black": (0.0, 0.0, 0.0), "grey": (0.5, 0.5, 0.5),
                 "gray": (0.5, 0.5, 0.5), "green": (0.0, 1.0, 0.0), "blue": (0.0, 0.0, 1.0)}


class PlayError(DwgError):
    """A command-line option is unusable (the message names it and the fix)."""


# Bounds on the options, checked before anything is allocated: a frame is size^2 pixels of float
# accumulators; onnxruntime starts one OS thread per --threads; a chunk poses that many frames at once.
MAX_SIZE = 4096
MAX_THREADS = 256
MAX_CHUNK = 256


def _bounded(name, value, lo, hi, what):
    if value is not None and not lo <= value <= hi:
        raise PlayError(f"{name}: {value} is out of range; {what} ({lo}..{hi})")


def check_options(args) -> None:
    """Refuse options out of range before any file is read or memory is allocated."""
    if args.size <= 0 or args.size % 2:
        raise PlayError(f"--size: {args.size} must be a positive even number of pixels")
    _bounded("--size", args.size, 2, MAX_SIZE, "pass an even frame size in pixels")
    for name, fps in (("--fps", args.fps), ("--motion-fps", args.motion_fps)):
        if fps is not None and not (np.isfinite(fps) and MIN_FPS <= fps <= MAX_FPS):
            raise PlayError(f"{name}: {fps} is not a frame rate in {MIN_FPS:g}..{MAX_FPS:g}; pass e.g. 30")
    _bounded("--chunk", args.chunk, 1, MAX_CHUNK, "pass the frames posed per graph call")
    if args.max_frames is not None and args.max_frames <= 0:
        raise PlayError(f"--max-frames: {args.max_frames} must be a positive number of frames")
    _bounded("--threads", args.threads, 1, MAX_THREADS, "pass a thread count (or leave it out)")
    if args.person is not None and not 0 <= args.person < 1000:
        raise PlayError(f"--person: {args.person} is not a person index; pass 0, 1, ...")
    outputs = [(f, p) for f, p in (("-o/--output", args.output), ("--png-dir", args.png_dir)) if p]
    for field, p in outputs:
        check_output(p, field=field, folder=field == "--png-dir",
                     inputs=[q for q in (args.avatar, args.motion, args.background) if q and os.path.exists(q)]
                     + [q for f, q in outputs if f != field], error=PlayError)


def sample_paths() -> tuple[str, str]:
    base = resources.files("dwg.runtime.data")
    return str(base / SAMPLE_AVATAR), str(base / SAMPLE_MOTION)


def parse_background(value: str, size: int):
    """A colour (name, #rrggbb, or r,g,b in 0..1 or 0..255) -> ((3,), None); an image path -> (None, (H, W, 3))."""
    v = value.strip().lower()
    if v in NAMED_COLOURS:
        return np.array(NAMED_COLOURS[v]), None
    if v.startswith("#") and len(v) == 7:
        try:
            return np.array([int(v[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0, None
        except ValueError:
            pass
    if "," in v:
        try:
            c = np.array([float(x) for x in v.split(",")])
        except ValueError:
            c = np.zeros(0)
        if c.shape == (3,) and np.isfinite(c).all() and c.min() >= 0:
            return (c / 255.0 if c.max() > 1 else c), None
        raise PlayError(f"--background: {value!r} is not r,g,b; use e.g. 1,1,1 or 255,255,255")
    if os.path.isfile(value):
        import cv2

        from dwg.runtime.imageheader import check_image_size
        check_image_size(value, "--background", PlayError)
        img = cv2.imread(value, cv2.IMREAD_COLOR)
        if img is None:
            raise PlayError(f"{value}: --background: not a readable image; pass a PNG/JPEG or a colour")
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
        return None, img[..., ::-1].astype(np.float32) / 255.0
    raise PlayError(f"--background: {value!r} is neither a colour (white, #rrggbb, r,g,b) nor an image file")


def camera_path(kind: str, avatar, num_frames: int, size: int, anchor=None):
    """--camera front|orbit|follow as the player's ``cameras`` argument (dwg.runtime.player),
    anchored where the clip puts the body (``player.motion_anchor``)."""
    if kind == "front":
        return player.front_cameras(avatar, size, anchor=anchor)
    if kind == "orbit":
        return player.circling_cameras(avatar, num_frames, size, anchor=anchor)
    return player.following_camera(avatar, size, anchor=anchor)


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dwg-play", description="Render a dwg avatar driven by an SMPL-X motion to video.")
    p.add_argument("avatar", nargs="?", help="avatar .usdz (from dwg-export or dwg-train)")
    p.add_argument("motion", nargs="?", help="motion: AMASS or SMPL-X keys .npz, Motion-X or TalkSHOW .npy, "
                   "AIST++/3DPW/TalkSHOW .pkl, TRAM hps_track_<k>.npy")
    p.add_argument("-o", "--output", help="output .mp4 (H.264)")
    p.add_argument("--size", type=int, default=512, help="frame width and height in pixels (even)")
    p.add_argument("--fps", type=float, default=30.0, help="output frame rate; the motion is resampled to it")
    p.add_argument("--motion-fps", type=float, default=None, help="frame rate of a motion file that has none (Motion-X, TRAM)")
    p.add_argument("--person", type=int, default=None, help="which person of a 3DPW sequence (default 0)")
    p.add_argument("--motion-frame", choices=("world", "camera"), default=None,
                   help="TRAM tracks: the SLAM world (default when camera.npy is there) or the camera frame")
    p.add_argument("--camera", choices=("front", "orbit", "follow"), default="front")
    p.add_argument("--background", default="white", help="colour (white, #rrggbb, r,g,b) or an image file")
    p.add_argument("--png-dir", default=None, help="also/instead write frame_NNNNNN.png into this new folder")
    p.add_argument("--sample", action="store_true", help="play the built-in sample avatar and motion")
    p.add_argument("--chunk", type=int, default=8, help="frames posed per graph call")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def play(args, out=sys.stderr) -> dict:
    """Run the player for parsed ``args``; return per-stage seconds and the frame count."""
    from dwg.runtime.avatar import Avatar

    if args.sample:
        s_avatar, s_motion = sample_paths()
        args.avatar = args.avatar or s_avatar
        args.motion = args.motion or s_motion
    if not args.avatar or not args.motion:
        raise PlayError("AVATAR and MOTION: both are needed (or pass --sample)")
    if not args.output and not args.png_dir:
        raise PlayError("-o/--output: give an .mp4 path (or --png-dir)")
    check_options(args)
    t = time.perf_counter()
    motion = resample(load_motion(args.motion, fps=args.motion_fps, person=args.person, frame=args.motion_frame),
                      args.fps)
    parse = time.perf_counter() - t
    colour, image = parse_background(args.background, args.size)
    avatar = Avatar.load(args.avatar, threads=args.threads)
    n = motion.num_frames if args.max_frames is None else min(motion.num_frames, args.max_frames)
    backgrounds = colour if image is None else itertools.repeat(image)
    notes = list(motion.notes)
    if motion.hands == "relative" and avatar.hand_mean is None:
        notes.append("hands: the motion's hand poses are relative to the SMPL-X hand mean, which this avatar "
                     "does not carry; they play without it")
    for note in notes:
        print(f"dwg-play: note: {note}", file=out)

    cameras = camera_path(args.camera, avatar, n, args.size, anchor=player.motion_anchor(avatar, motion))

    inputs = [args.avatar, args.motion] + ([args.background] if image is not None else [])
    sinks = []
    try:  # player.play aborts the sinks on any error; until it has them, this does
        if args.output:
            sinks.append(Mp4Writer(args.output, args.size, args.size, args.fps, inputs=inputs + [args.png_dir]))
        if args.png_dir:
            sinks.append(PngWriter(args.png_dir, inputs=inputs + [args.output]))
        from tqdm import tqdm
        bar = tqdm(total=n, unit="frame", file=out, disable=args.quiet, desc="dwg-play")
    except BaseException:
        for s in sinks:
            s.abort()
        raise
    stats = player.play(avatar, motion, cameras, backgrounds, sinks, chunk=args.chunk, max_frames=n,
                        on_frame=lambda i: bar.update(1))
    bar.close()
    return {"motion parse": parse, **stats}


def main(argv=None) -> int:
    """``dwg-play``: exit 0, or 2 with one line for bad input (see :func:`dwg.usd.cli.run_cli`)."""
    return run_cli("dwg-play", lambda a: play(build_parser().parse_args(a)) and None, argv)


if __name__ == "__main__":
    sys.exit(main())

"""``dwg-play``: render an avatar driven by a motion file to an H.264 mp4 (or PNGs) on the CPU.

    dwg-play AVATAR.usdz MOTION -o out.mp4 [--size 512] [--fps 30] [--camera front|orbit|follow|face]
             [--background white|#rrggbb|r,g,b|IMAGE] [--png-dir DIR] [--motion-fps F] [--sample]
             [--person N] [--motion-frame world|camera] [--betas B0,B1,... [--betas-to C0,C1,...]]
    dwg-play --scene scene.ply --avatar A.usdz MOTION [--place x,y,z,yaw,scale] [--avatar B.usdz MOTION2 ...]
             [--ground auto] [--scene-up -y] [--scene-scale S] [--camera orbit|follow|camera_path.json] -o out.mp4

Several avatars (``--avatar``, each with its own motion and the ``--place`` after it) play together,
with or without a 3DGS scene, in one depth-sorted splat (``dwg.runtime.scene``).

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
SCENE_UPS = ("y", "-y", "z", "-z", "x", "-x")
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


CAMERAS = ("front", "orbit", "follow", "face")


def camera_path(kind: str, avatar, num_frames: int, size: int, anchor=None):
    """--camera front|orbit|follow|face as the player's ``cameras`` argument (dwg.runtime.player),
    anchored where the clip puts the body (``player.motion_anchor``)."""
    if kind == "front":
        return player.front_cameras(avatar, size, anchor=anchor)
    if kind == "orbit":
        return player.circling_cameras(avatar, num_frames, size, anchor=anchor)
    if kind == "face":
        return player.face_camera(size)
    return player.following_camera(avatar, size, anchor=anchor)


def camera_option(value: str) -> str:
    """--camera: a camera name, or a nerfstudio camera_path.json."""
    if value in CAMERAS or value.lower().endswith(".json"):
        return value
    raise argparse.ArgumentTypeError(f"{value!r}: use {', '.join(CAMERAS)} or a nerfstudio camera_path.json")


def motion_notes(avatar, motion) -> list:
    """What a player says once about playing ``motion`` on ``avatar``."""
    from dwg.runtime.avatar import expression_note

    notes = list(motion.notes)
    if motion.hands == "relative" and avatar.hand_mean is None:
        notes.append("hands: the motion's hand poses are relative to the SMPL-X hand mean, which this avatar "
                     "does not carry; they play without it")
    note = expression_note(avatar.asset, motion)
    return notes + ([note] if note else [])


class _AddAvatar(argparse.Action):
    """--avatar A.usdz MOTION: one more avatar of the scene; a --place after it places it."""

    def __call__(self, parser, namespace, values, option_string=None):
        namespace.avatars = (namespace.avatars or []) + [{"avatar": values[0], "motion": values[1], "place": None}]


class _Place(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        if namespace.avatars:
            if namespace.avatars[-1]["place"] is not None:
                parser.error(f"--place {values}: the avatar before it is placed already; one --place per --avatar")
            namespace.avatars[-1]["place"] = values
        elif namespace.place is None:
            namespace.place = values  # the positional avatar's
        else:
            parser.error(f"--place {values}: give one --place after each --avatar")


def open_sinks(args, width: int, height: int, fps: float, n: int, out, inputs=()):
    """The -o mp4 and --png-dir sinks and a progress bar over ``n`` frames; neither output may be
    one of ``inputs`` or the other output."""
    inputs = [q for q in inputs if q]
    sinks = []
    try:  # player.play aborts the sinks on any error; until it has them, this does
        if args.output:
            sinks.append(Mp4Writer(args.output, width, height, fps, inputs=inputs + [args.png_dir]))
        if args.png_dir:
            sinks.append(PngWriter(args.png_dir, inputs=inputs + [args.output]))
        from tqdm import tqdm
        bar = tqdm(total=n, unit="frame", file=out, disable=args.quiet, desc="dwg-play")
    except BaseException:
        for s in sinks:
            s.abort()
        raise
    return sinks, bar


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="dwg-play", description="Render a dwg avatar driven by an SMPL-X motion to video.")
    p.add_argument("avatar", nargs="?", help="avatar .usdz (from dwg-export or dwg-train)")
    p.add_argument("motion", nargs="?", help="motion: AMASS or SMPL-X keys .npz, Motion-X or TalkSHOW .npy, "
                   "AIST++/3DPW/TalkSHOW .pkl, TRAM hps_track_<k>.npy")
    p.add_argument("-o", "--output", help="output .mp4 (H.264)")
    p.add_argument("--size", type=int, default=512, help="frame width and height in pixels (even)")
    p.add_argument("--fps", type=float, default=None,
                   help="output frame rate (default 30, or a camera path's); the motion is resampled to it")
    p.add_argument("--motion-fps", type=float, default=None, help="frame rate of a motion file that has none (Motion-X, TRAM)")
    p.add_argument("--person", type=int, default=None, help="which person of a 3DPW sequence (default 0)")
    p.add_argument("--motion-frame", choices=("world", "camera"), default=None,
                   help="TRAM tracks: the SLAM world (default when camera.npy is there) or the camera frame")
    p.add_argument("--camera", type=camera_option, default="front",
                   help="front, orbit, follow, face (frames the head) or a nerfstudio camera_path.json")
    p.add_argument("--background", default="white", help="colour (white, #rrggbb, r,g,b) or an image file")
    p.add_argument("--png-dir", default=None, help="also/instead write frame_NNNNNN.png into this new folder")
    p.add_argument("--sample", action="store_true", help="play the built-in sample avatar and motion")
    p.add_argument("--betas", default=None, metavar="B0,B1,...",
                   help="shape coefficients added to the avatar's own shape (shape editing); write "
                        "--betas=-1,2 when the list starts with a minus sign")
    p.add_argument("--betas-to", default=None, metavar="C0,C1,...",
                   help="with --betas: the shape at the last frame, interpolated linearly over the clip")
    p.add_argument("--chunk", type=int, default=8, help="frames posed per graph call")
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    s = p.add_argument_group("scenes and several avatars")
    s.add_argument("--scene", default=None, help="a 3DGS .ply scene (Inria layout, SH degree 0-3)")
    s.add_argument("--avatar", nargs=2, metavar=("AVATAR", "MOTION"), action=_AddAvatar, dest="avatars",
                   default=None, help="one more avatar and its motion (repeat for more)")
    s.add_argument("--place", action=_Place, default=None, metavar="X,Y,Z[,YAW[,SCALE]]",
                   help="where the avatar before it stands in the scene: metres, yaw degrees about +Y, scale")
    s.add_argument("--people", action="store_true",
                   help="every person of a several-person sequence (3DPW) plays, each with its --avatar")
    s.add_argument("--ground", choices=("none", "auto"), default="none",
                   help="auto: stand each avatar on the scene's floor below it")
    s.add_argument("--scene-up", choices=SCENE_UPS, default="-y",
                   help="the scene file's up axis (COLMAP-framed scenes: -y)")
    s.add_argument("--scene-scale", type=float, default=1.0, help="metres per scene unit")
    return p


def parse_betas(value: str, flag: str, limit: int) -> np.ndarray:
    """``b0,b1,...`` -> (B,) float32; PlayError naming ``flag`` unless 1 <= B <= ``limit``, all finite."""
    try:
        b = np.array([float(v) for v in value.split(",")], np.float32)
    except ValueError:
        raise PlayError(f"{flag}: {value!r} is not a comma-separated list of numbers") from None
    if not np.isfinite(b).all():
        raise PlayError(f"{flag}: {value!r} holds a non-finite number")
    if b.size > limit:
        raise PlayError(f"{flag}: {b.size} coefficients given, the avatar carries {limit} shape blend shapes")
    return b


def betas_path(start: str | None, end: str | None, num_frames: int, limit: int):
    """--betas / --betas-to as the player's ``betas``: None, (B,), or frame -> (B,) interpolated linearly."""
    if start is None:
        if end is not None:
            raise PlayError("--betas-to: give --betas too (the shape at the first frame)")
        return None
    b0 = parse_betas(start, "--betas", limit)
    if end is None:
        return b0
    b1 = parse_betas(end, "--betas-to", limit)
    width = max(b0.size, b1.size)
    b0, b1 = (np.pad(b, (0, width - b.size)) for b in (b0, b1))
    return lambda i: b0 + (b1 - b0) * (i / max(1, num_frames - 1))


def play(args, out=sys.stderr) -> dict:
    """Run the player for parsed ``args``; return per-stage seconds and the frame count."""
    from dwg.runtime.splat import start_compiling

    start_compiling()  # on a fresh install, numba compiles while the avatar loads
    from dwg.runtime.avatar import Avatar

    if args.fps is not None and (not np.isfinite(args.fps) or args.fps <= 0):
        raise PlayError(f"--fps: {args.fps} must be a positive number")
    if args.scene or args.avatars or args.people or args.camera.lower().endswith(".json"):
        return play_scene(args, out)
    if args.fps is None:
        args.fps = 30.0
    if args.place is not None or args.ground != "none":
        raise PlayError("--place/--ground: they place avatars in a scene; add --scene (or --avatar)")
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
    for note in motion_notes(avatar, motion):
        print(f"dwg-play: note: {note}", file=out)

    cameras = camera_path(args.camera, avatar, n, args.size, anchor=player.motion_anchor(avatar, motion))
    betas = betas_path(args.betas, args.betas_to, n, avatar.num_shapes)

    inputs = [args.avatar, args.motion] + ([args.background] if image is not None else [])
    sinks, bar = open_sinks(args, args.size, args.size, args.fps, n, out, inputs)
    # Posing one chunk ahead and encoding on their own threads: 6 of 6 interleaved runs faster than
    # the sequential loop on this project's 2-core machine once posing got cheap (sample 22-24 ->
    # 25-26 fps, 100k 16-18 -> 18.5-20 at 512, quiet); the frames are the same either way.
    stats = player.play(avatar, motion, cameras, backgrounds, sinks, chunk=args.chunk, max_frames=n,
                        on_frame=lambda i: bar.update(1), betas=betas, pose_ahead=1, encode_ahead=2)
    bar.close()
    return {"motion parse": parse, **stats}


def parse_place(value: str | None):
    """--place x,y,z[,yaw[,scale]] -> dwg.runtime.scene.Placement (yaw in degrees about +Y)."""
    from dwg.runtime.scene import Placement

    if value is None:
        return Placement()
    try:
        v = [float(x) for x in value.split(",")]
    except ValueError:
        v = []
    if not 3 <= len(v) <= 5 or not np.isfinite(v).all() or (len(v) == 5 and v[4] <= 0):
        raise PlayError(f"--place: {value!r} is not x,y,z[,yaw[,scale]]; use e.g. 0,0,1.5,90,1 (metres, degrees, "
                        "a positive scale)")
    return Placement(tuple(v[:3]), v[3] if len(v) > 3 else 0.0, v[4] if len(v) > 4 else 1.0)


def _scene_cloud(args):
    from dwg.runtime.ply import read_ply
    from dwg.runtime.readers.world import UP_ROTATIONS

    if not np.isfinite(args.scene_scale) or args.scene_scale <= 0:
        raise PlayError(f"--scene-scale: {args.scene_scale} must be a positive number of metres per scene unit")
    rotation = UP_ROTATIONS[args.scene_up]
    if not args.scene:
        return None, rotation
    return read_ply(args.scene).transformed(rotation, args.scene_scale), rotation


def play_scene(args, out=sys.stderr) -> dict:
    """Run the scene player for parsed ``args`` (--scene/--avatar/--place, dwg.runtime.scene); return
    per-stage seconds."""
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.scene import Scene, scene_cameras

    entries = list(args.avatars or [])
    if args.avatar or args.motion:
        if not (args.avatar and args.motion):
            raise PlayError("AVATAR and MOTION: both are needed for the positional avatar")
        entries.insert(0, {"avatar": args.avatar, "motion": args.motion, "place": args.place})
    elif args.place is not None:
        raise PlayError("--place: give it after the --avatar it places")
    if not args.output and not args.png_dir:
        raise PlayError("-o/--output: give an .mp4 path (or --png-dir)")
    for flag, value in (("--size", args.size), ("--chunk", args.chunk)):
        if value <= 0:
            raise PlayError(f"{flag}: {value} must be positive")
    if args.size % 2:
        raise PlayError(f"--size: {args.size} must be a positive even number of pixels")
    if args.max_frames is not None and args.max_frames <= 0:
        raise PlayError(f"--max-frames: {args.max_frames} must be a positive number of frames")
    if args.camera == "face" and not entries:
        raise PlayError("--camera face: frames an avatar's head; add --avatar")
    check_options(args)
    t = time.perf_counter()
    cloud, rotation = _scene_cloud(args)
    path = None
    if args.camera.lower().endswith(".json"):
        from dwg.runtime.camera_path import read_camera_path
        path = read_camera_path(args.camera, rotation, args.scene_scale)
    fps = args.fps if args.fps is not None else (30.0 if path is None else path.fps)
    scene = Scene(cloud)
    if args.people and args.person is not None:
        raise PlayError("--people/--person: --people plays every person of a sequence; leave out --person")
    for e in entries:
        placement = parse_place(e["place"])
        if args.people:
            from dwg.runtime.readers import load_people
            motions = load_people(e["motion"], fps=args.motion_fps)
        else:
            motions = [load_motion(e["motion"], fps=args.motion_fps, person=args.person, frame=args.motion_frame)]
        avatar = Avatar.load(e["avatar"], threads=args.threads)
        for motion in motions:
            motion = resample(motion, fps)
            for note in motion_notes(avatar, motion):
                print(f"dwg-play: note: avatar {len(scene.members)}: {note}", file=out)
            scene.add(avatar, motion, placement)
    if args.ground == "auto":
        scene.ground()
    parse = time.perf_counter() - t

    if path is not None:
        cameras, (W, H) = path.cameras, (path.cameras[0].width, path.cameras[0].height)
        n = len(cameras)
    else:
        W = H = args.size
        n = scene.num_frames if entries else 1
        if args.camera == "face":
            from dwg.runtime.player import face_camera
            face = face_camera(args.size)
            cameras = lambda frame, joints: face(frame, joints[0])  # noqa: E731 (the first avatar's face)
        else:
            cameras = scene_cameras(scene, args.camera, args.size, n)
    if args.max_frames is not None:
        n = min(n, args.max_frames)
    colour, image = parse_background(args.background, max(W, H))
    if image is not None and image.shape[:2] != (H, W):
        import cv2
        image = cv2.resize(image, (W, H), interpolation=cv2.INTER_AREA)
    backgrounds = colour if image is None else itertools.repeat(image)
    inputs = [e["avatar"] for e in entries] + [e["motion"] for e in entries] + [args.scene]
    inputs += [args.camera] if path is not None else []
    inputs += [args.background] if image is not None else []
    sinks, bar = open_sinks(args, W, H, fps, n, out, inputs)
    stats = scene.play(cameras, backgrounds, sinks, chunk=args.chunk, max_frames=n, num_frames=n,
                       on_frame=lambda i: bar.update(1))
    bar.close()
    return {"scene and motion parse": parse, **stats}


def _attach_values(argv):
    """``--place -1,0,2`` as ``--place=-1,0,2``: argparse takes a value that starts with '-' (and is
    not one number) for an option."""
    out, it = [], iter(argv)
    for tok in it:
        nxt = next(it, None) if tok == "--place" else None
        out.append(tok if nxt is None else f"{tok}={nxt}")
    return out


def main(argv=None) -> int:
    """``dwg-play``: exit 0, or 2 with one line for bad input (see :func:`dwg.usd.cli.run_cli`)."""
    return run_cli("dwg-play", lambda a: play(build_parser().parse_args(
        _attach_values(sys.argv[1:] if a is None else list(a)))) and None, argv)


if __name__ == "__main__":
    sys.exit(main())

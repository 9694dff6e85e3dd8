"""``dwg-play --scene/--avatar``: the options of several avatars in a 3DGS scene, turned into a
:class:`dwg.runtime.scene.Scene` and played into the same sinks as one avatar (``dwg.runtime.play``
parses; this checks the scene options and builds the scene)."""
from __future__ import annotations

import itertools
import sys
import time

import numpy as np

from dwg.runtime.motion import load_motion, resample
from dwg.runtime.play import PlayError, motion_notes, open_sinks, parse_background
from dwg.runtime.scene import Placement, Scene, scene_cameras


def parse_place(value: str | None) -> Placement:
    """--place x,y,z[,yaw[,scale]] -> Placement (yaw in degrees about +Y)."""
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
    """Run the scene player for parsed ``args`` (see ``dwg.runtime.play``); return per-stage seconds."""
    from dwg.runtime.avatar import Avatar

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
    t = time.perf_counter()
    cloud, rotation = _scene_cloud(args)
    path = None
    if args.camera.lower().endswith(".json"):
        from dwg.runtime.camera_path import read_camera_path
        path = read_camera_path(args.camera, rotation, args.scene_scale)
    fps = args.fps if args.fps is not None else (30.0 if path is None else path.fps)
    scene = Scene(cloud)
    for i, e in enumerate(entries):
        placement = parse_place(e["place"])
        motion = resample(load_motion(e["motion"], fps=args.motion_fps, person=args.person, frame=args.motion_frame),
                          fps)
        avatar = Avatar.load(e["avatar"], threads=args.threads)
        for note in motion_notes(avatar, motion):
            print(f"dwg-play: note: avatar {i}: {note}", file=out)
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
    sinks, bar = open_sinks(args, W, H, fps, n, out)
    stats = scene.play(cameras, backgrounds, sinks, chunk=args.chunk, max_frames=n, num_frames=n,
                       on_frame=lambda i: bar.update(1))
    bar.close()
    return {"scene and motion parse": parse, **stats}

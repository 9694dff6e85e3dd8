"""Avatars in a 3DGS scene (CPU, no torch), through the scene API (dwg.runtime.scene).

    .venv/bin/python benchmarks/scene.py [--frames 4] [--sizes 512,1024] [--scene 1000000] [--avatar 100000]

A synthetic room of --scene Gaussians (SH degree 3: a checkered floor, two walls, bushes, one
in front of an avatar) with two
--avatar-Gaussian avatars (the sample's free Gaussians tiled up to that count, as benchmarks/play.py
does), each with its own placement, played for --frames frames at each size into an mp4. Prints
milliseconds per frame per stage (pose: both avatars' graphs; merge: placing the posed Gaussians into
the merged arrays; splat: one depth-sorted splat of everything; encode) and fps, next to the
reference merge (np.concatenate of the scene and the posed avatars every frame, the authors' way).
Also writes benchmarks/figures/scene_two_avatars.png (the first 512 frame).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
FPS = 30.0


def synthetic_room(n: int, seed: int = 0):
    """A room of about ``n`` Gaussians, Y up, metres: floor at y = 0 (8 x 8 m), back and left walls, bushes."""
    from dwg.runtime.gaussians import GaussianCloud

    rng = np.random.default_rng(seed)
    n_floor, n_wall = int(0.6 * n), int(0.12 * n)
    n_bush = n - n_floor - 2 * n_wall
    fx, fz = rng.uniform(-4, 4, n_floor), rng.uniform(-4, 4, n_floor)
    floor = np.c_[fx, rng.normal(0, 0.002, n_floor), fz]
    check = (np.floor(fx / 0.5) + np.floor(fz / 0.5)) % 2
    floor_rgb = np.where(check[:, None] > 0, [0.85, 0.8, 0.7], [0.45, 0.35, 0.3])
    back = np.c_[rng.uniform(-4, 4, n_wall), rng.uniform(0, 3, n_wall), np.full(n_wall, -3.0)]
    left = np.c_[np.full(n_wall, -3.5), rng.uniform(0, 3, n_wall), rng.uniform(-4, 4, n_wall)]
    wall_rgb = np.r_[np.tile([0.55, 0.65, 0.8], (n_wall, 1)), np.tile([0.8, 0.7, 0.55], (n_wall, 1))]
    wall_rgb = wall_rgb * (0.8 + 0.2 * np.r_[back[:, 1], left[:, 1]] / 3)[:, None]
    centres = np.array([[-2.5, 0.0, -2.4], [2.5, 0.0, -2.2], [-3.0, 0.0, 1.0], [0.9, -0.2, 1.4]])  # the last in front
    which = rng.integers(0, len(centres), n_bush)
    d = rng.normal(size=(n_bush, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    bush = centres[which] + d * (0.45 * rng.uniform(0.6, 1.0, (n_bush, 1))) * [1.0, 1.2, 1.0] + [0, 0.45, 0]
    bush_rgb = np.c_[0.15 + 0.1 * rng.random(n_bush), 0.45 + 0.25 * rng.random(n_bush), 0.15 * np.ones(n_bush)]
    means = np.concatenate([floor, back, left, bush]).astype(np.float32)
    rgb = np.concatenate([floor_rgb, wall_rgb, bush_rgb])
    sh = np.zeros((len(means), 16, 3), np.float32)
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814
    sh[:, 1:4] = rng.normal(0, 0.05, (len(means), 3, 3))  # a little view dependence
    size = np.where(np.arange(len(means)) < n_floor, 0.012, 0.02)[:, None]
    scales = np.repeat(size, 3, 1).astype(np.float32)
    scales[:n_floor, 1] = 0.002
    q = np.tile(np.float32([1, 0, 0, 0]), (len(means), 1))
    return GaussianCloud(means, q, scales, np.full(len(means), 0.95, np.float32), sh)


def make_scene(avatar_path, motion_path, n_scene, n_avatar):
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.motion import load_motion, resample
    from dwg.runtime.scene import Placement, Scene
    from dwg.usd import read_avatar
    from play import scaled_asset

    asset = read_avatar(avatar_path)
    if n_avatar > asset.num_free + asset.num_bound:
        asset = scaled_asset(asset, n_avatar)
    motion = resample(load_motion(motion_path), FPS)
    scene = Scene(synthetic_room(n_scene))
    scene.add(Avatar(asset), motion, Placement((-0.55, 2.0, 0.0), 25.0))
    late = dataclasses.replace(motion, **{k: np.roll(getattr(motion, k), motion.num_frames // 2, axis=0)
                                          for k in ("body_pose", "global_orient", "jaw_pose")})
    scene.add(Avatar(asset), late, Placement((0.6, 2.0, 0.4), -30.0, 0.95))
    scene.ground()
    return scene


def reference_merge(scene, posed, f):
    """The per-frame concatenation of the scene and the placed avatars (what the merged buffer replaces)."""
    c = scene.cloud
    parts = [(c.means, c.quats, c.scales)]
    from dwg.runtime.gaussians import quat_multiply
    for m, p in zip(scene.members, posed):
        parts.append((m.placement.apply(p.means[f]), quat_multiply(m.quat, p.quats[f]), p.scales[f] * m.placement.scale))
    return [np.concatenate([x[i] for x in parts]) for i in range(3)]


def main(argv=None):
    from dwg.runtime.play import sample_paths
    from dwg.runtime.scene import scene_cameras
    from dwg.runtime.video import Mp4Writer

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--sizes", default="512,1024")
    ap.add_argument("--scene", type=int, default=1_000_000)
    ap.add_argument("--avatar", type=int, default=100_000)
    ap.add_argument("--figure", default=os.path.join(ROOT, "benchmarks", "figures", "scene_two_avatars.png"))
    args = ap.parse_args(argv)
    a, m = sample_paths()
    t = time.perf_counter()
    scene = make_scene(a, m, args.scene, args.avatar)
    n_total = len(scene.merged()["means"])
    print(f"scene {len(scene.cloud)} Gaussians (SH 3) + 2 avatars x {scene.members[0].avatar.num_gaussians} "
          f"= {n_total}; built in {time.perf_counter() - t:.1f} s")
    # Warm the splat kernels (numba compiles or loads its cache once per process).
    list(scene.render_frames(scene_cameras(scene, "front", 64), max_frames=1))
    print(f"{'size':>5} {'pose':>8} {'merge':>8} {'ref merge':>10} {'splat':>8} {'encode':>8} {'fps':>6}  (ms/frame)")
    for size in (int(s) for s in args.sizes.split(",")):
        cams = scene_cameras(scene, "orbit", size, 120)
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            stats = scene.play(cams, sinks=[Mp4Writer(os.path.join(tmp, "o.mp4"), size, size, FPS)],
                               max_frames=args.frames)
            wall = time.perf_counter() - t
        posed = [scene.pose(i, np.arange(1)) for i in range(len(scene.members))]
        t = time.perf_counter()
        for _ in range(3):
            reference_merge(scene, posed, 0)
        ref = (time.perf_counter() - t) / 3
        n = stats["frames"]
        print(f"{size:>5} {1e3 * stats['pose'] / n:8.1f} {1e3 * stats['merge'] / n:8.1f} {1e3 * ref:10.1f} "
              f"{1e3 * stats['splat'] / n:8.1f} {1e3 * stats['encode'] / n:8.1f} {n / wall:6.2f}")
        if size == 512 and args.figure:
            import cv2
            frame = next(scene.render_frames(scene_cameras(scene, "front", 512), max_frames=1))
            os.makedirs(os.path.dirname(args.figure), exist_ok=True)
            cv2.imwrite(args.figure, frame[..., ::-1])
            print(f"wrote {os.path.relpath(args.figure, ROOT)}")


if __name__ == "__main__":
    main()

"""End-to-end player speed and memory (CPU, no torch).

    .venv/bin/python benchmarks/play.py [--frames 30] [--size 512] [--long 10000] [--threads N]

1. Per-stage milliseconds per frame and end-to-end fps at --size for the built-in sample avatar and
   for a 100k-Gaussian avatar (the sample's free Gaussians tiled with jitter up to 100k in all; the
   graphs are avatar-independent, so the same packed ONNX serves both).
2. Peak memory of a long motion (--long frames, looped sample motion) at 32x32 with a 4k-Gaussian
   subset of the sample, against a run 10x shorter: ru_maxrss of a fresh process for each, so a flat
   streaming player shows the same peak for both.
Also writes benchmarks/figures/play_frame.png (one 512x512 frame of the sample).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_clip(avatar_path, motion_path, frames, size, threads=None, png=None):
    from dwg.runtime.play import build_parser, play
    with tempfile.TemporaryDirectory() as tmp:
        argv = [avatar_path, motion_path, "-o", os.path.join(tmp, "o.mp4"), "--size", str(size),
                "--max-frames", str(frames), "--quiet"]
        if threads:
            argv += ["--threads", str(threads)]
        if png:
            argv += ["--png-dir", png]
        args = build_parser().parse_args(argv)
        t0 = time.perf_counter()
        stages = play(args, out=open(os.devnull, "w"))
        wall = time.perf_counter() - t0
    return wall, stages


def scaled_asset(asset, total, seed=0):
    """The sample with its free Gaussians tiled (and jittered 5 mm) up to ``total`` Gaussians."""
    rng = np.random.default_rng(seed)
    n_free = total - asset.num_bound
    idx = np.arange(n_free) % asset.num_free
    jitter = rng.normal(scale=0.005, size=(n_free, 3)).astype(np.float32)
    jitter[: asset.num_free] = 0
    return dataclasses.replace(
        asset, free_positions=asset.free_positions[idx] + jitter, free_orientations=asset.free_orientations[idx],
        free_scales=asset.free_scales[idx], free_opacities=asset.free_opacities[idx], free_sh=asset.free_sh[idx],
        free_joint_indices=asset.free_joint_indices[idx], free_joint_weights=asset.free_joint_weights[idx])


def subset_asset(asset, n_free, n_bound):
    f, b = slice(0, n_free), slice(0, n_bound)
    return dataclasses.replace(
        asset, free_positions=asset.free_positions[f], free_orientations=asset.free_orientations[f],
        free_scales=asset.free_scales[f], free_opacities=asset.free_opacities[f], free_sh=asset.free_sh[f],
        free_joint_indices=asset.free_joint_indices[f], free_joint_weights=asset.free_joint_weights[f],
        bound_positions=asset.bound_positions[b], bound_orientations=asset.bound_orientations[b],
        bound_scales=asset.bound_scales[b], bound_opacities=asset.bound_opacities[b], bound_sh=asset.bound_sh[b],
        bound_triangles=asset.bound_triangles[b], bound_barycentrics=asset.bound_barycentrics[b])


PEAK = """
import resource, sys, json
sys.argv = ["dwg-play"] + sys.argv[1:]
from dwg.runtime.play import build_parser, play
import os
stages = play(build_parser().parse_args(sys.argv[1:]), out=open(os.devnull, "w"))
print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "frames": stages["frames"]}))
"""


def peak_memory(avatar_path, motion_path, frames, tmp):
    out = os.path.join(tmp, f"long{frames}.mp4")
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", PEAK, avatar_path, motion_path, "-o", out, "--size", "32",
                          "--max-frames", str(frames), "--quiet"], capture_output=True, text=True, check=True)
    r = json.loads(res.stdout.strip().splitlines()[-1])
    r["wall_s"] = time.perf_counter() - t0
    return r


def report(name, wall, st):
    n = st["frames"]
    stages = ("motion parse", "deformation", "skinning", "splat", "encode")
    ms = {k: 1000 * st[k] / n for k in stages}
    other = 1000 * wall / n - sum(ms.values())
    cells = "  ".join(f"{k} {v:7.2f}" for k, v in ms.items())
    print(f"{name:<34} {n / wall:6.2f} fps | ms/frame: {cells}  other {other:6.2f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--long", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args()

    from dwg.runtime.motion import make_sample_motion
    from dwg.runtime.play import sample_paths
    from dwg.usd import read_avatar, write_avatar
    avatar_path, motion_path = sample_paths()
    asset = read_avatar(avatar_path)
    with tempfile.TemporaryDirectory() as tmp:
        big = os.path.join(tmp, "big.usdz")
        write_avatar(scaled_asset(asset, 100_000), big)
        small = os.path.join(tmp, "small.usdz")
        write_avatar(subset_asset(asset, 2000, 2000), small)
        long_motion = os.path.join(tmp, "long.npz")
        m = make_sample_motion()
        reps = a.long // len(m["global_orient"]) + 1
        np.savez(long_motion, **{k: np.tile(v, (reps, 1)) if v.ndim == 2 else v for k, v in m.items()})

        run_clip(avatar_path, motion_path, 2, 64)  # numba JIT cache and onnxruntime warm-up
        print(f"dwg-play at {a.size}x{a.size}, {a.frames} frames, threads={a.threads or 'default'} "
              f"(sample: {asset.num_free} free + {asset.num_bound} bound Gaussians)")
        wall, st = run_clip(avatar_path, motion_path, a.frames, a.size, a.threads)
        report(f"sample ({asset.num_free + asset.num_bound} Gaussians)", wall, st)
        wall, st = run_clip(big, motion_path, a.frames, a.size, a.threads)
        report("100k Gaussians", wall, st)
        # The README frame from its own, untimed run: PNG writes would count as encode time above.
        fig = os.path.join(tmp, "png")
        run_clip(avatar_path, motion_path, min(46, a.frames), a.size, a.threads, png=fig)
        os.makedirs(os.path.join(ROOT, "benchmarks", "figures"), exist_ok=True)
        import shutil
        shutil.copy(os.path.join(fig, f"frame_{min(45, a.frames - 1):06d}.png"),
                    os.path.join(ROOT, "benchmarks", "figures", "play_frame.png"))

        short = peak_memory(small, long_motion, max(1, a.long // 10), tmp)
        long = peak_memory(small, long_motion, a.long, tmp)
        print(f"peak memory (ru_maxrss, 32x32, 4k Gaussians): {short['frames']} frames {short['peak_rss_mb']:.0f} MB "
              f"({short['wall_s']:.0f} s), {long['frames']} frames {long['peak_rss_mb']:.0f} MB ({long['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()

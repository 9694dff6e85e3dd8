"""End-to-end player speed and memory (CPU, no torch), through the player API (dwg.runtime.player).

    .venv/bin/python benchmarks/play.py [--frames 30] [--size 512] [--long 10000] [--threads N]
                                        [--baseline 011805a]

0. First frame: seconds from starting ``dwg-play --sample --max-frames 1`` in a fresh process to
   its exit with the frame written, with NUMBA_CACHE_DIR an empty folder (a fresh install: numba
   compiles every kernel) and again with that cache filled.

1. Per-stage milliseconds per frame and end-to-end fps at --size for the built-in sample avatar and
   for a 100k-Gaussian avatar (the sample's free Gaussians tiled with jitter up to 100k in all; the
   graphs are avatar-independent, so the same packed ONNX serves both).
2. Peak memory of a long motion (--long frames, looped sample motion) at 32x32 with a 4k-Gaussian
   subset of the sample, against a run 10x shorter: ru_maxrss of a fresh process for each, so a flat
   streaming player shows the same peak for both.
Each row gives fps over the whole clip (motion parse and avatar load included) and the steady
rate after the first frame (frames written after it over the time to the last). Rows of 1.:
"threaded" is play() as dwg-play runs it (posing ahead on a worker thread, sinks on
theirs), "sequential" the same kernels with pose_ahead=0, encode_ahead=0 (the loop before the
pipeline), and with --baseline REV "sequential @REV" also swaps in that revision's splat kernels
(benchmarks/splat.py baseline_kernels): the code of REV, in the same run.
Also writes benchmarks/figures/play_frame.png (one 512x512 frame of the sample).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
import types

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FPS = 30.0  # dwg-play's default output rate


def run_clip(avatar_path, motion_path, frames, size, threads=None, png=None, pipeline=True):
    """dwg-play's work through the player API: read the motion and avatar, play to an mp4 (and PNGs)."""
    from dwg.runtime import player
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.motion import load_motion, resample
    from dwg.runtime.video import Mp4Writer, PngWriter
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        motion = resample(load_motion(motion_path), FPS)
        parse = time.perf_counter() - t0
        avatar = Avatar.load(avatar_path, threads=threads)
        sinks = [Mp4Writer(os.path.join(tmp, "o.mp4"), size, size, FPS)] + ([PngWriter(png)] if png else [])
        ahead = {"pose_ahead": 1, "encode_ahead": 2} if pipeline else {"pose_ahead": 0, "encode_ahead": 0}
        written = []
        stages = player.play(avatar, motion, player.front_cameras(avatar, size), player.WHITE, sinks,
                             max_frames=frames, on_frame=lambda i: written.append(time.perf_counter()), **ahead)
        wall = time.perf_counter() - t0
    stages["motion parse"] = parse
    # Steady rate: frames after the first over the time between the first and the last written.
    stages["steady fps"] = (len(written) - 1) / (written[-1] - written[0]) if len(written) > 1 else float("nan")
    return wall, stages


def _take(gaussians, index):
    """The same kind of Gaussians with every per-Gaussian array indexed by ``index``."""
    return dataclasses.replace(gaussians, **{f.name: getattr(gaussians, f.name)[index]
                                             for f in dataclasses.fields(gaussians)})


def scaled_asset(asset, total, seed=0):
    """The sample with its free Gaussians tiled (and jittered 5 mm) up to ``total`` Gaussians."""
    rng = np.random.default_rng(seed)
    n_free = total - asset.num_bound
    idx = np.arange(n_free) % asset.num_free
    jitter = rng.normal(scale=0.005, size=(n_free, 3)).astype(np.float32)
    jitter[: asset.num_free] = 0
    free = _take(asset.free, idx)
    free.positions = free.positions + jitter
    return dataclasses.replace(asset, free=free)


def subset_asset(asset, n_free, n_bound):
    return dataclasses.replace(asset, free=_take(asset.free, slice(0, n_free)),
                               bound=_take(asset.bound, slice(0, n_bound)))


PEAK = """
import importlib.util, json, resource, sys
spec = importlib.util.spec_from_file_location("bench_play", sys.argv[1])
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
_, stages = bench.run_clip(sys.argv[2], sys.argv[3], int(sys.argv[4]), 32)
print(json.dumps({"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "frames": stages["frames"]}))
"""


def peak_memory(avatar_path, motion_path, frames):
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", PEAK, os.path.abspath(__file__), avatar_path, motion_path, str(frames)],
                         capture_output=True, text=True, check=True)
    r = json.loads(res.stdout.strip().splitlines()[-1])
    r["wall_s"] = time.perf_counter() - t0
    return r


@contextlib.contextmanager
def splat_kernels(module):
    """dwg.runtime.splat.splat runs ``module``'s kernels inside the block (None: today's)."""
    key = "dwg.runtime.splat._kernels"
    if module is None:
        yield
        return
    import dwg.runtime.splat._kernels  # noqa: F401
    old, module = module, types.SimpleNamespace(**vars(module))  # adapted below to today's splat()
    if not hasattr(old, "Bins"):
        # Revisions before the regrouping binning: bin_splats returned (offsets, ids), which their
        # composite_splats took as two arguments; today's splat() passes the one result on.
        module.composite_splats = lambda prep, bins: old.composite_splats(prep, *bins)
    if not hasattr(old, "thread_scratch"):
        # Revisions before the per-thread buffers: the stages took no scratch and allocated afresh.
        module.thread_scratch = lambda: None
        module.prepare_splats = lambda *args, scratch=None, **kwargs: old.prepare_splats(*args, **kwargs)
        module.bin_splats = lambda prep, scratch=None: old.bin_splats(prep)
    if not hasattr(old, "to_rgb8"):
        # Revisions before the numba uint8 conversion: the frame was converted by numpy.
        module.to_rgb8 = lambda rgba, image=None: (np.clip(
            rgba[..., :3] if image is None else rgba[..., :3] + (1.0 - rgba[..., 3:4]) * image, 0.0, 1.0)
            * 255.0 + 0.5).astype(np.uint8)
    saved = sys.modules[key]
    sys.modules[key] = module
    try:
        yield
    finally:
        sys.modules[key] = saved


def first_frame(cache_dir):
    """Seconds for ``dwg-play --sample`` to write one frame in a fresh process with this numba cache."""
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dwg.runtime.play", "--sample", "-o", os.path.join(tmp, "o.mp4"),
                        "--max-frames", "1", "--quiet"], env=env, check=True, capture_output=True)
        return time.perf_counter() - t0


def report(name, wall, st):
    n = st["frames"]
    stages = ("motion parse", "deformation", "skinning", "splat", "encode")
    ms = {k: 1000 * st[k] / n for k in stages}
    other = 1000 * wall / n - sum(ms.values())
    cells = "  ".join(f"{k} {v:7.2f}" for k, v in ms.items())
    print(f"{name:<48} {n / wall:6.2f} fps ({st['steady fps']:6.2f} after the first frame) | ms/frame: {cells}  "
          f"other {other:6.2f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--long", type=int, default=10000)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also play with this git revision's splat kernels")
    a = ap.parse_args()

    with tempfile.TemporaryDirectory() as cache:
        cold = first_frame(cache)
        warm = first_frame(cache)
    print(f"first frame (dwg-play --sample --max-frames 1, fresh process): {cold:.1f} s with an empty numba cache, "
          f"{warm:.1f} s with it filled")
    base = None
    if a.baseline:
        import importlib.util
        spec = importlib.util.spec_from_file_location("bench_splat", os.path.join(ROOT, "benchmarks", "splat.py"))
        bench_splat = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench_splat)
        base = bench_splat.baseline_kernels(a.baseline)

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
        with splat_kernels(base):
            if base is not None:
                run_clip(avatar_path, motion_path, 2, 64, pipeline=False)
        print(f"dwg-play (player API) at {a.size}x{a.size}, {a.frames} frames, threads={a.threads or 'default'} "
              f"(sample: {asset.num_free} free + {asset.num_bound} bound Gaussians)")
        variants = [("threaded", None, True), ("sequential", None, False)]
        if base is not None:
            variants.append((f"sequential @{a.baseline}", base, False))
        for label, path in ((f"sample ({asset.num_free + asset.num_bound} Gaussians)", avatar_path),
                            ("100k Gaussians", big)):
            for how, kernels, pipeline in variants:
                with splat_kernels(kernels):
                    wall, st = run_clip(path, motion_path, a.frames, a.size, a.threads, pipeline=pipeline)
                report(f"{label}, {how}", wall, st)
        # The README frame from its own, untimed run: PNG writes would count as encode time above.
        fig = os.path.join(tmp, "png")
        run_clip(avatar_path, motion_path, min(46, a.frames), a.size, a.threads, png=fig)
        os.makedirs(os.path.join(ROOT, "benchmarks", "figures"), exist_ok=True)
        import shutil
        shutil.copy(os.path.join(fig, f"frame_{min(45, a.frames - 1):06d}.png"),
                    os.path.join(ROOT, "benchmarks", "figures", "play_frame.png"))

        short = peak_memory(small, long_motion, max(1, a.long // 10))
        long = peak_memory(small, long_motion, a.long)
        print(f"peak memory (ru_maxrss, 32x32, 4k Gaussians): {short['frames']} frames {short['peak_rss_mb']:.0f} MB "
              f"({short['wall_s']:.0f} s), {long['frames']} frames {long['peak_rss_mb']:.0f} MB ({long['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()

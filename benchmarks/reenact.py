"""dwg-reenact speed per stage at 1280x720 with a 100k-Gaussian avatar (CPU, no torch).

    .venv/bin/python benchmarks/reenact.py [--frames 16] [--size 1280x720] [--gaussians 100000]
                                           [--repeat 3] [--baseline REV]

Makes a synthetic clip (textured background, the sample avatar walking across it, AAC audio) and a
clean plate, then runs dwg-reenact's work (dwg.runtime.reenact.cli.run): with --background (with
decode and encode on their own threads, and with --ahead 0, all on one thread), and self-contained
(static camera: two passes, the silhouette from the template body mesh the asset carries). With
--baseline REV, also the same --background run with git revision REV's dwg (its usd/ and runtime/
exported to a temporary folder, run in a child process on the same files, its runs interleaved
with ours). --repeat: rounds of all variants, the fastest run of each shown.

Prints fps and ms per frame per stage: decode, pose (deformation + skinning), splat, removal,
composite, encode; each is the seconds its thread was busy in that stage, so with threads the
stages overlap and their sum exceeds the wall time per frame (printed beside it); cpu is the
process's CPU time per frame, all threads (the work done, which the load changes less than the
wall time). Also writes benchmarks/figures/reenact_before_after.png (a frame of the e2e test's
scene: source | reenacted).
"""
from __future__ import annotations

import argparse
import argparse as _ap
import importlib.util
import os
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

ROOT = Path(__file__).parents[1]


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make_inputs(tmp, W, H, n, gaussians):
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.cameras import intrinsics, look_at
    from dwg.runtime.play import sample_paths
    from dwg.runtime.reenact import Track, save_track, track_motion
    from dwg.usd import read_avatar, write_avatar

    tests = _load("test_reenact", ROOT / "tests" / "test_reenact.py")
    play = _load("bench_play", ROOT / "benchmarks" / "play.py")
    asset = read_avatar(sample_paths()[0])
    big = os.path.join(tmp, "big.usdz")
    write_avatar(play.scaled_asset(asset, gaussians), big)
    t = np.arange(n) / max(n - 1, 1)
    vm = look_at([0.0, -0.4, 4.5], [0.0, -0.4, 0.0])
    track = Track(frame=np.arange(n), valid=np.ones(n, bool), K=np.tile(intrinsics(30.0, W, H), (n, 1, 1)) - [[0, 0, .5], [0, 0, .5], [0, 0, 0]],
                  viewmat=np.tile(vm, (n, 1, 1)), global_orient=np.zeros((n, 3)), body_pose=np.zeros((n, 63)),
                  left_hand_pose=np.zeros((n, 45)), right_hand_pose=np.zeros((n, 45)), jaw_pose=np.zeros((n, 3)),
                  transl=np.stack([-0.8 + 1.6 * t, np.zeros(n), np.zeros(n)], 1), expression=np.zeros((n, 0)),
                  betas=np.zeros((n, 10)), hands="flat", fps=30.0)
    save_track(track, os.path.join(tmp, "track.npz"))
    yy, xx = np.mgrid[0:H, 0:W]
    bg = np.stack([(xx // 3) % 256, (yy // 2) % 256, ((xx + yy) // 4) % 256], -1).astype(np.uint8)
    src = Avatar(asset)
    posed = src.pose(src.motion_params(track_motion(track, np.arange(n)), 0, None))
    frames = [src.render(posed, i, track.camera(i, W, H), image=bg.astype(np.float32) / 255) for i in range(n)]
    tests._source_clip(os.path.join(tmp, "video.mp4"), n, Fraction(30), (W, H), frame=lambda i: frames[i])
    tests._source_clip(os.path.join(tmp, "clean.mp4"), n, Fraction(30), (W, H), frame=lambda i: bg)
    return big


def run(tmp, big, background, ahead=None):
    from dwg.runtime.reenact.cli import build_parser, run as cli_run
    argv = [big, os.path.join(tmp, "video.mp4"), os.path.join(tmp, "track.npz"), "-o",
            os.path.join(tmp, f"out{int(background)}.mp4"), "--quiet"]
    if background:
        argv += ["--background", os.path.join(tmp, "clean.mp4")]
    if ahead is not None:
        argv += ["--ahead", str(ahead)]
    out = os.path.join(tmp, f"out{int(background)}.mp4")
    if os.path.exists(out):
        os.unlink(out)
    cpu = time.process_time()
    st = cli_run(build_parser().parse_args(argv))
    st["cpu"] = time.process_time() - cpu  # every thread of the process: the work, whatever the overlap
    return st


def player_floor(tmp, big, W, H, n):
    """The reference: the player's loop alone (render_frames composited over float frames; no video
    I/O, no removal): what posing and splatting cost at this size."""
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.player import render_frames
    from dwg.runtime.reenact import read_track_npz, track_motion
    tr = read_track_npz(os.path.join(tmp, "track.npz"))
    avatar = Avatar.load(big)
    bg = np.full((H, W, 3), 0.5, np.float32)
    t0 = time.perf_counter()
    for _ in render_frames(avatar, track_motion(tr, np.arange(n)), [tr.camera(i, W, H) for i in range(n)],
                           (bg for _ in range(n))):
        pass
    st = dict(avatar.timings, frames=n, wall=time.perf_counter() - t0)
    return st


def report(name, st):
    n = st["frames"]
    # decode_thread: the decode thread's own seconds (st["decode"] is then the loop's wait for it)
    ms = {"decode": st.get("decode_thread", st.get("decode", 0)), "pose": st["deformation"] + st["skinning"],
          "splat": st["splat"], "removal": st.get("removal", 0), "composite": st.get("composite", 0),
          "encode": st.get("encode", 0)}
    cells = "  ".join(f"{k} {1e3 * v / n:6.1f}" for k, v in ms.items())
    cpu = f"  cpu {1e3 * st['cpu'] / n:6.1f}" if "cpu" in st else ""
    print(f"{name:<40} {n / st['wall']:6.2f} fps | ms/frame: {cells} | sum {1e3 * sum(ms.values()) / n:6.1f}"
          f"  wall {1e3 * st['wall'] / n:6.1f}{cpu}", flush=True)


class Baseline:
    """Revision ``rev``'s dwg (its usd/ and runtime/ from ``git archive``) in a child process on the
    same files; each call runs dwg-reenact --background there once and returns its timings, so its
    runs interleave with ours."""

    def __init__(self, tmp, big, rev):
        import io
        import subprocess
        import tarfile
        base = os.path.join(tmp, "base")
        os.makedirs(os.path.join(base, "dwg"))  # a namespace package found before the editable install
        blob = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "usd", "runtime"], capture_output=True,
                              check=True).stdout
        with tarfile.open(fileobj=io.BytesIO(blob)) as t:
            t.extractall(os.path.join(base, "dwg"), filter="data")
        env = dict(os.environ, PYTHONPATH=base + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen([sys.executable, __file__, "--child", tmp, big], env=env, text=True,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)

    def __call__(self):
        import json
        self.proc.stdin.write("run\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the baseline's child process ended")
        return json.loads(line)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait()


def child(tmp, big):
    """The baseline's side: one --background run per line read, its timings as one JSON line."""
    import json

    import dwg.runtime
    assert not os.path.abspath(dwg.runtime.__file__).startswith(str(ROOT)), dwg.runtime.__file__
    run(tmp, big, True)  # warm-up: numba caches, onnxruntime
    for _ in sys.stdin:
        print(json.dumps({k: float(v) for k, v in run(tmp, big, True).items()}), flush=True)


def figure():
    """Source frame | reenacted frame of the e2e test's static scene, 4x nearest-neighbour."""
    import cv2
    e2e = _load("test_reenact_e2e", ROOT / "tests" / "test_reenact_e2e.py")
    from dwg.runtime.avatar import Avatar
    from dwg.runtime.reenact import reenact
    src_asset, new_asset = e2e.assets.__wrapped__()
    src, new = Avatar(src_asset), Avatar(new_asset)
    tr = e2e._scene_track(False)
    bgs = e2e._backgrounds(False)
    _, frames = e2e._render(src, tr, bgs)
    out = list(reenact(new, tr, lambda: iter(frames), (e2e.W, e2e.H), num_frames=e2e.N,
                       silhouette=e2e._source_silhouette(src, tr)))
    k = 6
    img = np.concatenate([frames[k], np.full((e2e.H, 2, 3), 255, np.uint8), out[k]], 1)
    img = cv2.resize(img, (img.shape[1] * 4, img.shape[0] * 4), interpolation=cv2.INTER_NEAREST)
    os.makedirs(ROOT / "benchmarks" / "figures", exist_ok=True)
    cv2.imwrite(str(ROOT / "benchmarks" / "figures" / "reenact_before_after.png"), img[..., ::-1])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--gaussians", type=int, default=100_000)
    ap.add_argument("--no-figure", action="store_true")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each variant, interleaved; the fastest shown")
    ap.add_argument("--baseline", default=None, metavar="REV", help="also run git revision REV's dwg (interleaved)")
    ap.add_argument("--child", nargs=2, default=None, help=_ap.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(*a.child)
    W, H = (int(x) for x in a.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        big = make_inputs(tmp, W, H, a.frames, a.gaussians)
        print(f"dwg-reenact at {W}x{H}, {a.frames} frames, {a.gaussians} Gaussians, {os.cpu_count()} cores, "
              f"load {os.getloadavg()[0]:.2f}", flush=True)
        variants = {}
        if a.baseline:
            base = Baseline(tmp, big, a.baseline)
            variants[f"with --background @{a.baseline}"] = base
        run(tmp, big, True)  # warm-up: numba caches, onnxruntime
        variants.update({"with --background": lambda: run(tmp, big, True),
                    "with --background, --ahead 0": lambda: run(tmp, big, True, ahead=0),
                    "self-contained (static, 2 passes)": lambda: run(tmp, big, False)})
        best = {}
        for _ in range(a.repeat):  # interleaved, the fastest of each kept: the load drifts between runs
            for name, fn in variants.items():
                st = fn()
                if name not in best or st["wall"] < best[name]["wall"]:
                    best[name] = st
        if a.baseline:
            base.close()
        for name, st in best.items():
            report(name, st)
        report("reference: player loop alone", player_floor(tmp, big, W, H, a.frames))
        print(f"load {os.getloadavg()[0]:.2f}")
    if not a.no_figure:
        figure()


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()

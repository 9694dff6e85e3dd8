"""Compare the torch and gsplat backends of ``dwg.train.render.rasterize`` on a CUDA GPU.

Renders the avatar-like benchmark scene (benchmarks/splat.py) with both backends and prints the
image difference (max / mean per channel, and the fraction of pixels off by more than 1/255) and
the forward and forward+backward time of each. The backends are expected to differ a little: gsplat
clamps alpha at 0.999 instead of 0.99 and sizes its tile footprint from the opacity (see
``dwg.train.render.rasterization._rasterize_gsplat``), so this is a report, not a test.

    .venv/bin/python benchmarks/gsplat_parity.py --counts 10000 100000 --size 512

Exits with status 2 and a message when CUDA or gsplat is absent.
"""
from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 100_000])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--sh-degree", type=int, default=3)
    args = ap.parse_args(argv)
    import torch

    if not torch.cuda.is_available():
        print("gsplat_parity: no CUDA device here; run it on a GPU machine", file=sys.stderr)
        return 2
    if importlib.util.find_spec("gsplat") is None:
        print("gsplat_parity: the gsplat package is not installed (pip install gsplat)", file=sys.stderr)
        return 2
    spec = importlib.util.spec_from_file_location("bench_splat", Path(__file__).with_name("splat.py"))
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    from dwg.train.render import rasterize

    viewmat, K = bench.camera(args.size)
    print(f"device: {torch.cuda.get_device_name()}, {args.size}x{args.size}, SH degree {args.sh_degree}")
    print(f"{'N':>7} {'max|d|':>8} {'mean|d|':>9} {'>1/255':>8} {'alpha max|d|':>12} "
          f"{'torch fwd ms':>12} {'gsplat fwd ms':>13} {'torch f+b ms':>12} {'gsplat f+b ms':>13}")
    for n in args.counts:
        scene = [torch.from_numpy(a).cuda() for a in bench.avatar_scene(n, sh_degree=args.sh_degree)]
        outs, times = {}, {}
        for backend in ("torch", "gsplat"):
            def fwd(grad=False):
                ps = [a.clone().requires_grad_(grad) for a in scene]
                out = rasterize(*ps, viewmat, K, args.size, args.size, backend=backend)
                if grad:
                    (out["rgb"].sum() + out["alpha"].sum()).backward()
                return out
            outs[backend] = fwd()
            for grad in (False, True):
                fwd(grad)
                torch.cuda.synchronize()
                t0 = time.perf_counter()
                for _ in range(args.repeats):
                    fwd(grad)
                torch.cuda.synchronize()
                times[backend, grad] = 1e3 * (time.perf_counter() - t0) / args.repeats
        d = (outs["torch"]["rgb"] - outs["gsplat"]["rgb"]).abs()
        da = (outs["torch"]["alpha"] - outs["gsplat"]["alpha"]).abs()
        print(f"{n:>7} {d.max().item():>8.4f} {d.mean().item():>9.2e} {(d > 1 / 255).float().mean().item():>8.4f} "
              f"{da.max().item():>12.4f} {times['torch', False]:>12.1f} {times['gsplat', False]:>13.1f} "
              f"{times['torch', True]:>12.1f} {times['gsplat', True]:>13.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

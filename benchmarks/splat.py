"""Benchmark the Gaussian rasterisation twins on an avatar-like scene (CPU).

One run prints, side by side, frames per second and milliseconds per stage (project, bin/sort,
composite) for the numba splatter (``dwg.runtime.splat.splat``), the numpy reference
(``dwg.runtime.splat.splat_reference``) and the torch rasteriser (``dwg.train.render.rasterize``, forward
only, CPU), at each image size and Gaussian count. The scene is Gaussians on the surface of an
ellipsoid-union body (1.9 m tall) with scales 0.005-0.02 m, seen from 2.4 m with a 55 degree fov.

    .venv/bin/python benchmarks/splat.py                      # 512 and 1024, 10k/100k/300k
    .venv/bin/python benchmarks/splat.py --sizes 512 --counts 100000 --repeats 5
    .venv/bin/python benchmarks/splat.py --slow-limit 0        # fast path only
    .venv/bin/python benchmarks/splat.py --baseline 011805a    # and the kernels of that commit

With ``--baseline REV`` the fast path of git revision REV (its runtime/splat/_kernels.py, loaded
from git into this process) runs next to today's, repeats interleaved, so their ratio holds on a
machine whose speed drifts. The composite stage's throughput on one core is printed as box
pixels (pixel centres inside a splat's alpha >= 1/255 box, per tile it is binned to) and lane
evaluations (16 per 4x4 pixel block the compositor evaluates a splat over, after skipping the
blocks and pixels already done) per second, next to the block pass's bound on this CPU (lanes x
clock x vector ops per cycle / the block pass's vector ops). Today's "bin/sort" includes the rows' regrouping by
tile, which older revisions did inside "composite"; compare totals across revisions.

Slow paths (reference, torch) run only where count x pixels is below ``--slow-limit``; skipped cells
say so in the table.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

# (centre, semi-axes) in metres, y up, facing +Z: a rough A-posed body.
BODY = [
    ((0.0, 0.72, 0.0), (0.10, 0.12, 0.11)),   # head
    ((0.0, 0.57, 0.0), (0.05, 0.06, 0.05)),   # neck
    ((0.0, 0.28, 0.0), (0.17, 0.26, 0.11)),   # torso
    ((0.0, -0.04, 0.0), (0.16, 0.11, 0.10)),  # pelvis
    ((-0.30, 0.38, 0.0), (0.14, 0.05, 0.05)), ((0.30, 0.38, 0.0), (0.14, 0.05, 0.05)),  # upper arms
    ((-0.55, 0.24, 0.0), (0.13, 0.04, 0.04)), ((0.55, 0.24, 0.0), (0.13, 0.04, 0.04)),  # forearms
    ((-0.72, 0.14, 0.0), (0.06, 0.03, 0.05)), ((0.72, 0.14, 0.0), (0.06, 0.03, 0.05)),  # hands
    ((-0.09, -0.38, 0.0), (0.075, 0.25, 0.075)), ((0.09, -0.38, 0.0), (0.075, 0.25, 0.075)),  # thighs
    ((-0.09, -0.83, 0.0), (0.055, 0.22, 0.055)), ((0.09, -0.83, 0.0), (0.055, 0.22, 0.055)),  # shins
    ((-0.09, -1.05, 0.05), (0.05, 0.03, 0.11)), ((0.09, -1.05, 0.05), (0.05, 0.03, 0.11)),  # feet
]


def avatar_scene(n: int, seed: int = 0, scale_range=(0.005, 0.02), sh_degree: int | None = None):
    """``n`` Gaussians on the body surface: (means, quats, scales, opacities, colors) float32."""
    rng = np.random.default_rng(seed)
    axes = np.array([a for _, a in BODY])
    centres = np.array([c for c, _ in BODY])
    # Surface area of an ellipsoid (Knud Thomsen's approximation) sets each part's share.
    p = 1.6075
    ab, bc, ca = (axes[:, 0] * axes[:, 1]) ** p, (axes[:, 1] * axes[:, 2]) ** p, (axes[:, 2] * axes[:, 0]) ** p
    area = 4 * np.pi * ((ab + bc + ca) / 3) ** (1 / p)
    part = rng.choice(len(BODY), size=n, p=area / area.sum())
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    means = centres[part] + axes[part] * d
    quats = rng.normal(size=(n, 4))
    scales = np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]), size=(n, 3)))
    opacities = rng.uniform(0.3, 1.0, size=n)
    if sh_degree is None:
        colors = rng.uniform(0.0, 1.0, size=(n, 3))
    else:
        colors = rng.normal(0.0, 0.3, size=(n, (sh_degree + 1) ** 2, 3))
        colors[:, 0] = rng.uniform(-1.5, 1.5, size=(n, 3))
    return tuple(x.astype(np.float32) for x in (means, quats, scales, opacities, colors))


def camera(size: int):
    from dwg.runtime.cameras import spherical_camera

    cam = spherical_camera(2.4, 0.0, 90.0, 55.0, width=size, height=size)
    return cam.viewmat, cam.K


def _best(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def baseline_kernels(rev: str):
    """The fast-path module (prepare_splats, bin_splats, composite_splats) of git revision ``rev``,
    loaded from ``git show`` into this process (its numba cache goes to a temporary folder)."""
    import importlib.util
    import subprocess
    import sys
    import tempfile

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    src = subprocess.run(["git", "-C", root, "show", f"{rev}:runtime/splat/_kernels.py"], capture_output=True,
                         text=True, check=True).stdout
    path = os.path.join(tempfile.mkdtemp(prefix="dwg_kernels_"), f"kernels_{rev}.py")
    with open(path, "w") as f:
        f.write(src)
    name = f"dwg_baseline_kernels_{rev}"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def box_evaluations(prep, bins, box_column=None) -> tuple[int, int]:
    """(box pixels, box blocks): pixel centres inside each binned splat's alpha >= 1/255 box within
    its tile, and the 4x4 pixel blocks of the tile those boxes cross, summed over (tile, splat)
    pairs: the work of a per-pixel compositor, and the block passes of a block-vector one, before
    any saturation skip."""
    from dwg.runtime.splat import TILE

    if isinstance(bins, tuple):  # an older revision's (offsets, ids) over Prepared.params
        offsets, ids, params = bins[0], bins[1], prep.params
    else:
        offsets, ids, params = bins.offsets, bins.ids, bins.params
    gx = (prep.width + TILE - 1) // TILE
    tile = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    p = params[ids]
    i0, j0 = (tile // gx) * TILE, (tile % gx) * TILE
    if box_column is not None:  # the pixel box stored in the rows from this column on, as int32
        top, bottom, left, right = p[:, box_column:box_column + 4].view(np.int32).T
    else:  # older revisions: the box's half-extents, in columns 10 and 11
        u, v, ex, ey = p[:, 0], p[:, 1], p[:, 10], p[:, 11]
        top, bottom = np.ceil(v - ey - 0.5), np.floor(v + ey - 0.5)
        left, right = np.ceil(u - ex - 0.5), np.floor(u + ex - 0.5)
    i1, j1 = np.minimum(i0 + TILE, prep.height) - 1, np.minimum(j0 + TILE, prep.width) - 1
    top, bottom = np.maximum(i0, top), np.minimum(i1, bottom)
    left, right = np.maximum(j0, left), np.minimum(j1, right)
    rows, cols = np.maximum(bottom - top + 1, 0), np.maximum(right - left + 1, 0)
    inside = (rows > 0) & (cols > 0)
    blocks = (bottom // 4 - top // 4 + 1) * (right // 4 - left // 4 + 1)
    return int((rows * cols).sum()), int(blocks[inside].sum())


def simd_peak():
    """(lanes, GHz, what): float32 lanes of one vector register the block pass runs in here and the
    clock /proc/cpuinfo reports (None where unknown)."""
    flags, mhz = "", None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags") and not flags:
                    flags = line
                if line.startswith("cpu MHz") and mhz is None:
                    mhz = float(line.split(":")[1])
    except OSError:
        pass
    # The block pass is explicit 16-lane LLVM vectors: one AVX-512 register, two AVX2 ones.
    lanes = 16 if " avx512f" in flags else (8 if " avx2" in flags else 4)
    what = {16: "AVX-512", 8: "AVX2"}.get(lanes, "SSE")
    return lanes, (mhz / 1000 if mhz else None), what


# The block pass (runtime/splat/_kernels.py _block_pass: one splat over a 4x4 pixel block) as
# numba emits it on this Xeon: 45 vector-ALU and mask instructions per 16-lane register (counted
# in its disassembly; the loads, broadcasts from memory and 5 stores go to other ports), of which
# the arithmetic is 47 flops per pixel (a multiply-add counted as 2; compares, selects and
# integer ops not counted), 25 of them Cephes' expf. Golden Cove issues 512-bit vector-ALU
# instructions on 2 ports a cycle: at 16 lanes that bounds the block pass at 16 x 2 x GHz / 45
# pixel evaluations per second per core (the 2 FMA ports would allow 32 flops x 2 x GHz / 47,
# about twice that: the bound is instruction issue, not flops). Until the pass loaded its pixel
# centres from the tile (7049a18) it built them, 49 and 49. The row pass before it (one splat
# over a 16-pixel tile row) took 41 and 44: fewer for a pixel's y, but 4.8 of its 16 lanes were
# live on average, against 5.5 of 16 for a block (100k Gaussians at 512).
BLOCK_VECTOR_OPS = 45
BLOCK_FLOPS = 47
VECTOR_PORTS = 2


def _composite(kernels, prep, bins):
    """composite_splats of a kernels module: today's takes Bins, older revisions (offsets, ids)."""
    return kernels.composite_splats(prep, *bins) if isinstance(bins, tuple) else kernels.composite_splats(prep, bins)


def _fast_frame(scene, viewmat, K, size, k, stages):
    """One frame of kernels module ``k``, as ``splat`` runs it (in the thread's reused buffers,
    where the revision has them): its stage times appended to ``stages``."""
    reuse = {"scratch": k.thread_scratch()} if hasattr(k, "thread_scratch") else {}
    c0 = time.process_time()
    t0 = time.perf_counter()
    prep = k.prepare_splats(*scene, viewmat, K, size, size, **reuse)
    t1 = time.perf_counter()
    bins = k.bin_splats(prep, *reuse.values())
    t2 = time.perf_counter()
    _composite(k, prep, bins)
    t3 = time.perf_counter()
    c3 = time.process_time()
    for name, v in zip(("project", "bin/sort", "composite", "total", "cpu"), (t1 - t0, t2 - t1, t3 - t2, t3 - t0, c3 - c0)):
        stages.setdefault(name, []).append(v)


def bench_fast(scene, viewmat, K, size, repeats, kernels=(None,)):
    """One result per kernels module (None: today's), their frames interleaved: for each repeat,
    one frame of each on one thread, then one of each on all threads."""
    import numba

    from dwg.runtime.splat import _kernels

    mods = [k or _kernels for k in kernels]
    warm = []
    for k in mods:  # JIT (or cache load) outside the timings
        prep = k.prepare_splats(*scene, viewmat, K, size, size)
        bins = k.bin_splats(prep)
        _composite(k, prep, bins)
        warm.append((prep, bins))
    threads = numba.get_num_threads()
    one, every = [{} for _ in mods], [{} for _ in mods]
    for _ in range(repeats):
        # One thread: its CPU time per frame is the load-independent figure (others share the cores).
        numba.set_num_threads(1)
        try:
            for k, st in zip(mods, one):
                _fast_frame(scene, viewmat, K, size, k, st)
        finally:
            numba.set_num_threads(threads)
        for k, st in zip(mods, every):
            _fast_frame(scene, viewmat, K, size, k, st)
    results = []
    for k, (prep, bins), o, stages in zip(mods, warm, one, every):
        # Per stage, the median over repeats (the machine is shared); fps from the median total.
        out = {name: float(np.median(v)) for name, v in stages.items()}
        out["cpu1"] = float(np.min(o["cpu"]))
        out["fps_mt"] = 1.0 / float(np.min(stages["total"]))
        # Per stage, the best wall time on one thread and on all: their ratio is the stage's scaling.
        out["scaling"] = {s: (float(np.min(o[s])), float(np.min(stages[s])))
                          for s in ("project", "bin/sort", "composite", "total")}
        out["evals"] = box_evaluations(prep, bins, getattr(k, "_ROW0", None))
        if not isinstance(bins, tuple):  # today's compositor counts its block passes
            st = {}
            k.composite_splats(prep, bins, stats=st)
            if "block_passes" in st:  # a baseline revision counted row passes instead
                out["block_passes"] = st["block_passes"]
        results.append(out)
    return results


def bench_reference(scene, viewmat, K, size, repeats):
    from dwg.runtime.splat import check_inputs, splat_reference
    from dwg.runtime.splat._reference import project_gaussians

    args = check_inputs(*scene, viewmat, K, size, size)
    t_proj, _ = _best(lambda: project_gaussians(*args[:9], sh_degree=args[10]), repeats)
    t_total, _ = _best(lambda: splat_reference(*scene, viewmat, K, size, size), repeats)
    # The reference bins inside its tile loop (a mask per tile), so bin/sort is part of composite.
    c0 = time.process_time()
    splat_reference(*scene, viewmat, K, size, size)
    cpu = time.process_time() - c0
    # numpy runs this on one thread (bar BLAS in the per-tile matmuls): cpu1 is its process CPU time.
    return {"project": t_proj, "bin/sort": float("nan"), "composite": t_total - t_proj, "total": t_total,
            "cpu": cpu, "cpu1": cpu, "fps_mt": 1.0 / t_total}


def bench_torch(scene, viewmat, K, size, repeats):
    import torch

    from dwg.train.render.rasterization import ALPHA_MIN, bin_tiles, composite, project

    ts = [torch.from_numpy(x) for x in scene]
    vm, Kt = torch.as_tensor(viewmat, dtype=torch.float64), torch.as_tensor(K, dtype=torch.float64)
    stages = {"project": [], "bin/sort": [], "composite": [], "total": [], "cpu": []}
    bg = torch.zeros(3)
    with torch.no_grad():
        for _ in range(repeats):
            c0 = time.process_time()
            t0 = time.perf_counter()
            m2, con, dep, rad, rgb = project(ts[0], ts[1], ts[2], ts[4], vm, Kt, size, size)
            t1 = time.perf_counter()
            tid, sid = bin_tiles(m2, dep, rad, size, size, ts[3] >= ALPHA_MIN)
            t2 = time.perf_counter()
            composite(m2, con, ts[3], rgb, dep, tid, sid, size, size, bg)
            t3 = time.perf_counter()
            c3 = time.process_time()
            for k, v in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t3 - t0, c3 - c0)):
                stages[k].append(v)
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            c0 = time.process_time()
            m2, con, dep, rad, rgb = project(ts[0], ts[1], ts[2], ts[4], vm, Kt, size, size)
            tid, sid = bin_tiles(m2, dep, rad, size, size, ts[3] >= ALPHA_MIN)
            composite(m2, con, ts[3], rgb, dep, tid, sid, size, size, bg)
            cpu1 = time.process_time() - c0
        finally:
            torch.set_num_threads(threads)
    out = {k: float(np.median(v)) for k, v in stages.items()}
    out["cpu1"] = cpu1
    out["fps_mt"] = 1.0 / float(np.min(stages["total"]))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[512, 1024])
    ap.add_argument("--counts", type=int, nargs="+", default=[10_000, 100_000, 300_000])
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per cell (median for the fast path)")
    ap.add_argument("--slow-limit", type=float, default=3e10,
                    help="run the reference and torch paths only when count x pixels is below this")
    ap.add_argument("--sh-degree", type=int, default=None, help="SH colours of this degree instead of RGB")
    ap.add_argument("--torch-threads", type=int, default=os.cpu_count())
    ap.add_argument("--baseline", default=None, metavar="REV",
                    help="also time the fast path of this git revision (e.g. 011805a), interleaved")
    args = ap.parse_args(argv)
    base = baseline_kernels(args.baseline) if args.baseline else None
    try:
        import torch
        torch.set_num_threads(args.torch_threads)
    except ImportError:
        torch = None

    import numba
    threads = numba.get_num_threads()
    print(f"CPU cores: {os.cpu_count()}, numba threads: {numba.get_num_threads()}, torch threads: "
          f"{torch.get_num_threads() if torch else 'n/a'}, load average {os.getloadavg()[0]:.1f}; "
          f"SH degree: {args.sh_degree}")
    print("times in ms (wall, median of --repeats for fast/torch); cpu ms = process CPU time per frame "
          "(all threads): on a shared machine 1000 * threads / cpu ms is the fps it would get alone")
    print("1T cpu = CPU ms per frame on one thread (fast: min over --repeats; the load-independent "
          "figure); fps MT = best wall fps with all threads")
    header = (f"{'path':<10} {'size':>5} {'N':>7} {'fps':>7} {'project':>9} {'bin/sort':>9} {'composite':>10} "
              f"{'total':>9} {'cpu ms':>8} {'1T cpu':>8} {'fps MT':>7}")
    print(header)
    print("-" * len(header))
    for size in args.sizes:
        viewmat, K = camera(size)
        for n in args.counts:
            scene = avatar_scene(n, seed=0, sh_degree=args.sh_degree)
            slow_ok = n * size * size < args.slow_limit
            fast = bench_fast(scene, viewmat, K, size, args.repeats, [None] + ([base] if base is not None else []))
            paths = [("fast", lambda *a: fast[0])]
            if base is not None:
                paths.append((f"fast@{args.baseline}"[:10], lambda *a: fast[1]))
            paths += [("reference", bench_reference), ("torch", bench_torch)]
            for name, fn in paths:
                if not name.startswith("fast") and (not slow_ok or (name == "torch" and torch is None)):
                    why = "torch missing" if name == "torch" and torch is None else \
                        f"skipped (N x pixels > --slow-limit {args.slow_limit:.0e}: minutes)"
                    print(f"{name:<10} {size:>5} {n:>7} {why}")
                    continue
                r = fn(scene, viewmat, K, size, args.repeats if name.startswith("fast") else 1)
                ms = {k: (f"{1e3 * v:.1f}" if v == v else ("in comp." if k == "bin/sort" else "-"))
                      for k, v in r.items() if k not in ("scaling", "evals", "block_passes")}
                print(f"{name:<10} {size:>5} {n:>7} {1 / r['total']:>7.2f} {ms['project']:>9} "
                      f"{ms['bin/sort']:>9} {ms['composite']:>10} {ms['total']:>9} {ms['cpu']:>8} "
                      f"{ms['cpu1']:>8} {r['fps_mt']:>7.2f}", flush=True)
                if "scaling" in r:
                    print(f"{'':<10} {'':>5} {'':>7} best ms 1 thread -> {threads} threads: " + ", ".join(
                        f"{k} {1e3 * a:.1f} -> {1e3 * b:.1f} ({a / b:.2f}x)"
                        for k, (a, b) in r["scaling"].items()), flush=True)
                if "evals" in r:
                    lanes, ghz, what = simd_peak()
                    box, blocks = r["evals"]
                    t1 = r["scaling"]["composite"][0]
                    line = (f"{'':<10} {'':>5} {'':>7} composite (1 thread): {box / 1e6:.1f} M box pixels a frame, "
                            f"{box / t1 / 1e6:.0f} M/s on one core")
                    if "block_passes" in r:
                        lanes_s = 16 * r["block_passes"] / t1
                        line += (f"; {r['block_passes'] / 1e6:.2f} M block passes of 16 lanes ({blocks / 1e6:.2f} M box "
                                 f"blocks, the rest skipped as done): {lanes_s / 1e6:.0f} M lane evaluations/s")
                        if ghz:
                            # per register: a narrower unit runs the 16-lane block as 16 / lanes registers
                            peak = lanes * ghz * 1e9 * VECTOR_PORTS / BLOCK_VECTOR_OPS
                            line += (f", {lanes_s / peak:.0%} of the block pass's bound {peak / 1e6:.0f} M/s per core "
                                     f"({lanes} lanes ({what}) x {ghz:.2f} GHz x {VECTOR_PORTS} vector ops/cycle / "
                                     f"{BLOCK_VECTOR_OPS} ops a block register; {BLOCK_FLOPS} flops a pixel)")
                    print(line, flush=True)

if __name__ == "__main__":
    main()

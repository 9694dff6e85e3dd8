"""Stage II's build costs: free Gaussian extraction (time, peak memory) and KNN smoothing of LBS weights.

Extraction: a real-size random Stage I field (16 levels x 2 features, 2^19 tables, 64-wide MLP) is
queried on an R^3 lattice in chunks (ours) and, at a small R, in one query (the reference: what an
unchunked grid query costs in memory). Peak memory is the process's resident high-water mark
(ru_maxrss) after each phase, so run the phases in this order and read the increments.

Smoothing: N points scattered around the free body's A-pose surface, K = 30. Ours is one sparse CSR
(U, N) x (N, 55) product per pass; the reference gathers the K neighbours' weights densely
((U, K, 55) per pass, the straightforward torch formulation). The matrix build (cKDTree query) is
timed once; passes are timed over a few and extrapolated to the authors' 5000.

    .venv/bin/python benchmarks/stage2_build.py --resolution 200 --points 300000 --passes 5
"""
from __future__ import annotations

import argparse
import resource
import time


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--resolution", type=int, default=400)
    ap.add_argument("--reference-resolution", type=int, default=96)
    ap.add_argument("--chunk", type=int, default=1 << 18)
    ap.add_argument("--points", type=int, default=300_000)
    ap.add_argument("--passes", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    import numpy as np
    import torch

    from dwg.train.avatar.extraction import density_lattice
    from dwg.train.avatar.lbs import smoothing_matrix
    from dwg.train.avatar.nearest import nearest_triangles
    from dwg.train.body import load_body_model
    from dwg.train.nerf.field import NGPField
    from dwg.train.poses import a_pose

    dev = torch.device(args.device)
    torch.manual_seed(0)
    field = NGPField(finest_resolution=4096.0).to(dev).eval()
    fn = lambda x: field.query(x)[0]  # noqa: E731
    base = rss_mb()
    R0 = args.reference_resolution
    t = time.perf_counter()
    pts = torch.stack(torch.meshgrid(*[torch.linspace(-1, 1, R0)] * 3, indexing="ij"), -1).reshape(-1, 3).to(dev)
    with torch.no_grad():
        fn(pts)
    del pts
    t_ref = time.perf_counter() - t
    ref_peak = rss_mb()
    t = time.perf_counter()
    density_lattice(fn, R0, 1.0, chunk=args.chunk, device=dev)
    t_ours_small = time.perf_counter() - t
    print(f"extraction R={R0}: one query {t_ref:.1f} s, +{ref_peak - base:.0f} MB peak | chunked {t_ours_small:.1f} s")
    before = rss_mb()
    t = time.perf_counter()
    dens = density_lattice(fn, args.resolution, 1.0, chunk=args.chunk, device=dev)
    t_ours = time.perf_counter() - t
    print(f"extraction R={args.resolution}: chunked {t_ours:.1f} s ({dens.size / t_ours / 1e6:.2f} M points/s), "
          f"peak {max(rss_mb(), before):.0f} MB resident (density array {dens.nbytes / 2**20:.0f} MB); "
          f"at R=400: ~{t_ours * (400 / args.resolution) ** 3:.0f} s")
    del dens

    body = load_body_model()
    with torch.no_grad():
        out = body(body_pose=torch.as_tensor(a_pose(), dtype=torch.float32)[None])
    verts, faces = out.vertices[0].double().numpy(), body.faces.numpy()
    rng = np.random.default_rng(0)
    p = verts[rng.integers(0, len(verts), args.points)] + rng.normal(0, 0.02, (args.points, 3))
    t = time.perf_counter()
    near = nearest_triangles(verts, faces, p)
    t_near = time.perf_counter() - t
    update = near.sq_distance > 1e-4
    t = time.perf_counter()
    A = smoothing_matrix(p, near.sq_distance, update, 30).to(dev)
    t_build = time.perf_counter() - t
    W = torch.rand(args.points, 55, device=dev)
    rows = torch.as_tensor(np.flatnonzero(update), device=dev)
    idx = A.col_indices().reshape(-1, 30)
    coef = A.values().reshape(-1, 30)

    def timed(fn):
        fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        for _ in range(args.passes):
            fn()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        return (time.perf_counter() - t0) / args.passes

    sparse = timed(lambda: W.index_copy(0, rows, A @ W))
    dense = timed(lambda: W.index_copy(0, rows, (coef[..., None] * W[idx]).sum(1)))
    diff = float((A @ W - (coef[..., None] * W[idx]).sum(1)).abs().max())
    print(f"smoothing N={args.points} ({int(update.sum())} updated), K=30: nearest triangles {t_near:.1f} s, "
          f"matrix {t_build:.1f} s; per pass sparse {sparse * 1e3:.0f} ms vs dense gather {dense * 1e3:.0f} ms "
          f"(max diff {diff:.1e}); 5000 passes ~{sparse * 5000 / 60:.1f} min sparse, ~{dense * 5000 / 60:.1f} min dense")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

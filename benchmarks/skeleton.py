"""Per-view cost of skeleton conditioning: culling structure build, culling query, projection, drawing.

    taskset -c 0 .venv/bin/python benchmarks/skeleton.py [--size 512] [--views 40]

Runs on the free body in A-pose (``load_body_model()``); without it, on a synthetic mesh of the
same size (10,242 vertices, 20,480 triangles). Pin to one core with taskset: Embree's builder
is multi-threaded and the issue's budget (about 20 ms per view) is for one core.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from dwg.runtime.cameras import orbit_cameras
from dwg.train.occlusion import OcclusionCuller
from dwg.train.openpose import draw_openpose, project_keypoints


def body_scene(body_pose: np.ndarray | None = None):
    """(keypoints {part: (n, 3)}, vertices (V, 3), faces (F, 3), label) of the free body or a stand-in."""
    try:
        import torch

        from dwg.train.body import load_body_model
        model = load_body_model()
    except Exception as err:  # the free body data not built yet: same-size synthetic stand-in
        print(f"(free body unavailable: {err.__class__.__name__}: {str(err).splitlines()[0][:100]}; synthetic mesh)")
        return synthetic_scene()
    from dwg.train.poses import a_pose
    pose = a_pose() if body_pose is None else body_pose
    with torch.no_grad():
        out = model(body_pose=torch.as_tensor(pose, dtype=torch.float32)[None])
    kp = {k: v[0].double().numpy() for k, v in out.keypoints.items()}
    return kp, out.vertices[0].double().numpy(), np.asarray(model.faces), "free body (A-pose)"


def synthetic_scene():
    import trimesh

    mesh = trimesh.creation.icosphere(5)
    V = np.asarray(mesh.vertices) * [0.25, 0.85, 0.15]
    rng = np.random.default_rng(0)
    kp = {n: V[rng.integers(0, len(V), k)] * 0.98 for n, k in
          (("body", 18), ("left_hand", 21), ("right_hand", 21), ("face", 68))}
    return kp, V, np.asarray(mesh.faces), "synthetic ellipsoid"


def time_views(kp, V, F, cams, engine):
    """Per-view seconds {stage: [..]} with a fresh culler (a newly posed mesh) for every view."""
    times = {"build": [], "first query": [], "query": [], "projection": [], "drawing": []}
    OcclusionCuller(V, F, engine=engine).visible(cams[0].centre, V[:3], np.zeros(3))  # JIT / import warm-up
    for cam in cams:
        t0 = time.perf_counter()
        culler = OcclusionCuller(V, F, engine=engine)
        t1 = time.perf_counter()
        project_keypoints(kp, cam, culler)  # Embree commits its BVH lazily on the first query
        t2 = time.perf_counter()
        uv = project_keypoints(kp, cam, culler)
        t3 = time.perf_counter()
        project_keypoints(kp, cam, None)
        t4 = time.perf_counter()
        draw_openpose(uv["body"], uv["left_hand"], uv["right_hand"], uv["face"], cam.width, cam.height)
        t5 = time.perf_counter()
        times["build"].append(t1 - t0)
        times["first query"].append(t2 - t1 - (t4 - t3))
        times["query"].append(t3 - t2 - (t4 - t3))
        times["projection"].append(t4 - t3)
        times["drawing"].append(t5 - t4)
    return times


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", type=int, default=40)
    args = ap.parse_args(argv)

    kp, V, F, label = body_scene()
    centre = 0.5 * (V.min(0) + V.max(0))
    cams = orbit_cameras(args.views, target=centre, width=args.size, height=args.size)
    results = {e: time_views(kp, V, F, cams, e) for e in ("numba", "embree")}
    print(f"{label}: {len(V)} vertices, {len(F)} triangles, {args.size}x{args.size}, {args.views} views; "
          f"median (p90) ms")
    print(f"{'stage':<36}" + "".join(f"{e:>18}" for e in results))
    rows = [("culling: structure build", "build"), ("culling: first query", "first query"),
            ("culling: later query, same mesh", "query"), ("projection (128 points)", "projection"),
            ("drawing", "drawing")]
    for name, key in rows:
        cells = []
        for e in results:
            t = np.array(results[e][key]) * 1e3
            cells.append(f"{np.median(t):8.2f} ({np.percentile(t, 90):6.2f})")
        print(f"{name:<36}" + "".join(f"{c:>18}" for c in cells))
    totals = [sum(np.median(np.array(results[e][k])) for k in ("build", "first query", "projection", "drawing"))
              * 1e3 for e in results]
    print(f"{'per view, newly posed mesh':<36}" + "".join(f"{t:>18.2f}" for t in totals))


if __name__ == "__main__":
    main()

"""Skinning time per frame for a large avatar (the skinning graph and the free Gaussians' blocks), and
the free Gaussians' weight blend done two ways.

    .venv/bin/python benchmarks/skinning.py [--free 100000] [--frames 1] [--threads 2] [--repeats 10]
                                            [--baseline REV]

The avatar is the template of the built-in free body with ``--free`` free Gaussians (and its
61k mesh-bound ones). Printed side by side in one run, since this machine's speed drifts:

- ``skinning, as the player runs it``: this tree's ``skinning`` graph, then ``bound_skinning`` on each
  block of mesh-bound Gaussians (``dwg.runtime.avatar.bound_blocks``: the triangles a block uses
  only) and ``free_skinning`` on each block of free Gaussians (``free_blocks``: the joints a block
  uses only), one after the other on one session each, ms per frame; then the three parts alone,
  and the free graph over all Gaussians in one call with all 55 dense weight columns (what the
  blocks replace);
- ``Avatar.pose``: the pose of ``--frames`` frames with ``--threads`` workers (skinning graph, then
  the blocks shared out between one-thread sessions), identity deformation included; then with
  ``body=False``, as the player poses (it renders no body mesh, so the graph poses none);
- ``skinning graph @REV`` (with ``--baseline REV``): git revision REV's ``train/avatar/posing.py``
  ``Skinning`` exported the same way (one graph; before interface 4 it also posed the mesh-bound
  Gaussians, before 3 it also skinned the free Gaussians, fed dense weights), its outputs checked
  against ours;
- ``blend: dense matmul`` vs ``blend: top-K gathers``: the step that blends the skinning transforms
  per free Gaussian, as one (12 F, 55) x (55, N) product with the transposed weights (what the graph
  does) or as K gathers of the joints' transforms with their weights (the sparse alternative), each
  as its own small ONNX graph.

Each row gives wall-clock ms per frame and, with ``--threads 1`` (onnxruntime then computes on the
calling thread), that thread's CPU ms per frame, which other processes' load changes less.
"""
from __future__ import annotations

import argparse
import io
import logging
import time
import warnings

import numpy as np


def _session(onnx: bytes, threads: int):
    """A session of the graph ``onnx`` as the player opens one (no spinning pool threads: three
    sessions that spin, run one after the other, took each other's cores: 19 ms a frame for the
    row of the three, whose parts alone summed to 9.5)."""
    import onnxruntime as ort

    from dwg.runtime.avatar import session_options
    return ort.InferenceSession(onnx, session_options(ort, threads), providers=["CPUExecutionProvider"])


def _ms(fn, repeats) -> tuple[float, float]:
    """(wall, this thread's CPU) ms per call of ``fn()``."""
    fn()
    t, c = time.perf_counter(), time.thread_time()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats * 1000.0, (time.thread_time() - c) / repeats * 1000.0


def _blend_graphs(K: int) -> tuple[bytes, bytes]:
    import torch
    from torch.export import Dim

    class Dense(torch.nn.Module):
        def forward(self, weights, transforms):
            return torch.matmul(transforms, weights.transpose(0, 1))

    class TopK(torch.nn.Module):
        def forward(self, indices, weights, transforms):
            acc = weights[:, 0:1] * torch.index_select(transforms, 1, indices[:, 0])
            for k in range(1, K):
                acc = acc + weights[:, k:k + 1] * torch.index_select(transforms, 1, indices[:, k])
            return acc

    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    n, f = Dim("n", min=2), Dim("f", min=1)
    out = []
    for module, args, dyn in ((Dense(), (torch.rand(5, 55), torch.rand(24, 55)), ({0: n}, {0: f})),
                              (TopK(), (torch.randint(0, 55, (5, K)), torch.rand(5, K), torch.rand(2, 55, 12)),
                               ({0: n}, {0: n}, {0: f}))):
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, dynamo=True, opset_version=18, dynamic_shapes=dyn,
                              external_data=False, verbose=False).save(buf)
        out.append(buf.getvalue())
    return out[0], out[1]


def revision_module(rev: str, path: str):
    """The Python file ``path`` (relative to the repository root) as it is in git revision ``rev``,
    loaded from ``git show`` as a module of its own (its imports resolve against this tree)."""
    import importlib.util
    import pathlib
    import subprocess
    import tempfile

    root = pathlib.Path(__file__).resolve().parent.parent
    src = subprocess.run(["git", "-C", str(root), "show", f"{rev}:{path}"], check=True,
                         capture_output=True, text=True).stdout
    name = pathlib.Path(path).stem + "_baseline"
    with tempfile.TemporaryDirectory() as tmp:
        file = pathlib.Path(tmp) / f"{name}.py"
        file.write_text(src)
        spec = importlib.util.spec_from_file_location(name, file)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return module


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--free", type=int, default=100000)
    p.add_argument("--frames", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--baseline", metavar="REV", help="also time git revision REV's skinning graph (e.g. main)")
    args = p.parse_args(argv)

    from dwg.export.skinning import export_bound_skinning, export_free_skinning, export_skinning, skinning_inputs
    from dwg.export.template_avatar import template_avatar
    from dwg.runtime.avatar import (_BOUND_BLOCK, _FREE_BLOCK, Avatar, bound_blocks, dense_weights, free_blocks,
                                    free_shapedirs, static_feeds)
    from dwg.runtime.graphs import BOUND_STATIC_INPUTS
    from dwg.runtime.play import sample_paths
    from dwg.train.body import load_body_model
    from dwg.usd import read_avatar

    graphs = read_avatar(sample_paths()[0]).graphs
    asset = template_avatar(load_body_model(None, num_expression=10), num_free=args.free, seed=0, graphs=graphs)
    rng = np.random.default_rng(0)
    F, N = args.frames, asset.num_free
    feeds = {k: v.numpy() for k, v in skinning_inputs(asset, frames=F).items()}
    for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "betas"):
        feeds[k] = (0.3 * rng.normal(size=feeds[k].shape)).astype(np.float32)
    skin, free = _session(export_skinning(), args.threads), _session(export_free_skinning(), args.threads)
    blocks = free_blocks(asset, _FREE_BLOCK)
    J = len(asset.skeleton.joint_names)
    positions = np.repeat(asset.free.positions[None].astype(np.float32), F, 0)
    rotations = np.repeat(asset.free.orientations[None].astype(np.float32), F, 0)
    W = dense_weights(asset.free.joint_indices, asset.free.joint_weights, J)
    dirs = free_shapedirs(asset, feeds["betas"].shape[1])
    table, _, _, transforms = skin.run(None, feeds)
    bound = _session(export_bound_skinning(), args.threads)
    static = static_feeds(asset)
    cuts = bound_blocks(static, _BOUND_BLOCK)
    bound_feeds = [b.inputs(table, feeds["transl"]) for b in cuts]

    def free_feeds(lo, hi, joints, weights, shapedirs):
        return {"skinning_transforms": np.ascontiguousarray(transforms[:, joints]), "transl": feeds["transl"],
                "betas": feeds["betas"], "free_positions": positions[:, lo:hi], "free_rotations": rotations[:, lo:hi],
                "free_weights": weights, "free_shapedirs": shapedirs}

    block_feeds = [free_feeds(b.lo, b.hi, b.joints, b.weights, b.shapedirs) for b in blocks]
    dense_feeds = free_feeds(0, N, np.arange(J), W, dirs)

    def blocks_only():
        return [free.run(None, f) for f in block_feeds]

    def bound_only():
        return [bound.run(None, f) for f in bound_feeds]

    def player():
        skin.run(None, feeds)
        bound_only()
        return blocks_only()

    avatar = Avatar(asset, threads=args.threads)
    params = {k: feeds[k] for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose")}
    ours = np.concatenate([o[0] for o in blocks_only()], 1), np.concatenate([o[1] for o in blocks_only()], 1)
    got = avatar.pose(params, betas=feeds["betas"])
    assert np.abs(got.means[:, :N] - ours[0]).max() < 1e-5  # the player's pose is what is timed here
    runs = {"skinning, as the player runs it": player, "  skinning graph alone": lambda: skin.run(None, feeds),
            f"  free blocks alone ({len(blocks)})": blocks_only, f"  bound blocks alone ({len(cuts)})": bound_only,
            "  free: one call, 55 dense columns": lambda: free.run(None, dense_feeds),
            f"Avatar.pose ({args.threads} workers)": lambda: avatar.pose(params, betas=feeds["betas"]),
            "  without the body mesh (the player's)": lambda: avatar.pose(params, betas=feeds["betas"], body=False)}
    if args.baseline is not None:
        module = revision_module(args.baseline, "train/avatar/posing.py").Skinning()
        from dwg.export.skinning import skinning_graph

        base = _session(skinning_graph(module), args.threads)
        extra = {"free_positions": positions, "free_rotations": rotations, "free_weights": W, "free_shapedirs": dirs,
                 **{k: static[k] for k in BOUND_STATIC_INPUTS}}
        base_feeds = {i.name: dict(feeds, **extra)[i.name] for i in base.get_inputs()}
        outs = base.run(None, base_feeds)
        if "free_weights" in base_feeds:  # it skinned the free Gaussians first: the same numbers
            for a, b in zip(ours, outs[:2]):  # (q and -q are the same rotation)
                err = np.minimum(np.abs(a - b).max(-1), np.abs(a + b).max(-1))
                assert a.shape == b.shape and err.max() < 1e-4, err.max()
        runs[f"skinning graph @{args.baseline}"] = lambda: base.run(None, base_feeds)

    K = asset.free.joint_indices.shape[1]
    dense_g, topk_g = _blend_graphs(K)
    S = rng.normal(size=(F, 55, 12)).astype(np.float32)
    S_rows = np.ascontiguousarray(S.transpose(2, 0, 1).reshape(12 * F, 55))
    dense, dense_in = _session(dense_g, args.threads), {"weights": W, "transforms": S_rows}
    idx = asset.free.joint_indices.astype(np.int64)
    topk = _session(topk_g, args.threads)
    topk_in = {"indices": idx, "weights": asset.free.joint_weights, "transforms": S}
    assert np.allclose(np.take_along_axis(W, idx, 1), asset.free.joint_weights)  # the same weights both ways
    runs.update({"blend: dense matmul": lambda: dense.run(None, dense_in),
                 "blend: top-K gathers": lambda: topk.run(None, topk_in)})

    used = np.mean([len(b.joints) for b in blocks])
    print(f"{N} free + {asset.num_bound} bound Gaussians, {asset.body.points.shape[0]} body vertices, "
          f"{F} frame(s) per call, {args.threads} threads, K = {K}; {len(blocks)} free blocks of "
          f"~{_FREE_BLOCK} using {used:.1f} joints on average")
    rows = {name: [] for name in runs}
    for _ in range(3):  # interleaved rounds: drift hits all rows alike
        for name, fn in runs.items():
            rows[name].append(np.array(_ms(fn, args.repeats)) / F)
    for name, ms in rows.items():
        wall, cpu = np.min(ms, 0)
        cpu = f", CPU {cpu:6.2f}" if args.threads == 1 else ""
        print(f"  {name:36s} {wall:8.2f} ms/frame{cpu} (best of 3; wall {', '.join(f'{m[0]:.1f}' for m in ms)})")


if __name__ == "__main__":
    main()

"""Skinning graph time per frame for a large avatar, and the free Gaussians' weight blend done two ways.

    .venv/bin/python benchmarks/skinning.py [--free 100000] [--frames 1] [--threads 2] [--repeats 10]
                                            [--baseline REV]

The avatar is the template of the built-in free body with ``--free`` free Gaussians (and its
61k mesh-bound ones). Printed side by side in one run, since this machine's speed drifts:

- ``skinning graph``: the whole graph (shape, pose correctives, body mesh included) as this tree's
  ``dwg.export.skinning.export_skinning`` exports it, ms per frame;
- ``skinning graph @REV`` (with ``--baseline REV``): the same for git revision REV's
  ``train/avatar/posing.py`` (its ``Skinning`` exported the same way), its outputs checked against ours;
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
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.log_severity_level = 3
    return ort.InferenceSession(onnx, opts, providers=["CPUExecutionProvider"])


def _ms(sess, feeds, repeats) -> tuple[float, float]:
    """(wall, this thread's CPU) ms per run."""
    sess.run(None, feeds)
    t, c = time.perf_counter(), time.thread_time()
    for _ in range(repeats):
        sess.run(None, feeds)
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


def _baseline_graph(rev: str) -> bytes:
    """The skinning graph of revision ``rev``: its posing module exported as ours."""
    from dwg.export.skinning import skinning_graph

    return skinning_graph(revision_module(rev, "train/avatar/posing.py").Skinning())


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--free", type=int, default=100000)
    p.add_argument("--frames", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--baseline", metavar="REV", help="also time git revision REV's skinning graph (e.g. main)")
    args = p.parse_args(argv)

    from dwg.export.skinning import export_skinning, skinning_inputs
    from dwg.export.template_avatar import template_avatar
    from dwg.runtime.graphs import SKINNING_OUTPUTS
    from dwg.runtime.play import sample_paths
    from dwg.train.body import load_body_model
    from dwg.usd import read_avatar

    graphs = read_avatar(sample_paths()[0]).graphs
    asset = template_avatar(load_body_model(None, num_expression=10), num_free=args.free, seed=0, graphs=graphs)
    rng = np.random.default_rng(0)
    feeds = {k: v.numpy() for k, v in skinning_inputs(asset, frames=args.frames).items()}
    for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "betas"):
        feeds[k] = (0.3 * rng.normal(size=feeds[k].shape)).astype(np.float32)
    skin = _session(export_skinning(), args.threads)
    base = None if args.baseline is None else _session(_baseline_graph(args.baseline), args.threads)
    if base is not None:  # the same outputs (q and -q are the same rotation)
        for name, a, b in zip(SKINNING_OUTPUTS, skin.run(None, feeds), base.run(None, feeds)):
            err = np.abs(a - b).max(-1)
            err = np.minimum(err, np.abs(a + b).max(-1)) if "rotations" in name else err
            assert a.shape == b.shape and err.max() < 1e-4, (name, err.max())

    K = asset.free.joint_indices.shape[1]
    dense_g, topk_g = _blend_graphs(K)
    S = rng.normal(size=(args.frames, 55, 12)).astype(np.float32)
    S_rows = np.ascontiguousarray(S.transpose(2, 0, 1).reshape(12 * args.frames, 55))
    dense = (_session(dense_g, args.threads), {"weights": feeds["free_weights"], "transforms": S_rows})
    idx = asset.free.joint_indices.astype(np.int64)
    topk = (_session(topk_g, args.threads), {"indices": idx, "weights": asset.free.joint_weights, "transforms": S})
    ref = np.take_along_axis(feeds["free_weights"], idx, 1)
    assert np.allclose(ref, asset.free.joint_weights)  # the same weights both ways

    print(f"{asset.num_free} free + {asset.num_bound} bound Gaussians, {asset.body.points.shape[0]} body vertices, "
          f"{args.frames} frame(s) per call, {args.threads} threads, K = {K}")
    rows = {"skinning graph": []}
    if base is not None:
        rows[f"skinning graph @{args.baseline}"] = []
    rows.update({"blend: dense matmul": [], "blend: top-K gathers": []})
    runs = {"skinning graph": (skin, feeds), f"skinning graph @{args.baseline}": (base, feeds),
            "blend: dense matmul": dense, "blend: top-K gathers": topk}
    for _ in range(3):  # interleaved rounds: drift hits all rows alike
        for name in rows:
            rows[name].append(np.array(_ms(*runs[name], args.repeats)) / args.frames)
    for name, ms in rows.items():
        wall, cpu = np.min(ms, 0)
        cpu = f", CPU {cpu:6.2f}" if args.threads == 1 else ""
        print(f"  {name:28s} {wall:8.2f} ms/frame{cpu} (best of 3; wall {', '.join(f'{m[0]:.1f}' for m in ms)})")


if __name__ == "__main__":
    main()

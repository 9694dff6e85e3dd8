"""Skinning graph time per frame for a large avatar, and the free Gaussians' weight blend done two ways.

    .venv/bin/python benchmarks/skinning.py [--free 100000] [--frames 1] [--threads 2] [--repeats 10]

The avatar is the template of the built-in free body with ``--free`` free Gaussians (and its
61k mesh-bound ones), using the sample avatar's graphs (no export here). Printed side by side in
one run, since this machine's speed drifts:

- ``skinning graph``: the whole graph (shape, pose correctives, body mesh included), ms per frame;
- ``blend: dense matmul`` vs ``blend: top-K gathers``: the step that blends the skinning transforms
  per free Gaussian, as one (N, 55) x (55, 12) product (what the graph does) or as K gathers of the
  joints' transforms with their weights (the sparse alternative), each as its own small ONNX graph.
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


def _ms(sess, feeds, repeats):
    sess.run(None, feeds)
    t = time.perf_counter()
    for _ in range(repeats):
        sess.run(None, feeds)
    return (time.perf_counter() - t) / repeats * 1000.0


def _blend_graphs(K: int) -> tuple[bytes, bytes]:
    import torch
    from torch.export import Dim

    class Dense(torch.nn.Module):
        def forward(self, weights, transforms):
            return torch.matmul(weights, transforms)

    class TopK(torch.nn.Module):
        def forward(self, indices, weights, transforms):
            acc = weights[:, 0:1] * torch.index_select(transforms, 1, indices[:, 0])
            for k in range(1, K):
                acc = acc + weights[:, k:k + 1] * torch.index_select(transforms, 1, indices[:, k])
            return acc

    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    n, f = Dim("n", min=2), Dim("f", min=1)
    out = []
    for module, args, dyn in ((Dense(), (torch.rand(5, 55), torch.rand(2, 55, 12)), ({0: n}, {0: f})),
                              (TopK(), (torch.randint(0, 55, (5, K)), torch.rand(5, K), torch.rand(2, 55, 12)),
                               ({0: n}, {0: n}, {0: f}))):
        buf = io.BytesIO()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, args, dynamo=True, opset_version=18, dynamic_shapes=dyn,
                              external_data=False, verbose=False).save(buf)
        out.append(buf.getvalue())
    return out[0], out[1]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--free", type=int, default=100000)
    p.add_argument("--frames", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=10)
    args = p.parse_args(argv)

    from dwg.export.skinning import skinning_inputs
    from dwg.export.template_avatar import template_avatar
    from dwg.runtime.play import sample_paths
    from dwg.train.body import load_body_model
    from dwg.usd import read_avatar

    graphs = read_avatar(sample_paths()[0]).graphs
    asset = template_avatar(load_body_model(None, num_expression=10), num_free=args.free, seed=0, graphs=graphs)
    rng = np.random.default_rng(0)
    feeds = {k: v.numpy() for k, v in skinning_inputs(asset, frames=args.frames).items()}
    for k in ("global_orient", "body_pose", "left_hand_pose", "right_hand_pose", "betas"):
        feeds[k] = (0.3 * rng.normal(size=feeds[k].shape)).astype(np.float32)
    skin = _session(graphs["skinning"].onnx, args.threads)

    K = asset.free.joint_indices.shape[1]
    dense_g, topk_g = _blend_graphs(K)
    S = rng.normal(size=(args.frames, 55, 12)).astype(np.float32)
    dense = (_session(dense_g, args.threads), {"weights": feeds["free_weights"], "transforms": S})
    idx = asset.free.joint_indices.astype(np.int64)
    topk = (_session(topk_g, args.threads), {"indices": idx, "weights": asset.free.joint_weights, "transforms": S})
    ref = np.take_along_axis(feeds["free_weights"], idx, 1)
    assert np.allclose(ref, asset.free.joint_weights)  # the same weights both ways

    print(f"{asset.num_free} free + {asset.num_bound} bound Gaussians, {asset.body.points.shape[0]} body vertices, "
          f"{args.frames} frame(s) per call, {args.threads} threads, K = {K}")
    rows = {"skinning graph": [], "blend: dense matmul": [], "blend: top-K gathers": []}
    for _ in range(3):  # interleaved rounds: drift hits all rows alike
        rows["skinning graph"].append(_ms(skin, feeds, args.repeats) / args.frames)
        rows["blend: dense matmul"].append(_ms(*dense, args.repeats) / args.frames)
        rows["blend: top-K gathers"].append(_ms(*topk, args.repeats) / args.frames)
    for name, ms in rows.items():
        print(f"  {name:22s} {min(ms):8.2f} ms/frame (best of 3; all {', '.join(f'{m:.1f}' for m in ms)})")


if __name__ == "__main__":
    main()

"""NRDeform graph time per frame (a trained avatar's per-frame network), this tree's export against
another revision's, in one interleaved run (this machine's speed drifts).

    .venv/bin/python benchmarks/nrdeform.py [--free 100000] [--frames 1 8] [--threads 1 2] [--repeats 7]
                                            [--baseline REV]

The network is NRDeform at the paper's size (64-wide, 4 hidden layers) with random weights and
non-zero heads; its ``nrdeform`` graph is exported as ``dwg.export.trained_graphs.export_nrdeform``
does, and with ``--baseline REV`` also from revision REV's ``train/avatar/graph_modules.py`` (its
``NRDeformGraph``, exported the same way; default HEAD). Both graphs' offsets are checked against
``NRDeform.from_features`` (<= 1e-5). Each row: ms per frame, min and median over the repeats, and
with one thread that thread's CPU ms (onnxruntime then computes on the calling thread).
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from skinning import _session, revision_module  # benchmarks/skinning.py (this folder is on the path as a script)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--free", type=int, default=100000)
    p.add_argument("--frames", type=int, nargs="+", default=[1, 8])
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--baseline", metavar="REV", default="HEAD")
    args = p.parse_args(argv)

    import torch
    from torch.export import Dim

    from dwg.export.skinning import _export
    from dwg.export.trained_graphs import export_nrdeform
    from dwg.runtime.graphs import NRDEFORM_INPUTS, NRDEFORM_OUTPUTS
    from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig

    torch.manual_seed(0)
    net = NRDeform(NRDeformConfig(log2_table_size=8))  # the table size does not enter this graph
    with torch.no_grad():
        net.heads.weight.normal_(0, 0.1)
        net.heads.bias.normal_(0, 0.1)
    base = revision_module(args.baseline, "train/avatar/graph_modules.py").NRDeformGraph(net).eval()
    with torch.no_grad():
        base_onnx = _export(base, (torch.randn(6, net.first.out_features), torch.zeros(2, 63)), NRDEFORM_INPUTS,
                            NRDEFORM_OUTPUTS, ({0: Dim("free", min=2)}, {0: Dim("frames", min=1)}))
    graphs = {"nrdeform graph": export_nrdeform(net), f"nrdeform graph @{args.baseline}": base_onnx}
    rng = np.random.default_rng(0)
    feats = rng.normal(0, 0.5, (args.free, net.first.out_features)).astype(np.float32)
    print(f"{args.free} free Gaussians, NRDeform {net.first.out_features} wide")
    for frames in args.frames:
        pose = rng.normal(0, 0.5, (frames, 63)).astype(np.float32)
        feeds = {"deform_features": feats, "body_pose": pose}
        with torch.no_grad():
            want = [w.numpy() for w in net.from_features(torch.as_tensor(feats), net.pose_features(torch.as_tensor(pose)))]
        for threads in args.threads:
            sessions = {k: _session(g, threads) for k, g in graphs.items()}
            for name, s in sessions.items():
                err = max(float(np.abs(g - w).max()) for g, w in zip(s.run(None, feeds), want))
                assert err <= 1e-5, (name, err)
            wall = {k: [] for k in sessions}
            cpu = {k: [] for k in sessions}
            for _ in range(args.repeats):  # interleaved: drift hits both rows alike
                for name, s in sessions.items():
                    t, c = time.perf_counter(), time.thread_time()
                    s.run(None, feeds)
                    wall[name].append((time.perf_counter() - t) * 1000.0 / frames)
                    cpu[name].append((time.thread_time() - c) * 1000.0 / frames)
            for name in sessions:
                c = f", CPU {min(cpu[name]):6.2f}" if threads == 1 else ""
                print(f"  {frames} frame(s)/call, {threads} thread(s): {name:28s} min {min(wall[name]):6.2f} "
                      f"median {np.median(wall[name]):6.2f} ms/frame{c}")


if __name__ == "__main__":
    main()

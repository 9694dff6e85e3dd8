"""Stage II and trained-avatar costs, ours vs the reference path, in one run (extraction and KNN
smoothing: benchmarks/stage2_build.py).

- asset: a trained-avatar .usdz with N free Gaussians and a paper-size field (16 levels x 2 features,
  2^19 tables) and NRDeform (2^19 tables): package size and Avatar.load time, float32 tables vs
  float16 field tables (``dwg-export --half-field``), and the field graph's float16 error.
- play: seconds per posed + splatted 512x512 frame with the trained NRDeform on, and NRDeform's share
  (the "deformation" timing), vs the same avatar with the identity deformer (the reference: a
  template avatar's per-frame cost), one frame per call; and "play fps", dwg-play's own loop on the
  avatar (benchmarks/play.py ``run_clip``: chunks of 8 frames posed ahead, an mp4 encoded on its own
  thread) over ``--play-frames`` of the sample motion, frames per second after the first frame.
- step: seconds per Stage II step at 512 with the stand-in guidance or real-size random-weight SD 1.5
  UNet + ControlNet (``--models sd15``, the layout of benchmarks/train_step.py).

    .venv/bin/python benchmarks/stage2.py --free 100000 300000 --frames 4
    .venv/bin/python benchmarks/stage2.py --what step --models sd15 --steps 2
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import tempfile
import time

import numpy as np
import torch


def synthetic_model(n_free: int, body, seed: int = 0):
    """An H3GA with n_free Gaussians scattered around the canonical body, a paper-size random field
    and NRDeform (random heads, so the offsets are not zero), hands bound."""
    from dwg.runtime.avatar import skinning_order
    from dwg.train.avatar.h3ga import H3GA
    from dwg.train.avatar.nrdeform import NRDeform, NRDeformConfig
    from dwg.train.canonical import canonical_placement
    from dwg.train.nerf.field import NGPField

    pose, transl = canonical_placement(body)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        v = body(body_pose=torch.as_tensor(pose, dtype=torch.float32)[None],
                 transl=torch.as_tensor(transl, dtype=torch.float32)[None]).vertices[0]
    pts = v[torch.randint(0, len(v), (n_free,), generator=g)] + 0.01 * torch.randn(n_free, 3, generator=g)
    W = body.lbs_weights[torch.randint(0, len(v), (n_free,), generator=g)]
    top = torch.topk(W, 8, dim=1)
    W8 = torch.zeros_like(W).scatter_(1, top.indices, top.values)
    W8 = W8 / W8.sum(1, keepdim=True)
    field = NGPField(num_levels=16, log2_table_size=19, finest_resolution=4096.0, bound=2.0, hidden_dim=64)
    with torch.no_grad():
        field.encoding.embeddings.uniform_(-1e-1, 1e-1, generator=g)
    nrd = NRDeform(NRDeformConfig(), centre=tuple(-transl))
    with torch.no_grad():
        nrd.heads.weight.normal_(0, 0.1, generator=g)
    order = skinning_order(W8.numpy())  # as Stage II stores them
    return H3GA(body, field, pts.numpy()[order], W8.numpy()[order], nrd, pose, transl,
                ("left_hand", "right_hand")).eval()


def bench_asset_and_play(sizes, frames, size, play_frames):
    from play import run_clip  # benchmarks/play.py (this folder is on the path when run as a script)

    from dwg.export.skinning import export_identity_deform
    from dwg.export.trained_avatar import trained_avatar
    from dwg.export.trained_graphs import export_field
    from dwg.runtime import Avatar
    from dwg.runtime.graphs import GRAPH_INTERFACES
    from dwg.runtime.play import sample_paths
    from dwg.train.body import load_body_model
    from dwg.usd import GraphRecord, write_avatar

    body = load_body_model()
    print(f"{'free':>8} {'tables':>7} {'MB':>7} {'load s':>7} {'field err':>9} | {'frame s':>8} {'fps':>6} "
          f"{'nrdeform s':>10} {'share':>6} | {'identity frame s':>16} | {'play fps':>8}")
    rng = np.random.default_rng(0)
    for n in sizes:
        model = synthetic_model(n, body)
        with tempfile.TemporaryDirectory() as tmp:
            for half in (False, True):
                asset = trained_avatar(model, "bench", half_field=half)
                path = os.path.join(tmp, f"a{int(half)}.usdz")
                write_avatar(asset, path)
                mb = os.path.getsize(path) / 2**20
                t = time.perf_counter()
                av = Avatar.load(path)
                load = time.perf_counter() - t
                err = 0.0
                if half:
                    import onnxruntime as ort

                    full = ort.InferenceSession(export_field(model), providers=["CPUExecutionProvider"])
                    x = asset.free.positions[:20000]
                    a = full.run(None, {"positions": x})
                    b = av.sessions["field"].run(None, {"positions": x})
                    err = max(float(np.abs(p - q).max()) for p, q in zip(a, b))
                poses = {"body_pose": (0.3 * rng.standard_normal((frames, 63))).astype(np.float32),
                         "global_orient": np.zeros((frames, 3), np.float32)}
                # Reference: the same avatar with the identity deformer (a template avatar's frame).
                ident = Avatar(dataclasses.replace(asset, graphs={
                    "skinning": asset.graphs["skinning"], "free_skinning": asset.graphs["free_skinning"],
                    "nrdeform": GraphRecord(export_identity_deform(), GRAPH_INTERFACES["nrdeform"])}), path)
                frame, nrd = _frame_seconds(av, poses, size)
                ident_frame, _ = _frame_seconds(ident, poses, size)
                # dwg-play's own loop (posing a chunk ahead, encoding on its own threads), steady rate.
                _, stages = run_clip(path, sample_paths()[1], play_frames, size)
                print(f"{n:>8} {'fp16' if half else 'fp32':>7} {mb:>7.1f} {load:>7.2f} {err:>9.2e} | {frame:>8.3f} "
                      f"{1 / frame:>6.1f} {nrd:>10.3f} {nrd / frame:>6.0%} | {ident_frame:>16.3f} | "
                      f"{stages['steady fps']:>8.1f}")


def _frame_seconds(avatar, poses, size):
    """(seconds per posed + splatted frame, one frame per call; NRDeform's seconds of it)."""
    cam = avatar.front_camera(size)
    one = lambda f: {k: v[f:f + 1] for k, v in poses.items()}  # noqa: E731
    avatar.render(avatar.pose(one(0)), 0, cam)  # warm-up (kernels compile, sessions open)
    avatar.timings = dict.fromkeys(avatar.timings, 0.0)
    frames = len(poses["body_pose"])
    t = time.perf_counter()
    for f in range(frames):
        avatar.render(avatar.pose(one(f)), 0, cam)
    return (time.perf_counter() - t) / frames, avatar.timings["deformation"] / frames


def bench_step(models: str, steps: int, resolution: int):
    from dwg.train.body import load_body_model
    from dwg.train.run import LoopConfig, RunLoop
    from dwg.train.stage2 import Stage2System, build_stage2_config

    body = load_body_model()
    model = synthetic_model(100_000, body)
    with tempfile.TemporaryDirectory() as tmp:
        if models == "sd15":
            import sys

            sys.path.insert(0, os.path.dirname(__file__))
            from train_step import sd15_models

            gm = sd15_models("cpu", torch.float32, tmp)
        else:
            from dwg.train.guidance.loading import load_guidance_models
            from dwg.train.guidance.standin import build_standin

            gm = load_guidance_models(*map(str, build_standin(tmp)))
        cfg = build_stage2_config("paper", overrides={"prompt": "a knight", "device": "cpu", "resolution": resolution,
                                                      "guidance.resolution": resolution, "expressions": False})
        system = Stage2System(cfg, model.field, body, model=model.train(), guidance_models=gm)
        loop = RunLoop(system, tmp, {}, LoopConfig(), progress=False)
        loop.train_step()  # warm-up
        t = time.perf_counter()
        for _ in range(steps):
            loop.train_step()
        print(f"stage 2 step at {resolution}, {models} guidance, 100k free + {model.num_bound} bound: "
              f"{(time.perf_counter() - t) / steps:.2f} s/step")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--what", nargs="+", default=["asset"], choices=["asset", "step"])
    ap.add_argument("--free", type=int, nargs="+", default=[100_000, 300_000])
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--play-frames", type=int, default=60, help="frames of the dwg-play row (the sample motion)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--models", default="standin", choices=["standin", "sd15"])
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if "asset" in args.what:
        bench_asset_and_play(args.free, args.frames, args.size, args.play_frames)
    if "step" in args.what:
        bench_step(args.models, args.steps, args.size)


if __name__ == "__main__":
    main()

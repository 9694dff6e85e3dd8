"""Per-stage cost of reenactment's video stages (no avatar yet): decode, person removal, composite, encode.

Makes a synthetic clip (textured background, a moving person-sized box, AAC audio) at the given
size, then times per frame: PyAV decode; the static-camera removal (MedianBackground.add per frame,
background() once, pasting it under the mask) next to the reference that holds every frame in memory
(np.nanmedian over all frames), with the bytes each holds; per-frame Telea inpainting (moving
camera); the premultiplied over; and the H.264 encode with the audio copied.

    .venv/bin/python benchmarks/reenact_stages.py --size 1280x720 --frames 16
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import numpy as np


def make_clip(path, W, H, n, fps=Fraction(30)):
    """The clip, written by the reenactment tests' own clip maker; returns the background and masks."""
    test_file = Path(__file__).parents[1] / "tests" / "test_reenact.py"
    spec = importlib.util.spec_from_file_location("test_reenact", test_file)
    tests = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tests)
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:H, 0:W]
    bg = np.stack([(xx // 3) % 256, (yy // 2) % 256, ((xx + yy) // 4) % 256], -1).astype(np.uint8)
    masks = []
    for i in range(n):
        m = np.zeros((H, W), bool)
        x0 = int(W * 0.2 + i * W * 0.4 / n)
        m[int(H * 0.15):int(H * 0.95), x0:x0 + W // 8] = True
        masks.append(m)

    def frame(i):
        f = bg.copy()
        f[masks[i]] = rng.integers(0, 256, 3)
        return f

    tests._source_clip(path, n, fps, (W, H), frame=frame)
    return bg, masks


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--capacity", type=int, default=24)
    args = ap.parse_args(argv)
    W, H = (int(x) for x in args.size.split("x"))
    from dwg.runtime.reenact import AudioMp4Writer, MedianBackground, VideoReader, dilate, inpaint, over, remove_person

    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "src.mp4")
        bg_true, masks = make_clip(src, W, H, args.frames)
        t = {}
        with VideoReader(src) as r:
            t0 = time.perf_counter()
            frames = list(r)
            t["decode"] = time.perf_counter() - t0
        n = len(frames)
        import cv2
        t0 = time.perf_counter()
        grown = [dilate(m, 26) for m in masks]  # the no-body-mesh radius at 1280x720
        t["dilate r=26 (mask box only)"] = time.perf_counter() - t0
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (53, 53))
        t0 = time.perf_counter()
        ref_grown = [cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in masks]
        t["reference: dilate r=26 whole frame"] = time.perf_counter() - t0
        assert all((a == b).all() for a, b in zip(grown, ref_grown))
        masks = [dilate(m, 8) for m in masks]

        warm = MedianBackground(2, 2, capacity=2)  # load the compiled kernels outside the timings
        warm.add(frames[0][:2, :2], masks[0][:2, :2])
        warm.background()
        mb = MedianBackground(H, W, capacity=args.capacity)
        t0 = time.perf_counter()
        for f, m in zip(frames, masks):
            mb.add(f, m)
        t["median add"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        clean, unseen = mb.background()
        t["median background (once)"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        restored = [remove_person(f, m, clean) for f, m in zip(frames, masks)]
        t["paste background"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f, m in zip(frames, masks):
            ref_paste = f.copy()
            ref_paste[m] = clean[m]
        t["reference: paste by boolean indexing"] = time.perf_counter() - t0
        err = np.mean([np.abs(o.astype(np.float32) - bg_true)[m].mean() for o, m in zip(restored, masks)])

        t0 = time.perf_counter()
        stack = np.stack(frames).astype(np.float32)
        stack[np.stack(masks)] = np.nan
        ref = np.nanmedian(stack, axis=0)
        t["reference: nanmedian of all frames (once)"] = time.perf_counter() - t0
        ref_bytes = stack.nbytes
        del stack, ref

        k = min(n, 4)
        t0 = time.perf_counter()
        for f, m in zip(frames[:k], masks[:k]):
            inpaint(f, m)
        t["inpaint per frame (moving camera)"] = (time.perf_counter() - t0) * n / k
        t0 = time.perf_counter()
        for f, m in zip(frames[:k], masks[:k]):
            inpaint(f, m, scale=2)
        t["inpaint per frame, half-size fill"] = (time.perf_counter() - t0) * n / k

        rng = np.random.default_rng(1)
        a = (rng.random((H, W, 1)) > 0.6).astype(np.float32)
        rgba = np.concatenate([rng.random((H, W, 3)).astype(np.float32) * a, a], -1)
        t0 = time.perf_counter()
        comps = [over(rgba, f) for f in restored]
        t["over"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f in restored:
            over(rgba, f, out=f)
        t["over, in place"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        for f in restored:  # numpy: C * 255 + (1 - alpha) * bg, rounded, over the whole frame
            ref = (1.0 - rgba[..., 3:4]) * f
            ref += rgba[..., :3] * 255.0
            ref += 0.5
            np.clip(ref, 0.0, 255.0, out=ref)
            ref = ref.astype(np.uint8)
        t["reference: numpy over"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        with AudioMp4Writer(os.path.join(tmp, "out.mp4"), W, H, Fraction(30), audio_from=src) as w:
            for c in comps:
                w.write(c)
        t["encode + audio copy"] = time.perf_counter() - t0

    print(f"reenact stages at {W}x{H}, {n} frames (ms per frame unless 'once'), load {os.getloadavg()[0]:.2f}")
    for name, sec in t.items():
        print(f"  {name:42s} {1e3 * sec / (1 if 'once' in name else n):9.1f}")
    print(f"  static removal mean error in the mask: {err:.2f}/255; unseen pixels: {int(unseen.sum())}")
    print(f"  memory held: reservoir {mb.nbytes / 2**20:.0f} MB (any length) vs "
          f"all frames in memory {ref_bytes / 2**20:.0f} MB ({n} frames; grows with the video)")


if __name__ == "__main__":
    main()

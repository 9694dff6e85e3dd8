"""Render the culled OpenPose skeleton of the free body (A-pose) from the front, the side and the back.

    .venv/bin/python benchmarks/preview_skeleton.py [--out benchmarks/figures/skeleton_strip.png]

Top row: the ControlNet conditioning images exactly as training feeds them. Bottom row: the same
over the body's projected vertices (grey), so a person can check that the skeleton sits on the
body and that culling hides the face from behind.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from skeleton import body_scene  # noqa: E402  (benchmarks/skeleton.py, same folder)

from dwg.runtime.cameras import spherical_camera  # noqa: E402
from dwg.train.cameras import view_prompt  # noqa: E402
from dwg.train.occlusion import OcclusionCuller  # noqa: E402
from dwg.train.openpose import skeleton_image  # noqa: E402

VIEWS = ((0.0, "front"), (90.0, "left side"), (180.0, "back"), (270.0, "right side"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "figures" / "skeleton_strip.png"))
    ap.add_argument("--size", type=int, default=320)
    args = ap.parse_args(argv)

    kp, V, F, label = body_scene()
    centre = 0.5 * (V.min(0) + V.max(0))
    culler = OcclusionCuller(V, F)
    top, bottom = [], []
    for az, name in VIEWS:
        cam = spherical_camera(2.4, az, 85.0, 55.0, centre, args.size, args.size)
        img = skeleton_image(kp, V, F, cam, culler=culler)
        assert view_prompt("P", az, 85.0) == f"{name} view of P"
        uv, depth = cam.project(V)
        ok = (depth > 0) & (uv >= 0).all(1) & (uv[:, 0] < cam.width) & (uv[:, 1] < cam.height)
        under = np.zeros_like(img)
        px = np.floor(uv[ok]).astype(int)
        under[px[:, 1], px[:, 0]] = 70
        over = np.where(img.any(axis=-1, keepdims=True), img, under)
        for panel in (img, over):
            cv2.putText(panel, name, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (200, 200, 200), 1, cv2.LINE_AA)
        top.append(img)
        bottom.append(over)
    strip = np.concatenate([np.concatenate(top, 1), np.concatenate(bottom, 1)], 0)
    cv2.putText(strip, label, (8, strip.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1, cv2.LINE_AA)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.stem + ".tmp" + out.suffix)
    cv2.imwrite(str(tmp), cv2.cvtColor(strip, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    os.replace(tmp, out)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB, {strip.shape[1]}x{strip.shape[0]}) from {label}")


if __name__ == "__main__":
    main()

"""Preview strip of the free body: front / side / back of the rest pose and a few poses, with the 68
face landmarks drawn, plus a face close-up. Painter's-algorithm shaded triangles with OpenCV.

    .venv/bin/python benchmarks/preview_body.py [--model train/body/data/freebody.npz]
                                                [--out benchmarks/figures/body_preview.png]

Posing uses the `smplx` package (dev oracle) so the preview checks the npz the way users load it.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = ROOT / "train/body/data/freebody.npz"
DEFAULT_OUT = ROOT / "benchmarks/figures/body_preview.png"


def _yaw(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def render(verts, faces, points=(), yaw=0.0, size=(360, 480), centre=None, half_height=None,
           colours=None, radius=2):
    """Orthographic view from +Z after turning the body by `yaw` degrees about y; returns BGR uint8.
    points: list of ((N,3) array, BGR colour) drawn on top of the mesh (hidden ones too)."""
    W, H = size
    R = _yaw(yaw)
    v = verts @ R.T
    if centre is None:
        centre = (v.min(0) + v.max(0)) / 2
    else:
        centre = np.asarray(centre) @ R.T
    if half_height is None:
        half_height = (v[:, 1].max() - v[:, 1].min()) / 2 * 1.05
    s = (H / 2) / half_height

    def proj(p):
        return np.stack([W / 2 + (p[:, 0] - centre[0]) * s, H / 2 - (p[:, 1] - centre[1]) * s], 1)

    uv = proj(v)
    tri = v[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True) + 1e-12
    facing = n[:, 2] > 0
    light = np.array([0.3, 0.4, 1.0])
    light /= np.linalg.norm(light)
    # Shade in 12 steps: flat bands keep the PNG small.
    shade = np.round((np.clip(n @ light, 0, 1) * 0.75 + 0.25) * 12) / 12
    order = np.argsort(tri[:, :, 2].mean(1))
    img = np.full((H, W, 3), 255, np.uint8)
    base = np.array([170, 190, 215.0]) if colours is None else None
    pix = np.round(uv[faces] * 4).astype(np.int32)
    for i in order:
        if not facing[i]:
            continue
        col = (base if colours is None else colours[i]) * shade[i]
        cv2.fillConvexPoly(img, pix[i], tuple(float(c) for c in col), lineType=cv2.LINE_8, shift=2)
    for pts, colour in points:
        p = np.asarray(pts) @ R.T
        q = proj(p)
        for x, y in q:
            cv2.circle(img, (int(round(x)), int(round(y))), radius, colour, -1, lineType=cv2.LINE_AA)
    return img


def _smplx_pose(model_path, body_pose=None, jaw=None, expression=None):
    import smplx
    import torch

    m = smplx.SMPLX(str(model_path), use_pca=False, use_face_contour=True,
                     num_betas=300, num_expression_coeffs=100, ext="npz")
    kw = {}
    if body_pose is not None:
        kw["body_pose"] = torch.tensor(body_pose, dtype=torch.float32).reshape(1, 63)
    if jaw is not None:
        kw["jaw_pose"] = torch.tensor(jaw, dtype=torch.float32).reshape(1, 3)
    if expression is not None:
        kw["expression"] = torch.tensor(expression, dtype=torch.float32).reshape(1, 100)
    with torch.no_grad():
        out = m(**kw)
    return out.vertices[0].numpy(), out.joints[0].numpy(), m.faces.astype(np.int64)


def poses():
    """(label, body_pose (21,3)) pairs: rest, A-pose, arms raised, a knee bent."""
    from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES as N

    def bp(**rot):
        p = np.zeros((21, 3))
        for name, r in rot.items():
            p[N.index(name) - 1] = r
        return p
    return [
        ("rest", bp()),
        ("A-pose", bp(left_shoulder=[0, 0, -0.8], right_shoulder=[0, 0, 0.8])),
        ("arms raised", bp(left_shoulder=[0, 0, 1.2], right_shoulder=[0, 0, -1.2],
                           left_elbow=[0, -0.6, 0], right_elbow=[0, 0.6, 0])),
        ("knee bent", bp(left_hip=[-1.2, 0, 0], left_knee=[1.6, 0, 0], right_shoulder=[0, 0, 0.8],
                         left_shoulder=[0, 0, -0.8], spine2=[0.2, 0, 0])),
    ]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    from dwg.runtime.smplx_tables import LANDMARK_START, NUM_OUTPUTS, EXTRA_JOINT_VERTEX_IDS

    tiles = []
    label_font = cv2.FONT_HERSHEY_SIMPLEX
    for k, (label, pose) in enumerate(poses()):
        v, j, f = _smplx_pose(args.model, pose)
        lm = j[LANDMARK_START:NUM_OUTPUTS]
        views = [(0, "front"), (90, "side"), (180, "back")] if k == 0 else [(0, "front"), (60, "3/4")]
        centre = (v.min(0) + v.max(0)) / 2
        centre[1] = 0.5 * (v[:, 1].min() + v[:, 1].max())
        for yaw, vname in views:
            img = render(v, f, [(j[:55], (0, 0, 200)), (v[EXTRA_JOINT_VERTEX_IDS], (200, 0, 0)),
                                (lm, (0, 160, 0))], yaw=yaw, size=(200, 340), centre=centre,
                         half_height=1.05, radius=2)
            cv2.putText(img, f"{label} {vname}", (6, 18), label_font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
            tiles.append(img)
    # Face close-ups: the 68 landmarks at rest, then with the neck turned 35 degrees (the dynamic jaw
    # contour follows the silhouette), then an open jaw with a smile expression.
    v, j, f = _smplx_pose(args.model)
    head = j[15]
    for turn in (0, 35):
        pose = np.zeros((21, 3))
        pose[11, 1] = np.radians(turn)  # neck (joint 12)
        v, j, f = _smplx_pose(args.model, pose)
        lm = j[LANDMARK_START:NUM_OUTPUTS]
        img = render(v, f, [(lm[:51], (0, 160, 0)), (lm[51:], (0, 0, 220)),
                            (v[EXTRA_JOINT_VERTEX_IDS[:5]], (200, 0, 0))], size=(200, 340),
                     centre=[lm[:, 0].mean(), head[1] + 0.03, head[2]], half_height=0.16, radius=3)
        cv2.putText(img, f"face, neck {turn}", (6, 18), label_font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(img)
    expr = np.zeros(100)
    expr[24] = 0.6  # jawOpen
    expr[43] = expr[44] = 1.0  # mouthSmileLeft/Right
    v, j, f = _smplx_pose(args.model, jaw=[0.25, 0, 0], expression=expr)
    lm = j[LANDMARK_START:NUM_OUTPUTS]
    img = render(v, f, [(lm, (0, 160, 0))], size=(200, 340), centre=head + [0, 0.03, 0],
                 half_height=0.16, radius=3)
    cv2.putText(img, "jaw + smile", (6, 18), label_font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    tiles.append(img)
    rows = [np.concatenate(tiles[i:i + 7], 1) for i in range(0, len(tiles), 7)]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    strip = np.concatenate(rows, 0)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".tmp.png")
    cv2.imwrite(str(tmp), strip, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    tmp.replace(args.out)
    print(f"wrote {args.out} ({args.out.stat().st_size // 1024} KB, {strip.shape[1]}x{strip.shape[0]})")


if __name__ == "__main__":
    main()

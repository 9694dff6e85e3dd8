"""OpenPose skeleton images for ControlNet conditioning (the ControlNet v1.1 openpose annotator's conventions).

``draw_openpose`` reproduces the ControlNet v1.1 openpose annotator's drawing (the images
``lllyasviel/control_v11p_sd15_openpose`` was trained on) with OpenCV alone: on a black RGB
canvas, body limbs as filled ellipses at 0.6 of the limb colour, then body points, then hand
edges and points, then white face dots. Keypoints are 2D pixel coordinates in the camera
convention of ``dwg.runtime.cameras`` (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5));
truncating them gives the OpenCV integer pixel that contains them, which is what the annotator
draws at. NaN marks a point not to draw; a limb or edge is drawn only when both ends are.

``project_keypoints`` and ``skeleton_image`` hide face and hand keypoints that the posed body
mesh covers (``dwg.train.occlusion.OcclusionCuller``), so the skeleton does not show, say, a nose
from behind (the DreamWaltz-G paper's occlusion culling): a keypoint more than 0.02 m (face
points) or 0.2 m (hand points) behind the first hit of the ray from the camera centre is hidden.
Body points are never culled (the annotator sees through self-occlusion there).
"""
from __future__ import annotations

import colorsys

import cv2
import numpy as np

from dwg.runtime.cameras import Camera
from dwg.runtime.smplx_tables import OPENPOSE_BODY18_FACE_POINTS
from dwg.train.occlusion import OcclusionCuller, SkeletonError

__all__ = ["SkeletonError", "draw_openpose", "cull_thresholds", "project_keypoints", "skeleton_image"]


# Body-18 limbs (0-based point pairs, OpenPose order); drawn in this order, later over earlier.
OPENPOSE_LIMBS = np.array(
    [[1, 2], [1, 5], [2, 3], [3, 4], [5, 6], [6, 7], [1, 8], [8, 9], [9, 10], [1, 11], [11, 12], [12, 13],
     [1, 0], [0, 14], [14, 16], [0, 15], [15, 17]], dtype=np.int64)
# Colour of body point i and of limb i (RGB).
OPENPOSE_COLORS = np.array(
    [[255, 0, 0], [255, 85, 0], [255, 170, 0], [255, 255, 0], [170, 255, 0], [85, 255, 0], [0, 255, 0],
     [0, 255, 85], [0, 255, 170], [0, 255, 255], [0, 170, 255], [0, 85, 255], [0, 0, 255], [85, 0, 255],
     [170, 0, 255], [255, 0, 255], [255, 0, 170], [255, 0, 85]], dtype=np.uint8)
# The annotator draws limbs at full colour and then multiplies the canvas by 0.6 and truncates
# to uint8 before drawing anything else; on a black canvas that equals drawing these colours.
OPENPOSE_LIMB_COLORS = (OPENPOSE_COLORS[: len(OPENPOSE_LIMBS)].astype(np.float64) * 0.6).astype(np.uint8)

# Hand-21: wrist 0, then thumb 1-4, index 5-8, middle 9-12, ring 13-16, pinky 17-20.
OPENPOSE_HAND_EDGES = np.array(
    [[0, 1], [1, 2], [2, 3], [3, 4], [0, 5], [5, 6], [6, 7], [7, 8], [0, 9], [9, 10], [10, 11], [11, 12],
     [0, 13], [13, 14], [14, 15], [15, 16], [0, 17], [17, 18], [18, 19], [19, 20]], dtype=np.int64)
# Edge i is hsv(i / 20, 1, 1); OpenCV rounds the float colour to nearest, so do we.
OPENPOSE_HAND_EDGE_COLORS = np.rint(
    np.array([colorsys.hsv_to_rgb(i / len(OPENPOSE_HAND_EDGES), 1.0, 1.0) for i in range(len(OPENPOSE_HAND_EDGES))])
    * 255.0).astype(np.uint8)
OPENPOSE_HAND_POINT_COLOR = (0, 0, 255)
OPENPOSE_FACE_COLOR = (255, 255, 255)

# Sizes at 512 x 512; other sizes scale by ((H + W) / 2) / 512.
BODY_STICK_WIDTH = 4  # half-width of a limb ellipse
BODY_POINT_RADIUS = 4
HAND_EDGE_THICKNESS = 2
HAND_POINT_RADIUS = 4
FACE_POINT_RADIUS = 3

# Occlusion thresholds (metres behind the first hit before a keypoint counts as hidden).
FACE_CULL_THRESHOLD = 0.02
HAND_CULL_THRESHOLD = 0.2

_PARTS = (("body", 18), ("left_hand", 21), ("right_hand", 21), ("face", 68))


def scaled_size(base: int, width: int, height: int) -> int:
    """A drawing size at ``width`` x ``height``: ``base`` x ((H + W) / 2) / 512, rounded, at least 1."""
    return max(1, int(round(base * 0.5 * (width + height) / 512.0)))


def _points(name: str, pts, n: int) -> np.ndarray | None:
    if pts is None:
        return None
    pts = np.asarray(pts, dtype=np.float64)
    if pts.shape != (n, 2):
        raise SkeletonError(f"draw_openpose: {name} must have shape ({n}, 2) pixel coordinates, got {pts.shape}")
    return pts


def _pixel(p: np.ndarray) -> tuple[int, int]:
    # The OpenCV pixel containing p (floor; p is finite and on or near the canvas).
    return int(np.floor(p[0])), int(np.floor(p[1]))


def draw_openpose(body, left_hand, right_hand, face, width: int, height: int) -> np.ndarray:
    """Draw one person's OpenPose skeleton.

    body: (18, 2), left_hand / right_hand: (21, 2), face: (68, 2) pixel coordinates (u, v),
      NaN where a point is not to be drawn; a whole part may be None.
    Returns (height, width, 3) uint8 RGB.
    """
    body = _points("body", body, 18)
    hands = [_points("left_hand", left_hand, 21), _points("right_hand", right_hand, 21)]
    face = _points("face", face, 68)
    canvas = np.zeros((height, width, 3), dtype=np.uint8)
    stick = scaled_size(BODY_STICK_WIDTH, width, height)

    if body is not None:
        ok = np.isfinite(body).all(axis=1)
        for i, (a, b) in enumerate(OPENPOSE_LIMBS):
            if not (ok[a] and ok[b]):
                continue
            d = body[a] - body[b]
            centre = _pixel(0.5 * (body[a] + body[b]))
            half_length = int(0.5 * np.hypot(d[0], d[1]))
            angle = int(np.degrees(np.arctan2(d[1], d[0])))
            poly = cv2.ellipse2Poly(centre, (half_length, stick), angle, 0, 360, 1)
            cv2.fillConvexPoly(canvas, poly, OPENPOSE_LIMB_COLORS[i].tolist())
        radius = scaled_size(BODY_POINT_RADIUS, width, height)
        for i in np.flatnonzero(ok):
            cv2.circle(canvas, _pixel(body[i]), radius, OPENPOSE_COLORS[i].tolist(), thickness=-1)

    thickness = scaled_size(HAND_EDGE_THICKNESS, width, height)
    radius = scaled_size(HAND_POINT_RADIUS, width, height)
    for hand in hands:
        if hand is None:
            continue
        ok = np.isfinite(hand).all(axis=1)
        for i, (a, b) in enumerate(OPENPOSE_HAND_EDGES):
            if ok[a] and ok[b]:
                cv2.line(canvas, _pixel(hand[a]), _pixel(hand[b]), OPENPOSE_HAND_EDGE_COLORS[i].tolist(),
                         thickness=thickness)
        for i in np.flatnonzero(ok):
            cv2.circle(canvas, _pixel(hand[i]), radius, OPENPOSE_HAND_POINT_COLOR, thickness=-1)

    if face is not None:
        radius = scaled_size(FACE_POINT_RADIUS, width, height)
        for i in np.flatnonzero(np.isfinite(face).all(axis=1)):
            cv2.circle(canvas, _pixel(face[i]), radius, OPENPOSE_FACE_COLOR, thickness=-1)
    return canvas


def cull_thresholds() -> dict:
    """Per-part (n,) thresholds: body inf except its face points, hands 0.2, face 0.02."""
    body = np.full(18, np.inf)
    body[OPENPOSE_BODY18_FACE_POINTS] = FACE_CULL_THRESHOLD
    return {"body": body, "left_hand": np.full(21, HAND_CULL_THRESHOLD),
            "right_hand": np.full(21, HAND_CULL_THRESHOLD), "face": np.full(68, FACE_CULL_THRESHOLD)}


def _numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor straight from BodyOutput
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def project_keypoints(keypoints3d: dict, camera: Camera, culler: OcclusionCuller | None = None) -> dict:
    """World keypoints -> pixel keypoints with NaN for points behind the camera, off-screen or culled.

    keypoints3d: {'body': (18, 3), 'left_hand': (21, 3), 'right_hand': (21, 3), 'face': (68, 3)}
      for one batch item (BodyOutput.keypoints[...][b]); missing parts are skipped.
    """
    thresholds = cull_thresholds()
    out = {}
    for name, n in _PARTS:
        if name not in keypoints3d or keypoints3d[name] is None:
            continue
        pts = _numpy(keypoints3d[name])
        if pts.shape != (n, 3):
            raise SkeletonError(f"skeleton_image: keypoints3d['{name}'] must have shape ({n}, 3), got {pts.shape}")
        uv, depth = camera.project(pts)
        keep = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
        if culler is not None:
            keep &= culler.visible(camera.centre, pts, thresholds[name])
        uv[~keep] = np.nan
        out[name] = uv
    return out


def skeleton_image(keypoints3d: dict, vertices, faces, camera: Camera, cull: bool = True,
                   culler: OcclusionCuller | None = None) -> np.ndarray:
    """The ControlNet openpose image of a posed body seen by ``camera``: (H, W, 3) uint8 RGB.

    vertices (V, 3) / faces (F, 3): the posed mesh the keypoints belong to, used for culling;
    pass a prebuilt ``culler`` to reuse one mesh's structure across several views.
    """
    if cull and culler is None:
        culler = OcclusionCuller(_numpy(vertices), np.asarray(faces))
    uv = project_keypoints(keypoints3d, camera, culler if cull else None)
    return draw_openpose(uv.get("body"), uv.get("left_hand"), uv.get("right_hand"), uv.get("face"),
                         camera.width, camera.height)

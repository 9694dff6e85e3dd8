"""The tracked person's silhouette: a posed body mesh rasterised through a frame's camera (numpy, numba).

The mask of the original person is the body's silhouette, dilated to cover hair and clothes the
body mesh does not have. The body comes from the template body mesh the avatar asset carries
(posed by the avatar's own skinning graph with the track's parameters); an avatar without one
falls back to its own posed Gaussians (their rendered alpha), which only approximates the tracked
person's shape, so that mask is dilated more.

Pixel convention: dwg's (dwg.runtime.cameras): pixel (row i, column j) is covered when its centre
(j + 0.5, i + 0.5) lies inside a projected triangle (edges included). Triangles with a vertex
closer than ``near`` (or behind the camera) are left out.
"""
from __future__ import annotations

import numba
import numpy as np

from dwg.runtime.cameras import Camera

# Dilation radii as fractions of the frame's longer side (at 1280x720: 13, 19 and 26 pixels).
MESH_DILATION = 0.010      # a body mesh with the person's own shape (betas)
FREE_BODY_DILATION = 0.015  # the free body ignores SMPL-X betas: its mesh may be thinner than the person
SPLAT_DILATION = 0.020     # no body mesh: the avatar's own Gaussians stand in for the person
SPLAT_ALPHA = 0.05          # alpha above which a fallback splat pixel counts as the person


def dilation_radius(kind: str, width: int, height: int) -> int:
    """Dilation in pixels for silhouettes of ``kind`` ("mesh", "free", "splat") at this frame size."""
    frac = {"mesh": MESH_DILATION, "free": FREE_BODY_DILATION, "splat": SPLAT_DILATION}[kind]
    return max(1, int(round(frac * max(width, height))))


def rasterize_silhouette(vertices: np.ndarray, faces: np.ndarray, camera: Camera, near: float = 1e-3) -> np.ndarray:
    """(H, W) bool: pixels whose centre falls inside a triangle of the mesh (vertices (V, 3) world,
    faces (F, 3) int) as ``camera`` sees it (module docstring for the conventions)."""
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[0]):
        raise ValueError(f"rasterize_silhouette: faces index {vertices.shape[0]} vertices out of range")
    uv, depth = camera.project(vertices)
    out = np.zeros((camera.height, camera.width), np.bool_)
    _fill_triangles(uv, depth, faces, float(near), out)
    return out


@numba.njit(cache=True)
def _fill_triangles(uv, depth, faces, near, out):
    H, W = out.shape
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        if depth[a] <= near or depth[b] <= near or depth[c] <= near:
            continue
        ax, ay, bx, by, cx, cy = uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1], uv[c, 0], uv[c, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if area == 0.0:
            continue
        s = 1.0 if area > 0 else -1.0
        j0 = max(0, int(np.floor(min(ax, bx, cx) - 0.5)))
        j1 = min(W - 1, int(np.ceil(max(ax, bx, cx) - 0.5)))
        i0 = max(0, int(np.floor(min(ay, by, cy) - 0.5)))
        i1 = min(H - 1, int(np.ceil(max(ay, by, cy) - 0.5)))
        for i in range(i0, i1 + 1):
            py = i + 0.5
            for j in range(j0, j1 + 1):
                px = j + 0.5
                e0 = s * ((bx - ax) * (py - ay) - (by - ay) * (px - ax))
                e1 = s * ((cx - bx) * (py - by) - (cy - by) * (px - bx))
                e2 = s * ((ax - cx) * (py - cy) - (ay - cy) * (px - cx))
                if e0 >= 0.0 and e1 >= 0.0 and e2 >= 0.0:
                    out[i, j] = True

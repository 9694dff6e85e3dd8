"""Nearest template triangle of many points: the query that extraction (parts drop) and the LBS
weight initialisation share.

Candidates are the triangles whose centroids are the ``candidates`` nearest to the point (scipy's
cKDTree), and the exact point-triangle distance (trimesh's closest point on a triangle) picks among
them. On a body mesh, whose triangles are of similar size, 16 candidates find the true nearest
triangle; the tests compare with trimesh's exhaustive proximity query.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class NearestTriangles:
    """triangle (N,) int64 ids into faces; barycentrics (N, 3) of the closest point on it;
    sq_distance (N,) squared distance from the point to that closest point."""

    triangle: np.ndarray
    barycentrics: np.ndarray
    sq_distance: np.ndarray


def nearest_triangles(vertices, faces, points, candidates: int = 16, chunk: int = 1 << 16) -> NearestTriangles:
    """For each point (N, 3) the nearest triangle of the mesh (vertices (V, 3), faces (F, 3))."""
    import trimesh
    from scipy.spatial import cKDTree

    vertices = np.asarray(vertices, np.float64)
    faces = np.asarray(faces, np.int64)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    corners = vertices[faces]  # (F, 3, 3)
    tree = cKDTree(corners.mean(1))
    k = int(min(candidates, len(faces)))
    n = len(points)
    tri = np.zeros(n, np.int64)
    bary = np.zeros((n, 3))
    d2 = np.zeros(n)
    for s in range(0, n, chunk):
        p = points[s:s + chunk]
        _, cand = tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        closest = trimesh.triangles.closest_point(corners[cand.reshape(-1)], np.repeat(p, k, axis=0))
        dist = ((closest - np.repeat(p, k, axis=0)) ** 2).sum(1).reshape(len(p), k)
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(p))
        t = cand[rows, best]
        c = closest.reshape(len(p), k, 3)[rows, best]
        tri[s:s + len(p)] = t
        d2[s:s + len(p)] = dist[rows, best]
        b = trimesh.triangles.points_to_barycentric(corners[t], c)
        bary[s:s + len(p)] = np.clip(b, 0.0, 1.0) / np.clip(b, 0.0, 1.0).sum(1, keepdims=True).clip(min=1e-12)
    return NearestTriangles(tri, bary, d2)

"""Local geometry loss on body parts (paper 3.4.1; sampling and margins from the authors' code).

Positives are points on the part triangles (area-weighted); negatives are part-surface points moved
along the face normal by U(-offset, offset) that end farther than ``min_distance`` from the part
surface, excluding those that start within ``wrist_radius`` of a hand's open boundary (the wrist cut,
where an inward step lands inside the forearm, which should stay dense). The loss acts on raw
(pre-activation) density tau:

    L = mean(relu(tau_max - tau(pos))^2) + mean(relu(tau(neg) - tau_min)^2).

Stage I's pose is fixed, so a pool of negatives is drawn once and resampled every step.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from dwg.usd.errors import DwgError


def _sample_on_triangles(rng, tri: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tri (T, 3, 3) -> points (n, 3), unit normals (n, 3), triangle index (n,), area-weighted."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    cross = np.cross(e1, e2)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    idx = rng.choice(len(tri), size=n, p=area / area.sum())
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    pts = tri[idx, 0] + u[:, None] * e1[idx] + v[:, None] * e2[idx]
    normals = cross[idx] / np.maximum(np.linalg.norm(cross[idx], axis=1, keepdims=True), 1e-20)
    return pts, normals, idx


def _boundary_vertices(faces: np.ndarray) -> np.ndarray:
    """Vertices on edges used by exactly one of ``faces`` (the open rim of a part)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    return np.unique(uniq[count == 1])


class PartSurfaceSampler:
    """Draws positives and negatives for the parts of one posed mesh (vertices (V, 3), faces (F, 3))."""

    def __init__(self, vertices, faces, part_faces: dict, parts=("left_hand", "right_hand", "face"),
                 normal_offset=0.025, min_distance=0.005, wrist_radius=0.02, pool_size=50000, seed=0):
        from scipy.spatial import cKDTree

        rng = np.random.default_rng(seed)
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)
        missing = [p for p in parts if p not in part_faces or len(part_faces[p]) == 0]
        if missing:
            raise DwgError(f"geometry.parts: the body model has no triangles for {missing}; "
                             f"drop them from geometry.parts or load a model with part files")
        ids = np.concatenate([np.asarray(part_faces[p], np.int64) for p in parts])
        self.triangles = v[f[ids]]  # (T, 3, 3)
        # Dense surface samples stand in for the exact point-to-mesh distance (spacing << min_distance).
        dense, _, _ = _sample_on_triangles(rng, self.triangles, max(20 * pool_size, 200000))
        tree = cKDTree(dense)
        src, nrm, _ = _sample_on_triangles(rng, self.triangles, 4 * pool_size)
        cand = src + nrm * rng.uniform(-normal_offset, normal_offset, size=(len(src), 1))
        keep = tree.query(cand)[0] > min_distance
        rims = [v[_boundary_vertices(f[np.asarray(part_faces[p], np.int64)])] for p in parts if "hand" in p]
        rims = [r for r in rims if len(r)]
        if rims and wrist_radius > 0:
            keep &= cKDTree(np.concatenate(rims)).query(src)[0] > wrist_radius
        neg = cand[keep]
        if len(neg) == 0:
            raise DwgError("geometry: no negative points survived; lower geometry.min_distance")
        self.negatives = neg[:pool_size]

    def sample(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(n, 3) positives and (n, 3) negatives."""
        pos, _, _ = _sample_on_triangles(rng, self.triangles, n)
        neg = self.negatives[rng.integers(0, len(self.negatives), size=n)]
        return pos, neg


def local_geometry_loss(raw_density_fn, positives: torch.Tensor, negatives: torch.Tensor,
                        tau_min: float = -15.0, tau_max: float = 15.0) -> torch.Tensor:
    """Margin loss on raw density: raw_density_fn(points (M, 3)) -> (M,)."""
    tau = raw_density_fn(torch.cat([positives, negatives]))
    tp, tn = tau[: len(positives)], tau[len(positives):]
    return (F.relu(tau_max - tp) ** 2).mean() + (F.relu(tn - tau_min) ** 2).mean()

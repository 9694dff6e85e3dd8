"""Free Gaussians from Stage I's field (paper 3.3, "Formulation"; the authors' code gives the numbers).

The field's density is queried on an R^3 lattice over the cube ``centre`` +- ``bound`` (R = 400 and the
cube [-1, 1]^3 around the pelvis in the paper's setting); lattice points whose density exceeds
min(mean density, ``max_threshold``) become free Gaussians, except those whose nearest template
triangle belongs to a mesh-bound part and lies within ``hand_distance`` (hands) or ``face_distance``
(face): there the mesh-bound Gaussians take over. Scales and rotations are initialised explicitly by
the model (not here); colours and opacities are never stored: the field predicts them.

Memory: the densities are kept as one float32 array (R^3 x 4 bytes, 256 MB at R = 400), the field is
queried ``chunk`` points at a time, and the lattice coordinates of a chunk are computed from its flat
indices, so the peak stays at that array plus one chunk's activations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .nearest import NearestTriangles, nearest_triangles

HAND_PARTS = ("left_hand", "right_hand")


@dataclass
class ExtractionConfig:
    """How free Gaussians are cut out of the Stage I field."""

    resolution: int = 400  # lattice points per axis
    bound: float = 1.0  # half side of the cube, metres, around the canonical pelvis
    max_threshold: float = 10.0  # keep density > min(mean density, max_threshold)
    hand_distance: float = 0.1  # drop points this close to a hand triangle that is their nearest
    face_distance: float = 0.01  # the same for face triangles
    chunk: int = 1 << 18  # lattice points per field query


@dataclass
class ExtractedPoints:
    """positions (N, 3) float32; near: each point's nearest template triangle (reused for LBS weights);
    threshold: the density cut used; lattice_points / above_threshold / dropped_near_parts: counts."""

    positions: np.ndarray
    near: NearestTriangles
    threshold: float
    lattice_points: int
    above_threshold: int
    dropped_near_parts: int


def lattice_points(flat: np.ndarray, resolution: int, bound: float, centre) -> np.ndarray:
    """Flat lattice indices (n,) (x fastest... z slowest: i = x + R (y + R z)) -> points (n, 3) float32."""
    R = int(resolution)
    x, y, z = flat % R, (flat // R) % R, flat // (R * R)
    step = 2.0 * bound / (R - 1)
    p = np.stack([x, y, z], 1).astype(np.float64) * step - bound + np.asarray(centre, np.float64)
    return p.astype(np.float32)


@torch.no_grad()
def density_lattice(density_fn, resolution: int, bound: float, centre=(0.0, 0.0, 0.0), chunk: int = 1 << 18,
                    device="cpu") -> np.ndarray:
    """(R^3,) float32 densities of ``density_fn`` (points (n, 3) tensor -> (n,)) on the lattice."""
    R = int(resolution)
    if R < 2:
        raise ValueError(f"extraction resolution must be >= 2, got {R}")
    total = R ** 3
    out = np.empty(total, np.float32)
    for s in range(0, total, int(chunk)):
        idx = np.arange(s, min(s + int(chunk), total), dtype=np.int64)
        pts = torch.as_tensor(lattice_points(idx, R, bound, centre), device=device)
        out[s:s + len(idx)] = density_fn(pts).float().cpu().numpy()
    return out


def extract_free_points(density_fn, template_vertices, template_faces, part_faces: dict, cfg: ExtractionConfig,
                        centre=(0.0, 0.0, 0.0), device="cpu") -> ExtractedPoints:
    """Free Gaussian positions from a density function (the field's activated density) and the canonical
    template mesh the field was trained on (vertices (V, 3), faces (F, 3), part_faces {part: triangle ids})."""
    dens = density_lattice(density_fn, cfg.resolution, cfg.bound, centre, cfg.chunk, device)
    threshold = float(min(float(dens.mean(dtype=np.float64)), cfg.max_threshold))
    flat = np.flatnonzero(dens > threshold)
    del dens
    pts = lattice_points(flat, cfg.resolution, cfg.bound, centre)
    near = nearest_triangles(template_vertices, template_faces, pts)
    limit = np.zeros(len(np.asarray(template_faces)))  # per triangle: drop radius (0 = never)
    for name, ids in part_faces.items():
        r = cfg.hand_distance if name in HAND_PARTS else cfg.face_distance if name == "face" else 0.0
        limit[np.asarray(ids, np.int64)] = r
    r = limit[near.triangle]
    drop = (r > 0) & (near.sq_distance < r ** 2)
    keep = ~drop
    near = NearestTriangles(near.triangle[keep], near.barycentrics[keep], near.sq_distance[keep])
    return ExtractedPoints(pts[keep], near, threshold, int(cfg.resolution) ** 3, int(len(flat)), int(drop.sum()))

"""Occlusion culling of skeleton keypoints against a posed body mesh.

``OcclusionCuller`` answers, for one posed mesh and many views, which keypoints the mesh covers:
a ray from the camera centre to the keypoint is cast against the mesh and the keypoint is hidden
when it lies more than a threshold behind the first hit. The default engine is our own numba
kernel (Möller-Trumbore hits on triangles picked by a 2D bound in the image plane); Embree
(through ``embreex``) and trimesh's ray engine are the alternatives.
"""
from __future__ import annotations

import numba
import numpy as np

from dwg.usd.errors import DwgError


class SkeletonError(DwgError):
    """Keypoints or mesh given to the skeleton code are malformed."""


@numba.njit(cache=True)
def _ray_hits(ax, ay, az, bx, by, bz, cx, cy, cz, qx, qy, qz):
    """Möller-Trumbore, two-sided, ray 0 + t q: returns t (inf on a miss)."""
    e1x, e1y, e1z = bx - ax, by - ay, bz - az
    e2x, e2y, e2z = cx - ax, cy - ay, cz - az
    px, py, pz = qy * e2z - qz * e2y, qz * e2x - qx * e2z, qx * e2y - qy * e2x
    det = e1x * px + e1y * py + e1z * pz
    if abs(det) < 1e-18:
        return np.inf
    inv = 1.0 / det
    sx, sy, sz = -ax, -ay, -az
    u = (sx * px + sy * py + sz * pz) * inv
    if u < 0.0 or u > 1.0:
        return np.inf
    rx, ry, rz = sy * e1z - sz * e1y, sz * e1x - sx * e1z, sx * e1y - sy * e1x
    v = (qx * rx + qy * ry + qz * rz) * inv
    if v < 0.0 or u + v > 1.0:
        return np.inf
    return (e2x * rx + e2y * ry + e2z * rz) * inv


@numba.njit(cache=True)
def _occluded(verts, faces, q, smax):
    """Any-hit test of the segments 0 -> q[k] (local frame: camera at 0, z roughly forward).

    verts (V, 3) and q (N, 3) in that frame; smax (N,): a hit at segment fraction t in
    (1e-9, smax[k]) hides point k. Candidate triangles come from a 2D bound in the image plane
    (x / z, y / z) with the queries sorted by x / z, so a view costs O(F log N) plus the few exact tests.
    """
    n = q.shape[0]
    hidden = np.zeros(n, dtype=np.bool_)
    nv = verts.shape[0]
    zmin = 1e-6
    pa = np.empty(nv)
    pb = np.empty(nv)
    front = np.empty(nv, dtype=np.bool_)
    for i in range(nv):
        z = verts[i, 2]
        front[i] = z > zmin
        if front[i]:
            pa[i] = verts[i, 0] / z
            pb[i] = verts[i, 1] / z
    # Queries in front of the frame, sorted by their image x.
    qa = np.empty(n)
    qb = np.empty(n)
    m = 0
    for k in range(n):
        if q[k, 2] > zmin and smax[k] > 0.0:
            m += 1
    idx = np.empty(m, dtype=np.int64)
    j = 0
    for k in range(n):
        if q[k, 2] > zmin and smax[k] > 0.0:
            idx[j] = k
            j += 1
    for k in range(n):
        if q[k, 2] > zmin:
            qa[k] = q[k, 0] / q[k, 2]
            qb[k] = q[k, 1] / q[k, 2]
    order = idx[np.argsort(qa[idx])]
    keys = qa[order]
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        a0, a1, a2 = verts[i0], verts[i1], verts[i2]
        if front[i0] and front[i1] and front[i2]:
            lo_a = min(pa[i0], pa[i1], pa[i2])
            hi_a = max(pa[i0], pa[i1], pa[i2])
            lo_b = min(pb[i0], pb[i1], pb[i2])
            hi_b = max(pb[i0], pb[i1], pb[i2])
            start = np.searchsorted(keys, lo_a)
            stop = np.searchsorted(keys, hi_a, side="right")
            for s in range(start, stop):
                k = order[s]
                if hidden[k] or qb[k] < lo_b or qb[k] > hi_b:
                    continue
                t = _ray_hits(a0[0], a0[1], a0[2], a1[0], a1[1], a1[2], a2[0], a2[1], a2[2], q[k, 0], q[k, 1], q[k, 2])
                if 1e-9 < t < smax[k]:
                    hidden[k] = True
        else:
            # Straddles or lies behind the image plane: exact tests against every query.
            for k in range(n):
                if hidden[k] or smax[k] <= 0.0:
                    continue
                t = _ray_hits(a0[0], a0[1], a0[2], a1[0], a1[1], a1[2], a2[0], a2[1], a2[2], q[k, 0], q[k, 1], q[k, 2])
                if 1e-9 < t < smax[k]:
                    hidden[k] = True
    # Queries behind the frame (only when points surround the camera): brute force.
    for k in range(n):
        if q[k, 2] > zmin or smax[k] <= 0.0:
            continue
        for f in range(faces.shape[0]):
            a0, a1, a2 = verts[faces[f, 0]], verts[faces[f, 1]], verts[faces[f, 2]]
            t = _ray_hits(a0[0], a0[1], a0[2], a1[0], a1[1], a1[2], a2[0], a2[1], a2[2], q[k, 0], q[k, 1], q[k, 2])
            if 1e-9 < t < smax[k]:
                hidden[k] = True
                break
    return hidden


def _frame_towards(directions: np.ndarray) -> np.ndarray:
    """(3, 3) rotation whose third row is the mean of the unit ``directions`` (N, 3)."""
    z = directions.mean(axis=0)
    z = z / np.linalg.norm(z) if np.linalg.norm(z) > 1e-9 else np.array([0.0, 0.0, 1.0])
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


class OcclusionCuller:
    """Occlusion queries against one posed mesh (make one per mesh, query every view).

    vertices: (V, 3) world coordinates; faces: (F, 3) vertex indices.
    engine:
      "numba" (default): no acceleration structure; each query projects the mesh into the
        image plane of the query rays and tests only triangles whose 2D bound contains a
        keypoint (exact Möller-Trumbore hits); nothing to build, so it suits one view per mesh.
      "embree": Embree through ``embreex`` (the engine ``trimesh.Trimesh(...).ray`` picks when
        embreex is installed), hit distances straight from Embree. Its BVH has to be built and
        committed first, so it only pays off for many views of one mesh
        (``benchmarks/skeleton.py`` times both).
      "trimesh": trimesh's own ray engine (slow; needs rtree), a last resort.
    Both exact engines agree to float32 precision (tests check them against each other).
    """

    ENGINES = ("numba", "embree", "trimesh")

    def __init__(self, vertices, faces, engine: str = "numba"):
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise SkeletonError(f"OcclusionCuller: vertices must have shape (V, 3), got {vertices.shape}")
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= len(vertices))):
            raise SkeletonError(f"OcclusionCuller: faces must be (F, 3) indices into the {len(vertices)} vertices")
        if engine not in self.ENGINES:
            raise SkeletonError(f"OcclusionCuller: engine must be one of {self.ENGINES}, got {engine!r}")
        self.engine = engine
        self.vertices = vertices
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if engine == "embree":
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            # Embree works in float32: shift to the mesh's centre so metre-sized coordinates keep
            # their precision (hit distances come out to ~1e-6 m).
            self._origin = vertices.mean(axis=0)
            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._scene, vertices=(vertices - self._origin).astype(np.float32),
                         indices=faces.astype(np.int32))
        elif engine == "trimesh":
            import trimesh

            self._intersector = trimesh.Trimesh(vertices, faces, process=False).ray

    def first_hit_distance(self, origin, directions) -> np.ndarray:
        """Distance along each unit direction (N, 3) from ``origin`` (3,) to the first hit; inf for a miss.

        Ray-cast engines only ("embree", "trimesh"); the numba engine answers ``visible`` directly.
        """
        directions = np.asarray(directions, dtype=np.float64)
        n = len(directions)
        if self.engine == "embree":
            origins = np.broadcast_to(np.asarray(origin, dtype=np.float64) - self._origin, (n, 3))
            res = self._scene.run(origins.astype(np.float32), directions.astype(np.float32), output=1)
            return np.where(res["primID"] >= 0, res["tfar"].astype(np.float64), np.inf)
        if self.engine == "trimesh":
            origins = np.broadcast_to(np.asarray(origin, dtype=np.float64), (n, 3))
            locations, index_ray, _ = self._intersector.intersects_location(origins, directions, multiple_hits=False)
            dist = np.full(n, np.inf)
            dist[index_ray] = np.linalg.norm(locations - origins[index_ray], axis=1)
            return dist
        raise SkeletonError("OcclusionCuller.first_hit_distance: needs engine 'embree' or 'trimesh'")

    def visible(self, camera_centre, points, thresholds) -> np.ndarray:
        """(N,) bool: False where a point lies more than thresholds[k] behind the first mesh hit.

        camera_centre: (3,); points: (N, 3) world; thresholds: (N,) metres (inf = never cull).
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        thresholds = np.broadcast_to(np.asarray(thresholds, dtype=np.float64), (len(points),))
        out = np.ones(len(points), dtype=bool)
        query = np.isfinite(thresholds) & np.isfinite(points).all(axis=1)
        if not query.any():
            return out
        centre = np.asarray(camera_centre, dtype=np.float64)
        offset = points[query] - centre
        dist = np.linalg.norm(offset, axis=1)
        if self.engine == "numba":
            # Hidden <=> some hit at distance t |q| < |q| - threshold along the segment.
            frame = _frame_towards(offset / np.maximum(dist, 1e-12)[:, None])
            verts = np.ascontiguousarray((self.vertices - centre) @ frame.T)
            smax = 1.0 - thresholds[query] / np.maximum(dist, 1e-12)
            out[query] = ~_occluded(verts, self.faces, np.ascontiguousarray(offset @ frame.T), smax)
            return out
        hit = self.first_hit_distance(centre, offset / np.maximum(dist, 1e-12)[:, None])
        out[query] = dist - hit <= thresholds[query]
        return out

"""OpenPose skeleton images for ControlNet conditioning, with occlusion culling (REFERENCE 4).

``draw_openpose`` reproduces the ControlNet v1.1 openpose annotator's drawing (the images
``lllyasviel/control_v11p_sd15_openpose`` was trained on) with OpenCV alone: on a black RGB
canvas, body limbs as filled ellipses at 0.6 of the limb colour, then body points, then hand
edges and points, then white face dots. Keypoints are 2D pixel coordinates in the camera
convention of ``dwg.runtime.cameras`` (pixel (row i, col j) has its centre at (j + 0.5, i + 0.5));
truncating them gives the OpenCV integer pixel that contains them, which is what the annotator
draws at. NaN marks a point not to draw; a limb or edge is drawn only when both ends are.

``OcclusionCuller`` hides face and hand keypoints that the posed body mesh covers, so the
skeleton does not show, say, a nose from behind: a ray from the camera centre to the keypoint
is cast against the mesh and the keypoint is hidden when it lies more than a threshold behind
the first hit. Body points are never culled (the annotator sees through self-occlusion there).
"""
from __future__ import annotations

import colorsys

import cv2
import numba
import numpy as np

from dwg.runtime.cameras import Camera
from dwg.runtime.skeleton import OPENPOSE_BODY18_FACE_POINTS
from dwg.usd.errors import DwgError


class SkeletonError(DwgError):
    """Keypoints or mesh given to the skeleton code are malformed."""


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
        keypoint (exact Möller-Trumbore hits). About 2 ms per view on one core for 20k
        triangles and 115 keypoints, build included.
      "embree": Embree through ``embreex`` (the engine ``trimesh.Trimesh(...).ray`` picks when
        embreex is installed), hit distances straight from Embree. Its BVH build costs ~40 ms
        plus ~17 ms commit on one core, so it only pays off for many views of one mesh.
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

"""Mesh queries the builder needs: vertex -> face, connected parts, front-view ray casts and visibility."""
from __future__ import annotations

import numpy as np


def vertex_adjacency_faces(faces, V):
    """For each vertex, one face containing it and the corner slot (for barycentric landmarks)."""
    face_of = np.full(V, -1, dtype=np.int64)
    corner = np.zeros(V, dtype=np.int64)
    for c in range(3):
        unset = face_of[faces[:, c]] < 0
        face_of[faces[unset, c]] = np.nonzero(unset)[0]
        corner[faces[unset, c]] = c
    return face_of, corner


def connected_components(faces, V):
    import scipy.sparse as sp
    import scipy.sparse.csgraph as cg
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    return cg.connected_components(A, directed=False)[1]


def raycast_front(verts, faces, xy):
    """First hit of rays along -z from z=+inf at points xy (N,2): (face index (N,), barycentric (N,3)).
    A point with no hit gets face -1."""
    tri = verts[faces]
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    out_f = np.full(len(xy), -1, dtype=np.int64)
    out_b = np.zeros((len(xy), 3))
    for i, (x, y) in enumerate(xy):
        # 2D barycentrics in the xy plane (orthographic ray).
        v0, v1 = b[:, :2] - a[:, :2], c[:, :2] - a[:, :2]
        p = np.array([x, y]) - a[:, :2]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-14
        den = np.where(ok, den, 1.0)
        u = (p[:, 0] * v1[:, 1] - v1[:, 0] * p[:, 1]) / den
        w = (v0[:, 0] * p[:, 1] - p[:, 0] * v0[:, 1]) / den
        inside = ok & (u >= -1e-9) & (w >= -1e-9) & (u + w <= 1 + 1e-9)
        if not inside.any():
            continue
        z = a[:, 2] + u * (b[:, 2] - a[:, 2]) + w * (c[:, 2] - a[:, 2])
        z = np.where(inside, z, -np.inf)
        k = int(np.argmax(z))
        out_f[i] = k
        out_b[i] = [1 - u[k] - w[k], u[k], w[k]]
    return out_f, out_b


def visible_vertices(verts, faces, centre, half, res=1200):
    """Vertices of the faces seen from +z in a square window (face-id buffer, painter's order)."""
    import cv2
    s = (res / 2) / half
    uv = np.stack([res / 2 + (verts[:, 0] - centre[0]) * s, res / 2 - (verts[:, 1] - centre[1]) * s], 1)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    buf = np.full((res, res), -1, np.int32)
    lo, hi = centre[:2] - half * 1.2, centre[:2] + half * 1.2
    inwin = np.all((tri[:, :, :2] > lo) & (tri[:, :, :2] < hi), axis=(1, 2)) & (n[:, 2] > 0)
    order = np.nonzero(inwin)[0]
    order = order[np.argsort(tri[order, :, 2].mean(1), kind="stable")]
    pix = np.round(uv[faces] * 8).astype(np.int32)
    for i in order:
        # Later (nearer) faces overwrite earlier ones in the int32 face-id buffer.
        cv2.fillConvexPoly(buf, pix[i], int(i), lineType=cv2.LINE_8, shift=3)
    seen = np.unique(buf[buf >= 0])
    vis = np.zeros(len(verts), bool)
    vis[faces[seen].ravel()] = True
    return vis

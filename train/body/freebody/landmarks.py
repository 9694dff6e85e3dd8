"""Anatomy placed by geometry: the 51 static face landmarks, the 17-point jaw contour and the vertices
SMPL-X's hard-coded ids must land on."""
from __future__ import annotations

import numpy as np

from dwg.runtime.smplx_tables import SMPLX_EXTRA_JOINTS, SMPLX_JOINT_NAMES

from .anny_model import FreeBodyBuildError
from .mesh_queries import raycast_front, visible_vertices


def eye_margin(verts, skin_vis, centre, radius):
    """Lid margin around an eyeball seen from the front: per 10-degree sector the visible skin vertex
    nearest the eyeball centre (in x, y). Returns vertex ids ordered by angle."""
    d = verts[:, :2] - centre[:2]
    r = np.linalg.norm(d, axis=1)
    cand = np.nonzero(skin_vis & (r < radius * 1.6) & (verts[:, 2] > centre[2]))[0]
    ang = np.degrees(np.arctan2(d[cand, 1], d[cand, 0])) % 360
    ids = []
    for a0 in range(0, 360, 10):
        m = (ang >= a0) & (ang < a0 + 10)
        if m.any():
            ids.append(int(cand[m][np.argmin(r[cand[m]])]))
    return np.array(list(dict.fromkeys(ids)), dtype=np.int64)


def polyline_at_x(points, x):
    """y of a polyline (any order, sorted here by x) at x, linear interpolation."""
    o = np.argsort(points[:, 0])
    p = points[o]
    return np.interp(x, p[:, 0], p[:, 1])


def face_landmarks(verts, faces, skin, eyes_c, eye_r, head_ids):
    """51 static landmarks (iBUG-68 points 17..67) as (face index (51,), barycentric (51,3)), and the
    front-view eye margins. Points are placed in the front view on the left half (+x, the body's
    left) from geometric anchors, mirrored to the right half, and cast onto the skin along -z.
    iBUG numbering is the subject's: point 0 and the "right" brow/eye are on the body's right (-x)."""
    skin_faces = faces[np.all(skin[faces], 1)]
    skin_face_ids = np.nonzero(np.all(skin[faces], 1))[0]
    c_eye_l = eyes_c[0]  # +x
    vis = visible_vertices(verts, skin_faces, (c_eye_l + eyes_c[1]) / 2 + [0, -0.03, 0], 0.08)
    vis &= skin
    margin = eye_margin(verts, vis, c_eye_l, eye_r)
    mp = verts[margin]
    inner, outer = mp[np.argmin(mp[:, 0])], mp[np.argmax(mp[:, 0])]
    up = mp[mp[:, 1] > c_eye_l[1]]
    lo = mp[mp[:, 1] <= c_eye_l[1]]
    xs = inner[0] + (outer[0] - inner[0]) * np.array([1 / 3, 2 / 3])
    eye_up = [(x, polyline_at_x(np.vstack([inner, up, outer]), x)) for x in xs]
    eye_lo = [(x, polyline_at_x(np.vstack([inner, lo, outer]), x)) for x in xs]

    # Midline profile (|x| < 4 mm) of the head's skin below the eyes.
    hv = head_ids[skin[head_ids]]
    mid = hv[np.abs(verts[hv, 0]) < 0.004]
    prof = verts[mid]
    prof = prof[np.argsort(-prof[:, 1])]
    tip = prof[np.argmax(prof[:, 2])]
    below = prof[prof[:, 1] < tip[1] - 0.005]

    def extreme(y0, y1, sign):
        seg = below[(below[:, 1] < y0) & (below[:, 1] > y1)]
        return seg[np.argmax(sign * seg[:, 2])]
    subnasale = extreme(tip[1] - 0.005, tip[1] - 0.035, -1)
    upper_lip = extreme(subnasale[1] - 0.002, subnasale[1] - 0.025, +1)
    seam = extreme(upper_lip[1] - 0.001, upper_lip[1] - 0.015, -1)
    lower_lip = extreme(seam[1] - 0.001, seam[1] - 0.02, +1)
    eye_y = c_eye_l[1]
    mouth_half = 0.8 * c_eye_l[0]

    L = {}  # iBUG index -> (x, y) on the left half of the face (x >= 0)
    # Brows 22..26 (left brow, inner to outer); mirrored to 21..17.
    bx = np.linspace(inner[0] - 0.004, outer[0] + 0.006, 5)
    by = eye_y + 0.021 + 0.004 * np.sin(np.linspace(0.25, 0.95, 5) * np.pi) - 0.003 * np.linspace(0, 1, 5)
    for k in range(5):
        L[22 + k] = (bx[k], by[k])
    # Nose bridge 27..30 (midline), base 31..35.
    top = eye_y + 0.002
    for k, t in enumerate(np.linspace(0, 1, 4)):
        L[27 + k] = (0.0, top + (tip[1] - top) * t)
    nb_y = subnasale[1] + 0.003
    L[33] = (0.0, nb_y)
    L[34] = (0.45 * inner[0], nb_y + 0.001)
    L[35] = (0.9 * inner[0], nb_y + 0.003)
    # Left eye 42..47: inner corner, two upper, outer corner, two lower.
    L[42], L[43], L[44], L[45] = tuple(inner[:2]), eye_up[0], eye_up[1], tuple(outer[:2])
    L[46], L[47] = eye_lo[1], eye_lo[0]
    # Mouth outer 48..59 (48 right corner ... 54 left corner ... 57 bottom centre).
    L[51] = (0.0, upper_lip[1] + 0.003)
    L[52] = (0.33 * mouth_half, upper_lip[1] + 0.0035)
    L[53] = (0.7 * mouth_half, seam[1] + 0.004)
    L[54] = (mouth_half, seam[1] + 0.001)
    L[55] = (0.7 * mouth_half, lower_lip[1] - 0.001)
    L[56] = (0.33 * mouth_half, lower_lip[1] - 0.004)
    L[57] = (0.0, lower_lip[1] - 0.005)
    # Inner lip line 60..67 (60 right inner corner, 61..63 upper, 64 left corner, 65..67 lower).
    L[62] = (0.0, seam[1] + 0.0008)
    L[63] = (0.45 * mouth_half, seam[1] + 0.0008)
    L[64] = (0.85 * mouth_half, seam[1] + 0.0005)
    L[65] = (0.45 * mouth_half, seam[1] - 0.0008)
    L[66] = (0.0, seam[1] - 0.0008)
    mirror = {21 - k: 22 + k for k in range(5)}
    mirror.update({31: 35, 32: 34, 36: 45, 37: 44, 38: 43, 39: 42, 40: 47, 41: 46,
                   48: 54, 49: 53, 50: 52, 59: 55, 58: 56, 60: 64, 61: 63, 67: 65})
    for r, l in mirror.items():
        L[r] = (-L[l][0], L[l][1])
    xy = np.array([L[k] for k in range(17, 68)])
    f, b = raycast_front(verts, skin_faces, xy)
    if (f < 0).any():
        raise FreeBodyBuildError(f"landmarks {np.nonzero(f < 0)[0] + 17} missed the face")
    return skin_face_ids[f], b, margin


def contour_vertices(verts, head_skin, centre, yaw_deg):
    """17 jaw-line vertices (iBUG 0..16, body's right to left) of the face's silhouette seen from the
    front after the head turns by yaw_deg about y through `centre` (the head joint)."""
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    ids = np.nonzero(head_skin)[0]
    p = (verts[ids] - centre) @ R.T
    # Front half, below the eyes' level: the jaw line and the cheeks.
    keep = p[:, 2] > 0.0
    ids, p = ids[keep], p[keep]
    out = []
    for k, t in enumerate(np.linspace(np.pi, 2 * np.pi, 17)):  # from -x round the chin to +x
        d = np.array([np.cos(t), np.sin(t)])
        proj = p[:, :2] @ d
        side = np.abs(p[:, :2] @ np.array([-d[1], d[0]]))
        cand = side < (0.0015 if k == 8 else 0.006)  # the chin on the midline
        out.append(int(ids[cand][np.argmax(proj[cand])]))
    return np.array(out, dtype=np.int64)


def extra_vertex_targets(v, bone_w, bones, Wj, head_skin, eyes):
    """Old vertex index for each SMPL-X hard-coded vertex id, by anatomy (SMPL-X axes, T-pose)."""
    ix = {b: i for i, b in enumerate(bones)}
    top_bone = np.argmax(bone_w, 1)
    J = {n: i for i, n in enumerate(SMPLX_JOINT_NAMES)}
    part = np.argmax(Wj, 1)
    t = {}
    head_ids = np.nonzero(head_skin)[0]
    t["nose"] = head_ids[np.argmax(v[head_ids, 2])]
    for side, eye in (("left", eyes[0]), ("right", eyes[1])):
        ev = np.nonzero(eye)[0]
        t[f"{side}_eye_tip"] = ev[np.argmax(v[ev, 2])]
    t["left_ear"] = head_ids[np.argmax(v[head_ids, 0])]
    t["right_ear"] = head_ids[np.argmin(v[head_ids, 0])]
    for side, S, sx in (("left", "L", 1), ("right", "R", -1)):
        toe1 = np.nonzero(np.isin(top_bone, [ix[f"toe1-{k}.{S}"] for k in (1, 2)]))[0]
        toe5 = np.nonzero(np.isin(top_bone, [ix[f"toe5-{k}.{S}"] for k in (1, 2, 3)]))[0]
        t[f"{side}_big_toe"] = toe1[np.argmax(v[toe1, 2])]
        t[f"{side}_small_toe"] = toe5[np.argmax(v[toe5, 2])]
        foot = np.nonzero(part == J[f"{side}_ankle"])[0]
        low = foot[v[foot, 1] < v[foot, 1].min() + 0.03]
        t[f"{side}_heel"] = low[np.argmin(v[low, 2])]
        for finger, n in (("thumb", 1), ("index", 2), ("middle", 3), ("ring", 4), ("pinky", 5)):
            tipv = np.nonzero(top_bone == ix[f"finger{n}-3.{S}"])[0]
            if n == 1:
                base = v[tipv].mean(0)
                axis = base - v[np.nonzero(top_bone == ix[f"finger1-2.{S}"])[0]].mean(0)
                t[f"{side}_{finger}_tip"] = tipv[np.argmax((v[tipv] - base) @ axis)]
            else:
                t[f"{side}_{finger}_tip"] = tipv[np.argmax(sx * v[tipv, 0])]
    return {name: int(t[name]) for name, _ in SMPLX_EXTRA_JOINTS}

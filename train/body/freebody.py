"""Builder of the free body: a license-free body in exactly the SMPL-X npz format, made from Anny's
CC0 MakeHuman assets (REFERENCE 11).

    python -m dwg.train.body.freebody --out train/body/data           # rebuild (needs `anny`)
    python -m dwg.train.body.freebody --check                         # rebuild to a temp dir, compare sha256

Only Anny's CC0 `data/mpfb2` and `data/faceunits01` assets are read: the rig is built with
bone orientation "blender" (Anny's default "cached" orientation reads `data/cached`), and none of
Anny's "smplx"/"smpl" topologies, `anny.models.smpl`, `data/keypoints` or `data/segmentation` is used.

What the builder does, in order:
1. Anny's default adult (gender 0.5, age 0.78, height 0.39, others 0.5; ~1.71 m), its rig with the
   jaw bone kept (105 bones), all 52 ARKit facial actions.
2. Our own forward kinematics and linear blend skinning on Anny's rest data pose it into SMPL-X's
   rest pose: upper arms and forearms along +-X, palms down, fingers 2..5 straightened along their
   metacarpals (the thumb keeps Anny's rest). Anny's bones are rotated about their heads, so the
   skinning equals Anny's own LBS.
3. Axes: Anny is Z up, facing -Y; SMPL-X is y up, facing +Z: (x, y, z) -> (x, z, -y). The body is
   translated so that its pelvis joint sits at PELVIS_AT (SMPL-X's neutral pelvis is near there).
4. Anny's bone weights are summed onto the 55 SMPL-X joints (BONE_TO_JOINT); a joint sits at the
   head of its first bone (the foot at the mean of the first toe-segment heads).
5. The J_regressor uses the 600 vertices nearest each joint (the face's joints skip vertices that
   expressions move), with weights as close to uniform as possible such that it reproduces the
   joint at rest exactly and follows it under the shape directions (soft, ~4 mm worst per unit).
6. shapedirs (V, 3, 400): columns 0..5 are phenotype central differences (one unit = +-0.25 of the
   phenotype, SHAPE_ORDER), 6..299 zeros; 300..351 are the 52 facial actions (value 1 minus 0),
   352..399 zeros. posedirs are zero. Hand PCA is the identity with a zero mean.
7. Vertices are reordered so SMPL-X's hard-coded vertex ids (runtime.skeleton.SMPLX_EXTRA_JOINTS)
   land on matching anatomy, and 51 + 17 face landmarks are placed on the face by geometry.
"""
from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

from dwg.runtime.skeleton import NUM_JOINTS, SMPLX_EXTRA_JOINTS, SMPLX_JOINT_NAMES, SMPLX_PARENTS
from dwg.usd.errors import DwgError

DATA_DIR = Path(__file__).resolve().parent / "data"
OUTPUT_FILES = ("freebody.npz", "freebody_vert_segmentation.json", "freebody_FLAME_vertex_ids.npy")
ANNY_VERSION = "0.6.2"
PELVIS_AT = np.array([0.0, -0.35, 0.0])
NUM_SHAPE, NUM_EXPR = 300, 100
PHENOTYPES = {"gender": 0.5, "age": 0.78, "muscle": 0.5, "weight": 0.5, "height": 0.39, "proportions": 0.5}
# betas 0..5, in this order; one unit moves the phenotype by SHAPE_STEP.
SHAPE_ORDER = ("height", "weight", "muscle", "gender", "proportions", "age")
SHAPE_STEP = 0.25
REGRESSOR_NEIGHBOURS = 600
REGRESSOR_SHAPE_WEIGHT = 1e4  # trade-off: joints follow the shapes vs. weights stay near uniform
ZIP_DATE = (1980, 1, 1, 0, 0, 0)

# SMPL-X joint <- Anny bones; the joint sits at the head of the first bone listed.
_JOINT_BONES = {
    "pelvis": ["pelvis.L", "root", "pelvis.R", "spine05"],
    "spine1": ["spine04", "spine03"], "spine2": ["spine02"], "spine3": ["spine01"],
    "neck": ["neck01", "neck02", "neck03"], "head": ["head"], "jaw": ["jaw"],
    "left_eye": ["eye.L"], "right_eye": ["eye.R"],
}
for _s, _S in (("left", "L"), ("right", "R")):
    _JOINT_BONES.update({
        f"{_s}_hip": [f"upperleg01.{_S}", f"upperleg02.{_S}"],
        f"{_s}_knee": [f"lowerleg01.{_S}", f"lowerleg02.{_S}"],
        f"{_s}_ankle": [f"foot.{_S}"],
        f"{_s}_foot": [f"toe{t}-{k}.{_S}" for t in range(1, 6) for k in range(1, 3 if t == 1 else 4)],
        f"{_s}_collar": [f"clavicle.{_S}", f"shoulder01.{_S}"],
        f"{_s}_shoulder": [f"upperarm01.{_S}", f"upperarm02.{_S}"],
        f"{_s}_elbow": [f"lowerarm01.{_S}", f"lowerarm02.{_S}"],
        f"{_s}_wrist": [f"wrist.{_S}"] + [f"metacarpal{k}.{_S}" for k in range(1, 5)],
    })
    for _finger, _n in (("thumb", 1), ("index", 2), ("middle", 3), ("ring", 4), ("pinky", 5)):
        for _k in (1, 2, 3):
            _JOINT_BONES[f"{_s}_{_finger}{_k}"] = [f"finger{_n}-{_k}.{_S}"]

# SMPL-X part names (smplx_vert_segmentation.json) by the joint a vertex is most weighted to.
_JOINT_PART = {"pelvis": "hips", "spine1": "spine", "spine2": "spine1", "spine3": "spine2", "neck": "neck",
               "head": "head", "jaw": "head", "left_eye": "leftEye", "right_eye": "rightEye"}
for _s, _P in (("left", "left"), ("right", "right")):
    _JOINT_PART.update({f"{_s}_hip": f"{_P}UpLeg", f"{_s}_knee": f"{_P}Leg", f"{_s}_ankle": f"{_P}Foot",
                        f"{_s}_foot": f"{_P}ToeBase", f"{_s}_collar": f"{_P}Shoulder",
                        f"{_s}_shoulder": f"{_P}Arm", f"{_s}_elbow": f"{_P}ForeArm", f"{_s}_wrist": f"{_P}Hand"})
    for _finger in ("thumb", "index", "middle", "ring", "pinky"):
        for _k in (1, 2, 3):
            _JOINT_PART[f"{_s}_{_finger}{_k}"] = f"{_P}HandIndex1"


# ----------------------------------------------------------------------------------------------
# Anny access (the only place that imports anny)

class FreeBodyBuildError(DwgError, RuntimeError):
    """The free body cannot be built here (anny missing, or it changed); the CLI exits with 2."""


class _Anny:
    """Anny's rest data for a phenotype / facial-action setting, as float64 numpy arrays."""

    def __init__(self):
        os.environ.setdefault("ANNY_CACHE_DIR", "/work/anny-cache")
        try:
            import torch
            import anny
            from anny.models.model_data import RigConfig, _bones_to_remove_from_modifiers
        except ImportError as e:
            raise FreeBodyBuildError(
                f"building the free body needs anny ({e}): in a separate venv, "
                f"pip install torch anny=={ANNY_VERSION} and this repo (pip install -e .)") from None

        self.torch = torch
        self.version = getattr(anny, "__version__", ANNY_VERSION)
        # Anny's default pruning, but the jaw bone is kept; "blender" orientation avoids data/cached.
        removed = _bones_to_remove_from_modifiers(["notongue", "nobreasts", "nofacialexpression", "pruned"])
        rig = RigConfig(base_rig="anny", bone_orientation="blender", root_identity_orientation=True,
                        bones_to_remove=frozenset(removed - {"jaw"}))
        self.model = anny.Anny(rig=rig, topology="anny", facial_actions="all",
                               phenotype_blendshapes="original", pose_parameterization="local-ref")
        m = self.model
        self.bones = list(m.bone_labels)
        self.parents = np.asarray(m.bone_parents, dtype=np.int64)
        self.faces = m.faces.cpu().numpy().astype(np.int64)
        self.actions = list(m.facial_action_labels)
        V, B = m.template_vertices.shape[0], len(self.bones)
        w = np.zeros((V, B))
        idx = m.vertex_bone_indices.cpu().numpy()
        val = m.vertex_bone_weights.cpu().numpy().astype(np.float64)
        np.add.at(w, (np.repeat(np.arange(V), idx.shape[1]), idx.ravel()), val.ravel())
        self.weights = w / w.sum(1, keepdims=True)
        self.base_index = m.base_mesh_vertex_indices.cpu().numpy().astype(np.int64)

    def posed_vertices(self, local, root_head, phenotypes=None):
        """Anny's own forward pass with per-bone rotations `local` (B,3,3) as "local-ref" deltas."""
        torch = self.torch
        D = np.tile(np.eye(4), (1, len(self.bones), 1, 1))
        D[0, :, :3, :3] = local
        D[0, 0, :3, 3] = root_head
        ph = {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in (phenotypes or PHENOTYPES).items()}
        with torch.no_grad():
            out = self.model(pose_parameters=torch.tensor(D), phenotype_kwargs=ph, pose_parameterization="local-ref")
        return out["vertices"][0].double().cpu().numpy()

    def rest(self, phenotypes: dict, actions: dict | None = None):
        """(vertices (V,3), bone heads (B,3)) at rest, Anny axes."""
        torch = self.torch
        with torch.no_grad():
            out = self.model(phenotype_kwargs={k: torch.tensor([float(v)], dtype=torch.float64)
                                               for k, v in phenotypes.items()},
                             facial_actions=None if not actions else
                             {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in actions.items()})
        return (out["rest_vertices"][0].double().cpu().numpy(), out["rest_bone_heads"][0].double().cpu().numpy())


# ----------------------------------------------------------------------------------------------
# Our own kinematics on Anny's rig (bones rotate about their heads, world-axis local rotations)

def _rotation_between(a, b):
    """Smallest rotation taking direction a to direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        return np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _axis_angle(axis, ang):
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _fk(parents, heads, local):
    """World rotations G (B,3,3) and translations t (B,3) of x -> G x + t for per-bone local rotations
    (world axes, about the bone's head); bones are ordered parents first."""
    B = len(parents)
    G, t = np.zeros((B, 3, 3)), np.zeros((B, 3))
    for b in range(B):
        p = parents[b]
        if p < 0:
            G[b], t[b] = local[b], heads[b] - local[b] @ heads[b]
        else:
            G[b] = G[p] @ local[b]
            moved_head = G[p] @ heads[b] + t[p]
            t[b] = moved_head - G[b] @ heads[b]
    return G, t


def _skin(weights, G, t, verts):
    A = np.einsum("vb,bij->vij", weights, G)
    return np.einsum("vij,vj->vi", A, verts) + weights @ t


def _tpose_rotations(anny: _Anny, heads):
    """Local rotations that bring Anny's A-pose rest into SMPL-X's T-pose (Anny axes: +X left, -Y front)."""
    bones, parents = anny.bones, anny.parents
    ix = {b: i for i, b in enumerate(bones)}
    local = np.tile(np.eye(3), (len(bones), 1, 1))
    front = np.array([0.0, -1.0, 0.0])

    def posed_heads():
        G, t = _fk(parents, heads, local)
        return np.einsum("bij,bj->bi", G, heads) + t, G

    def align(bone, src, dst, target):
        """Rotate `bone` so that the posed segment src->dst points along target."""
        ph, G = posed_heads()
        b = ix[bone]
        Gp = G[parents[b]]
        R = _rotation_between(ph[ix[dst]] - ph[ix[src]], target)
        local[b] = Gp.T @ R @ Gp @ local[b]

    for S, sx in (("L", 1.0), ("R", -1.0)):
        out = np.array([sx, 0.0, 0.0])
        align(f"upperarm01.{S}", f"upperarm01.{S}", f"lowerarm01.{S}", out)
        align(f"lowerarm01.{S}", f"lowerarm01.{S}", f"wrist.{S}", out)
        align(f"wrist.{S}", f"wrist.{S}", f"finger3-1.{S}", out)
        # Palm down: the pinky->index knuckle line points to the front.
        ph, G = posed_heads()
        b = ix[f"wrist.{S}"]
        across = ph[ix[f"finger2-1.{S}"]] - ph[ix[f"finger5-1.{S}"]]
        across = across - out * (across @ out)
        ang = np.arctan2(np.cross(across, front) @ out, across @ front)
        Gp = G[parents[b]]
        local[b] = Gp.T @ _axis_angle(out, ang) @ Gp @ local[b]
        # Straight fingers 2..5 along their own knuckle direction (wrist -> first knuckle).
        for n in (2, 3, 4, 5):
            ph, _ = posed_heads()
            knuckle_dir = ph[ix[f"finger{n}-1.{S}"]] - ph[ix[f"wrist.{S}"]]
            chain = [f"finger{n}-1.{S}", f"finger{n}-2.{S}", f"finger{n}-3.{S}"]
            for a, c in zip(chain[:-1], chain[1:]):
                align(a, a, c, knuckle_dir)
    return local


# ----------------------------------------------------------------------------------------------
# Geometry helpers

def _rodrigues(r):
    th = np.linalg.norm(r)
    return np.eye(3) if th < 1e-12 else _axis_angle(r / th, th)


def _smplx_fk(J, pose):
    """SMPL-X world transforms (55,3,3), (55,3) for axis-angle `pose` (55,3) about rest joints J."""
    G, t = np.zeros((NUM_JOINTS, 3, 3)), np.zeros((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        R, p = _rodrigues(pose[j]), SMPLX_PARENTS[j]
        G[j] = R if p < 0 else G[p] @ R
        t[j] = J[j] - G[j] @ J[j] if p < 0 else G[p] @ J[j] + t[p] - G[j] @ J[j]
    return G, t


def _native_agreement(anny, V0, G_t, t_t, offset, v, Wj, J, ix, trials=5, sigma=0.3):
    """Vertex distances between the free body posed by SMPL-X LBS (joint weights summed from Anny's
    bones, from the T-pose) and Anny posed natively with the same joint rotations (each bone's
    transform composed with its T-pose transform): what merging bones into joints costs."""
    C = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # Anny -> SMPL-X axes
    bone_joint = np.zeros(len(anny.bones), np.int64)
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        bone_joint[[ix[b] for b in _JOINT_BONES[name]]] = j
    Gs, ts = np.einsum("ab,nbc,dc->nad", C, G_t, C), t_t @ C.T + offset
    xr = _to_smplx(V0)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(trials):
        pose = rng.normal(0.0, sigma, (NUM_JOINTS, 3))
        pose[0] = 0.0
        G, t = _smplx_fk(J, pose)
        ours = np.einsum("vj,jab,vb->va", Wj, G, v) + Wj @ t
        Gb = np.einsum("nab,nbc->nac", G[bone_joint], Gs)
        tb = np.einsum("nab,nb->na", G[bone_joint], ts) + t[bone_joint]
        native = np.einsum("vb,bac,vc->va", anny.weights, Gb, xr) + anny.weights @ tb
        errs.append(np.linalg.norm(native - ours, axis=1))
    return np.concatenate(errs)


def _to_smplx(p):
    """Anny axes (Z up, facing -Y) -> SMPL-X axes (y up, facing +Z)."""
    p = np.asarray(p)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


def _joint_positions(heads, ix):
    J = np.zeros((NUM_JOINTS, 3))
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        bones = _JOINT_BONES[name]
        if name.endswith("_foot"):
            S = bones[0][-1]
            J[j] = np.mean([heads[ix[f"toe{t}-1.{S}"]] for t in range(1, 6)], 0)
        else:
            J[j] = heads[ix[bones[0]]]
    return J


def _regressor(verts, joints, joint_dirs, verts_dirs, frozen, k=REGRESSOR_NEIGHBOURS, mu=REGRESSOR_SHAPE_WEIGHT):
    """J_regressor (55, V): per joint, weights on its k nearest vertices that reproduce the joint
    exactly (sum(w) = 1, w @ verts = joint) and stay close to uniform, traded against following the
    joint under each shape direction (mu * sum_d |w @ verts_dirs[d] - joint_dirs[d]|^2).
    `frozen` (V,) marks vertices that expressions move: skipped unless that pushes the neighbourhood
    more than twice as far out (the eyeballs, which eyeLook* moves, then stay in the eyes' sets)."""
    V = len(verts)
    R = np.zeros((len(joints), V))
    for j, J in enumerate(joints):
        d = np.linalg.norm(verts - J, axis=1)
        nb = np.argsort(d, kind="stable")[:k]
        nb_free = np.argsort(np.where(frozen, np.inf, d), kind="stable")[:k]
        if d[nb_free].max() < 2 * d[nb].max():
            nb = nb_free
        A = np.stack([np.ones(k)] + [verts[nb, c] for c in range(3)])
        b = np.concatenate([[1.0], J])
        Bs = np.stack([D[nb, c] for D in verts_dirs for c in range(3)])
        cs = np.concatenate([dJ[j] for dJ in joint_dirs])
        w0 = np.full(k, 1.0 / k)
        # KKT system of: min |w - w0|^2 + mu |Bs w - cs|^2  subject to  A w = b.
        Q = np.eye(k) + mu * Bs.T @ Bs
        K = np.block([[Q, A.T], [A, np.zeros((4, 4))]])
        rhs = np.concatenate([w0 + mu * Bs.T @ cs, b])
        R[j, nb] = np.linalg.solve(K, rhs)[:k]
    return R


def _vertex_adjacency_faces(faces, V):
    """For each vertex, one face containing it and the corner slot (for barycentric landmarks)."""
    face_of = np.full(V, -1, dtype=np.int64)
    corner = np.zeros(V, dtype=np.int64)
    for c in range(3):
        unset = face_of[faces[:, c]] < 0
        face_of[faces[unset, c]] = np.nonzero(unset)[0]
        corner[faces[unset, c]] = c
    return face_of, corner


def _components(faces, V):
    import scipy.sparse as sp
    import scipy.sparse.csgraph as cg
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(V, V))
    return cg.connected_components(A, directed=False)[1]


def _raycast_front(verts, faces, xy):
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


def _visible_vertices(verts, faces, centre, half, res=1200):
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


def _eye_margin(verts, skin_vis, centre, radius):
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


def _polyline_at_x(points, x):
    """y of a polyline (any order, sorted here by x) at x, linear interpolation."""
    o = np.argsort(points[:, 0])
    p = points[o]
    return np.interp(x, p[:, 0], p[:, 1])


def _face_landmarks(verts, faces, skin, eyes_c, eye_r, head_ids):
    """51 static landmarks (iBUG-68 points 17..67) as (face index (51,), barycentric (51,3)), and the
    front-view eye margins. Points are placed in the front view on the left half (+x, the body's
    left) from geometric anchors, mirrored to the right half, and cast onto the skin along -z.
    iBUG numbering is the subject's: point 0 and the "right" brow/eye are on the body's right (-x)."""
    skin_faces = faces[np.all(skin[faces], 1)]
    skin_face_ids = np.nonzero(np.all(skin[faces], 1))[0]
    c_eye_l = eyes_c[0]  # +x
    vis = _visible_vertices(verts, skin_faces, (c_eye_l + eyes_c[1]) / 2 + [0, -0.03, 0], 0.08)
    vis &= skin
    margin = _eye_margin(verts, vis, c_eye_l, eye_r)
    mp = verts[margin]
    inner, outer = mp[np.argmin(mp[:, 0])], mp[np.argmax(mp[:, 0])]
    up = mp[mp[:, 1] > c_eye_l[1]]
    lo = mp[mp[:, 1] <= c_eye_l[1]]
    xs = inner[0] + (outer[0] - inner[0]) * np.array([1 / 3, 2 / 3])
    eye_up = [(x, _polyline_at_x(np.vstack([inner, up, outer]), x)) for x in xs]
    eye_lo = [(x, _polyline_at_x(np.vstack([inner, lo, outer]), x)) for x in xs]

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
    f, b = _raycast_front(verts, skin_faces, xy)
    if (f < 0).any():
        raise FreeBodyBuildError(f"landmarks {np.nonzero(f < 0)[0] + 17} missed the face")
    return skin_face_ids[f], b, margin


def _contour_vertices(verts, head_skin, centre, yaw_deg):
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


def _extra_vertex_targets(v, bone_w, bones, Wj, head_skin, eyes):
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


def build(log=print):
    """Build the free body; returns (npz arrays dict, segmentation dict, FLAME-style face ids)."""
    t0 = time.time()
    anny = _Anny()
    ix = {b: i for i, b in enumerate(anny.bones)}
    V0, H0 = anny.rest(PHENOTYPES)
    local = _tpose_rotations(anny, H0)

    def posed(V, H):
        G, t = _fk(anny.parents, H, local)
        verts = _skin(anny.weights, G, t, V)
        heads = np.einsum("bij,bj->bi", G, H) + t
        return _to_smplx(verts), _to_smplx(_joint_positions(heads, ix))

    v, J = posed(V0, H0)
    # Our kinematics must be Anny's: its own forward pass with the same rotations ("local-ref"
    # deltas; the root's delta is its world pose, hence its head as translation).
    native = _to_smplx(anny.posed_vertices(local, H0[0]))
    err = np.abs(native - v).max()
    if err > 1e-8:
        raise FreeBodyBuildError(f"T-pose differs from Anny's own skinning by {err:.1e} m: "
                                 f"use anny=={ANNY_VERSION}")
    offset = PELVIS_AT - J[0]
    v, J = v + offset, J + offset
    nV = len(v)
    log(f"anny rest and T-pose: {time.time() - t0:.1f} s, V={nV}, F={len(anny.faces)}, "
        f"agrees with Anny's own skinning to {err:.1e} m")

    shape_v, shape_j = [], []
    for name in SHAPE_ORDER:
        p0 = PHENOTYPES[name]
        h = min(SHAPE_STEP, p0, 1.0 - p0)
        res = []
        for s in (+1, -1):
            ph = dict(PHENOTYPES)
            ph[name] = p0 + s * h
            res.append(posed(*anny.rest(ph)))
        shape_v.append((res[0][0] - res[1][0]) / (2 * h) * SHAPE_STEP)
        shape_j.append((res[0][1] - res[1][1]) / (2 * h) * SHAPE_STEP)
    expr_v = []
    for name in anny.actions:
        va, ja = posed(*anny.rest(PHENOTYPES, {name: 1.0}))
        expr_v.append(va + offset - v)
        if np.abs(ja + offset - J).max() > 1e-6:
            log(f"  facial action {name} moves joints by {np.abs(ja + offset - J).max():.2e} m")
    log(f"blend shapes: {time.time() - t0:.1f} s")

    Wj = np.zeros((nV, NUM_JOINTS))
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        for b in _JOINT_BONES[name]:
            Wj[:, j] += anny.weights[:, ix[b]]
    assert np.allclose(Wj.sum(1), 1.0), "every Anny bone must map onto a SMPL-X joint"

    G_t, t_t = _fk(anny.parents, H0, local)
    e = _native_agreement(anny, V0, G_t, t_t, offset, v, Wj, J, ix)
    log(f"SMPL-X LBS vs native Anny, random poses (0.3 rad): mean {e.mean() * 1e3:.1f} mm, "
        f"99% {np.percentile(e, 99) * 1e3:.1f} mm, max {e.max() * 1e3:.1f} mm")

    moved_by_expr = np.max([np.linalg.norm(e, axis=1) for e in expr_v], 0) > 1e-7
    Jreg = _regressor(v, J, shape_j, shape_v, moved_by_expr)
    errs = np.stack([np.linalg.norm(Jreg @ sv - sj, axis=1) for sv, sj in zip(shape_v, shape_j)])
    shape_err = errs.max()
    d_w, j_w = np.unravel_index(np.argmax(errs), errs.shape)
    log(f"  worst shape-following joint: {SMPLX_JOINT_NAMES[j_w]} under {SHAPE_ORDER[d_w]} "
        f"(joint moves {np.linalg.norm(shape_j[d_w][j_w]) * 1e3:.1f} mm per unit); per joint max "
        + " ".join(f"{e * 1e3:.0f}" for e in errs.max(0)))
    log(f"J_regressor: max error {np.abs(Jreg @ v - J).max():.1e} m at rest, {shape_err * 1e3:.1f} mm per "
        f"shape unit, weights in [{Jreg.min():.3f}, {Jreg.max():.3f}]; {time.time() - t0:.1f} s")

    comp = _components(anny.faces, nV)
    sizes = np.bincount(comp)
    body_comp = int(np.argmax(sizes))
    part = np.argmax(Wj, 1)
    names = np.array(SMPLX_JOINT_NAMES)
    eye_l = (names[part] == "left_eye") & (comp != body_comp)
    eye_r = (names[part] == "right_eye") & (comp != body_comp)
    skin = comp == body_comp
    head_skin = skin & np.isin(names[part], ["head", "jaw"])
    targets = _extra_vertex_targets(v, anny.weights, anny.bones, Wj, head_skin, (eye_l, eye_r))

    eyes_c = np.stack([v[eye_l].mean(0), v[eye_r].mean(0)])
    eye_r_m = float(np.linalg.norm(v[eye_l] - eyes_c[0], axis=1).max())
    lmk_f, lmk_b, _ = _face_landmarks(v, anny.faces, skin, eyes_c, eye_r_m, np.nonzero(head_skin)[0])
    ear_z = v[targets["left_ear"], 2]
    # The jaw line runs in front of the ears: what sticks out (|x| > 6.6 cm) within 5.5 cm of the
    # ear vertices is left out.
    ear_dist = np.minimum(np.linalg.norm(v - v[targets["left_ear"]], axis=1),
                          np.linalg.norm(v - v[targets["right_ear"]], axis=1))
    head_front = head_skin & (v[:, 2] > ear_z + 0.02) & ((ear_dist > 0.055) | (np.abs(v[:, 0]) < 0.066))
    nose_tip = v[targets["nose"]]
    contour_centre = np.array([0.0, 0.5 * (eyes_c[0, 1] + nose_tip[1]), J[SMPLX_JOINT_NAMES.index("head"), 2]])
    face_of, corner = _vertex_adjacency_faces(anny.faces, nV)
    dyn_f = np.zeros((79, 17), np.int64)
    dyn_b = np.zeros((79, 17, 3))
    for k in range(79):
        # smplx's bins: k in 0..39 is angle k, 40..78 is angle 39 - k (degrees, minus the neck's yaw).
        angle = k if k <= 39 else 39 - k
        ids = _contour_vertices(v, head_front, contour_centre, -angle)
        dyn_f[k] = face_of[ids]
        dyn_b[k, np.arange(17), corner[ids]] = 1.0
    log(f"landmarks: {time.time() - t0:.1f} s")

    # Vertex order: swap each hard-coded SMPL-X id into place (perm[new] = old).
    perm = np.arange(nV)
    where = np.arange(nV)  # where[old] = new
    for (name, slot), old in zip(SMPLX_EXTRA_JOINTS, [targets[n] for n, _ in SMPLX_EXTRA_JOINTS]):
        pos = where[old]
        moved = perm[slot]
        perm[slot], perm[pos] = old, moved
        where[old], where[moved] = slot, pos
    faces = where[anny.faces]

    shapedirs = np.zeros((nV, 3, NUM_SHAPE + NUM_EXPR))
    for k, d in enumerate(shape_v):
        shapedirs[:, :, k] = d[perm]
    for k, d in enumerate(expr_v):
        shapedirs[:, :, NUM_SHAPE + k] = d[perm]
    f32 = np.float32
    arrays = {
        "v_template": v[perm].astype(f32),
        "f": faces.astype(np.int64),
        "shapedirs": shapedirs.astype(f32),
        "posedirs": np.zeros((nV, 3, 486), f32),
        "J_regressor": Jreg[:, perm].astype(f32),
        "weights": Wj[perm].astype(f32),
        "kintree_table": np.stack([SMPLX_PARENTS, np.arange(NUM_JOINTS)]).astype(np.int64),
        "hands_componentsl": np.eye(45, dtype=f32),
        "hands_componentsr": np.eye(45, dtype=f32),
        "hands_meanl": np.zeros(45, f32),
        "hands_meanr": np.zeros(45, f32),
        "lmk_faces_idx": lmk_f.astype(np.int64),
        "lmk_bary_coords": lmk_b.astype(f32),
        "dynamic_lmk_faces_idx": dyn_f,
        "dynamic_lmk_bary_coords": dyn_b.astype(f32),
        "dwg_meta": np.array(json.dumps({
            "name": "freebody", "source": "free body, from Anny/MakeHuman CC0", "is_smplx": False,
            "builder": "dwg.train.body.freebody", "anny_version": anny.version,
            "phenotypes": PHENOTYPES, "shape_order": list(SHAPE_ORDER), "shape_step": SHAPE_STEP,
            "expression_names": anny.actions, "pelvis_at": PELVIS_AT.tolist(),
            "posedirs": "zero (no pose correctives)", "hand_pca": "identity, zero mean",
        }, sort_keys=True)),
    }

    new_part = part[perm]
    seg = {}
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        seg.setdefault(_JOINT_PART[name], [])
        seg[_JOINT_PART[name]] += np.nonzero(new_part == j)[0].tolist()
    seg["eyeballs"] = np.nonzero(np.isin(new_part, [SMPLX_JOINT_NAMES.index("left_eye"),
                                                    SMPLX_JOINT_NAMES.index("right_eye")]))[0].tolist()
    seg = {k: sorted(seg[k]) for k in sorted(seg)}
    # Face region (like SMPL-X__FLAME_vertex_ids.npy with FLAME's face mask applied).
    # Seen from the front or turned up to 60 degrees either way: the mouth cavity and the eye
    # sockets behind the lids are left out.
    head_c = J[SMPLX_JOINT_NAMES.index("head")]
    seen = np.zeros(nV, bool)
    for yaw in (-60, -30, 0, 30, 60):
        a = np.radians(yaw)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        seen |= _visible_vertices((v - head_c) @ R.T, anny.faces, np.array([0.0, 0.04, 0.0]), 0.13)
    # Chin to hairline (~7 cm above the eyes), in front of the ears, the ears left out.
    ears = (ear_dist < 0.055) & (np.abs(v[:, 0]) > 0.066)
    face = (head_skin & seen & ~ears & (v[:, 2] > ear_z + 0.005) & (v[:, 1] > nose_tip[1] - 0.09)
            & (v[:, 1] < eyes_c[0, 1] + 0.07))
    flame_ids = np.sort(where[np.nonzero(face)[0]]).astype(np.int64)
    log(f"built in {time.time() - t0:.1f} s")
    return arrays, seg, flame_ids


# ----------------------------------------------------------------------------------------------
# Deterministic writers

def _npy_bytes(a):
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(a, order="C", copy=True), allow_pickle=False)
    return buf.getvalue()


def write_npz(path, arrays):
    """npz with fixed member dates and order, so rebuilds are bit-for-bit identical."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as z:
        for key, a in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, _npy_bytes(a), compresslevel=9)
    tmp.replace(path)


def write_outputs(out_dir, arrays, seg, flame_ids):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_npz(out_dir / OUTPUT_FILES[0], arrays)
    tmp = out_dir / (OUTPUT_FILES[1] + ".tmp")
    tmp.write_text(json.dumps(seg, separators=(",", ":")) + "\n")
    tmp.replace(out_dir / OUTPUT_FILES[1])
    tmp = out_dir / (OUTPUT_FILES[2] + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(_npy_bytes(flame_ids))
    tmp.replace(out_dir / OUTPUT_FILES[2])


def sha256s(folder):
    return {n: hashlib.sha256((Path(folder) / n).read_bytes()).hexdigest() for n in OUTPUT_FILES}


def main(argv=None):
    ap = argparse.ArgumentParser(description="Build the free body (SMPL-X npz format) from Anny's CC0 assets.")
    ap.add_argument("--out", type=Path, default=DATA_DIR, help="output folder (default: the package data)")
    ap.add_argument("--check", action="store_true",
                    help="rebuild into a temporary folder and compare sha256 with the files in --out")
    args = ap.parse_args(argv)
    try:
        arrays, seg, flame_ids = build()
    except FreeBodyBuildError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not args.check:
        write_outputs(args.out, arrays, seg, flame_ids)
        for n, h in sha256s(args.out).items():
            print(f"{h}  {args.out / n}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        write_outputs(tmp, arrays, seg, flame_ids)
        new, old = sha256s(tmp), sha256s(args.out)
    bad = [n for n in OUTPUT_FILES if new[n] != old[n]]
    for n in OUTPUT_FILES:
        print(f"{'ok  ' if n not in bad else 'DIFF'} {n} {new[n][:16]} vs {old[n][:16]}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

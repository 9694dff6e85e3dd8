"""Our own kinematics on Anny's rig and on SMPL-X's skeleton (numpy): bones rotate about their heads,
local rotations in world axes; the A-pose to T-pose rotations; Anny -> SMPL-X axes."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dwg.runtime.smplx_tables import NUM_JOINTS, SMPLX_JOINT_NAMES, SMPLX_PARENTS

from .recipe import JOINT_BONES

if TYPE_CHECKING:
    from .anny_model import AnnyModel


def rotation_between(a, b):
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


def axis_angle(axis, ang):
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def bone_fk(parents, heads, local):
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


def skin_vertices(weights, G, t, verts):
    A = np.einsum("vb,bij->vij", weights, G)
    return np.einsum("vij,vj->vi", A, verts) + weights @ t


def tpose_rotations(anny: AnnyModel, heads):
    """Local rotations that bring Anny's A-pose rest into SMPL-X's T-pose (Anny axes: +X left, -Y front)."""
    bones, parents = anny.bones, anny.parents
    ix = {b: i for i, b in enumerate(bones)}
    local = np.tile(np.eye(3), (len(bones), 1, 1))
    front = np.array([0.0, -1.0, 0.0])

    def posed_heads():
        G, t = bone_fk(parents, heads, local)
        return np.einsum("bij,bj->bi", G, heads) + t, G

    def align(bone, src, dst, target):
        """Rotate `bone` so that the posed segment src->dst points along target."""
        ph, G = posed_heads()
        b = ix[bone]
        Gp = G[parents[b]]
        R = rotation_between(ph[ix[dst]] - ph[ix[src]], target)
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
        local[b] = Gp.T @ axis_angle(out, ang) @ Gp @ local[b]
        # Straight fingers 2..5 along their own knuckle direction (wrist -> first knuckle).
        for n in (2, 3, 4, 5):
            ph, _ = posed_heads()
            knuckle_dir = ph[ix[f"finger{n}-1.{S}"]] - ph[ix[f"wrist.{S}"]]
            chain = [f"finger{n}-1.{S}", f"finger{n}-2.{S}", f"finger{n}-3.{S}"]
            for a, c in zip(chain[:-1], chain[1:]):
                align(a, a, c, knuckle_dir)
    return local


def rodrigues(r):
    th = np.linalg.norm(r)
    return np.eye(3) if th < 1e-12 else axis_angle(r / th, th)


def smplx_fk(J, pose):
    """SMPL-X world transforms (55,3,3), (55,3) for axis-angle `pose` (55,3) about rest joints J."""
    G, t = np.zeros((NUM_JOINTS, 3, 3)), np.zeros((NUM_JOINTS, 3))
    for j in range(NUM_JOINTS):
        R, p = rodrigues(pose[j]), SMPLX_PARENTS[j]
        G[j] = R if p < 0 else G[p] @ R
        t[j] = J[j] - G[j] @ J[j] if p < 0 else G[p] @ J[j] + t[p] - G[j] @ J[j]
    return G, t


def native_agreement(anny, V0, G_t, t_t, offset, v, Wj, J, ix, trials=5, sigma=0.3):
    """Vertex distances between the free body posed by SMPL-X LBS (joint weights summed from Anny's
    bones, from the T-pose) and Anny posed natively with the same joint rotations (each bone's
    transform composed with its T-pose transform): what merging bones into joints costs."""
    C = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # Anny -> SMPL-X axes
    bone_joint = np.zeros(len(anny.bones), np.int64)
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        bone_joint[[ix[b] for b in JOINT_BONES[name]]] = j
    Gs, ts = np.einsum("ab,nbc,dc->nad", C, G_t, C), t_t @ C.T + offset
    xr = to_smplx(V0)
    rng = np.random.default_rng(0)
    errs = []
    for _ in range(trials):
        pose = rng.normal(0.0, sigma, (NUM_JOINTS, 3))
        pose[0] = 0.0
        G, t = smplx_fk(J, pose)
        ours = np.einsum("vj,jab,vb->va", Wj, G, v) + Wj @ t
        Gb = np.einsum("nab,nbc->nac", G[bone_joint], Gs)
        tb = np.einsum("nab,nb->na", G[bone_joint], ts) + t[bone_joint]
        native = np.einsum("vb,bac,vc->va", anny.weights, Gb, xr) + anny.weights @ tb
        errs.append(np.linalg.norm(native - ours, axis=1))
    return np.concatenate(errs)


def to_smplx(p):
    """Anny axes (Z up, facing -Y) -> SMPL-X axes (y up, facing +Z)."""
    p = np.asarray(p)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


def joint_positions(heads, ix):
    J = np.zeros((NUM_JOINTS, 3))
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        bones = JOINT_BONES[name]
        if name.endswith("_foot"):
            S = bones[0][-1]
            J[j] = np.mean([heads[ix[f"toe{t}-1.{S}"]] for t in range(1, 6)], 0)
        else:
            J[j] = heads[ix[bones[0]]]
    return J

"""The free body's J_regressor: joints as near-uniform vertex averages that follow the shapes."""
from __future__ import annotations

import numpy as np

from .recipe import REGRESSOR_NEIGHBOURS, REGRESSOR_SHAPE_WEIGHT


def joint_regressor(verts, joints, joint_dirs, verts_dirs, frozen, k=REGRESSOR_NEIGHBOURS, mu=REGRESSOR_SHAPE_WEIGHT):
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

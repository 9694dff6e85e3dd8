"""LBS weights of the free Gaussians (paper 3.4.2, "LBS weight initialisation with SMPL-X").

1. Initial weights W0: barycentric blend of the nearest template triangle's vertex weights.
2. Geometry-aware KNN smoothing, iterated ``passes`` times:

       W_{i+1}(G) = sum_k Z / (d_ng,k d_nv,k) W_i(G_k),   Z normalises the K coefficients to sum 1,

   over the K nearest other Gaussians G_k; d_ng,k is the squared distance from G_k to G and d_nv,k the
   squared distance from G_k to the template (its reliability: a Gaussian on the skin keeps the body's
   weights, one on a loose skirt borrows from its neighbours). Only Gaussians farther than
   ``min_distance`` from the template are updated; the others keep W0.

The neighbour coefficients are fixed (positions do not move during smoothing), so the K-sparse
matrix A (rows of the updated Gaussians) is built once and each pass is one sparse x dense product,
W[upd] = A @ W, on whatever device torch runs: K x J multiply-adds per updated Gaussian and pass.
The weights are frozen afterwards (a buffer of the model, not a parameter).
"""
from __future__ import annotations

import warnings

import numpy as np
import torch

from .nearest import NearestTriangles


def barycentric_weights(near: NearestTriangles, faces, vertex_weights) -> np.ndarray:
    """(N, J) weights: the nearest triangle's vertex weights blended by the closest point's barycentrics."""
    W = np.asarray(vertex_weights, np.float64)
    corners = W[np.asarray(faces, np.int64)[near.triangle]]  # (N, 3, J)
    return np.einsum("nk,nkj->nj", near.barycentrics, corners)


def smoothing_matrix(points, sq_template_distance, update, k: int = 30, eps: float = 1e-12):
    """The sparse (U, N) matrix of the smoothing step for the U points where ``update`` (N,) is True.

    Row u holds, at its K nearest other points k, 1 / (d_ng d_nv) normalised to sum 1 (d's clamped
    at ``eps``). Returns a torch sparse CSR tensor (float32; the
    fastest layout for this product on CPU: 0.6 s per pass for 300k Gaussians on one core, COO 1.9 s,
    scipy CSR 1.3 s, a dense neighbour gather 6.3 s), or None when there is nothing to update."""
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64)
    d_nv = np.maximum(np.asarray(sq_template_distance, np.float64), eps)
    rows = np.flatnonzero(np.asarray(update, bool))
    U, N = len(rows), len(points)
    k = int(min(k, N - 1))
    if U == 0 or k < 1:
        return None
    dist, nbr = cKDTree(points).query(points[rows], k=k + 1)
    # Drop the point itself (distance 0, first column) whatever order ties came back in.
    not_self = nbr != rows[:, None]
    keep = np.argsort(~not_self, axis=1, kind="stable")[:, :k]
    nbr = np.take_along_axis(nbr, keep, 1)
    d_ng = np.maximum(np.take_along_axis(dist, keep, 1) ** 2, eps)
    coef = 1.0 / (d_ng * d_nv[nbr])
    coef /= coef.sum(1, keepdims=True)
    order = np.argsort(nbr, axis=1, kind="stable")  # CSR wants sorted columns within a row
    nbr, coef = np.take_along_axis(nbr, order, 1), np.take_along_axis(coef, order, 1)
    crow = torch.arange(0, U * k + 1, k, dtype=torch.int64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "sparse CSR support is in beta": the product used here is stable
        return torch.sparse_csr_tensor(crow, torch.as_tensor(nbr.reshape(-1), dtype=torch.int64),
                                       torch.as_tensor(coef.reshape(-1), dtype=torch.float32), size=(U, N),
                                       check_invariants=True)


def smooth_weights(weights, points, sq_template_distance, passes: int, k: int = 30, min_distance: float = 0.01,
                   device="cpu") -> np.ndarray:
    """Run ``passes`` smoothing passes on (N, J) weights; Gaussians within ``min_distance`` (metres) of
    the template keep theirs. Returns float32 (N, J) rows summing to 1."""
    d2 = np.asarray(sq_template_distance, np.float64)
    update = d2 > min_distance ** 2
    W = torch.as_tensor(np.asarray(weights, np.float32), device=device)
    A = smoothing_matrix(points, d2, update, k) if passes > 0 else None
    if A is not None:
        A = A.to(device)
        rows = torch.as_tensor(np.flatnonzero(update), device=device)
        for _ in range(int(passes)):
            W = W.index_copy(0, rows, A @ W)
    W = W.clamp(min=0)
    return (W / W.sum(1, keepdim=True).clamp(min=1e-12)).cpu().numpy()


def keep_strongest(W: np.ndarray, k: int) -> np.ndarray:
    """(N, J) weights with all but each row's k largest set to zero and the rest renormalised: the
    avatar trains with the influences its asset stores (dwg.usd.FREE_INFLUENCES per Gaussian)."""
    W = np.asarray(W, np.float64)
    if W.shape[1] <= k:
        return W
    idx = np.argsort(-W, axis=1, kind="stable")[:, :k]
    out = np.zeros_like(W)
    rows = np.arange(W.shape[0])[:, None]
    out[rows, idx] = np.clip(W[rows, idx], 0.0, None)
    s = out.sum(1, keepdims=True)
    return np.where(s > 0, out / np.where(s > 0, s, 1.0), W)

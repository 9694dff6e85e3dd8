"""CPU kernels of the NeRF (numba): the hash grid's fused lookup + trilinear interpolation and its
scatter-add, the occupied-cells-only ray marcher (count, fill) and the compositor with its analytic backward.

The torch formulation in ``encoding.py`` materialises (N, L, 8) int64 indices, weights and gathered
features, and autograd's embedding backward sorts ~N * L * 8 rows, which dominates a CPU step. These
kernels recompute the corner indices and weights on the fly (nothing of size N * L * 8 is stored and
nothing is sorted); ``benchmarks/train_step.py`` prints what a step costs.

Same conventions as ``HashGridEncoding`` (see its module docstring). Forward runs in parallel over points;
backward runs in parallel over levels, whose table rows are disjoint, so the scatter-add has no races and
is deterministic (resume reproduces a run bit for bit). Forward runs levels outer, points inner.
"""
from __future__ import annotations

import numba
import numpy as np

_P1 = np.uint64(2654435761)
_P2 = np.uint64(805459861)


@numba.njit(inline="always")
def _corner(xs, ys, zs, r, hashed, size, mask, pow2):
    """Flat table row (within the level) of lattice vertex (xs, ys, zs)."""
    if hashed:
        h = np.uint64(xs) ^ (np.uint64(ys) * _P1) ^ (np.uint64(zs) * _P2)
        if pow2:
            return np.int64(h & np.uint64(mask))
        return np.int64(h % np.uint64(size))
    s = r + 1
    return np.int64(xs + ys * s + zs * s * s)


@numba.njit(inline="always")
def _cell(x, bound, r):
    """Lower lattice coordinate and fraction along one axis (u clamped to [0, 1], u = 1 in the last cell)."""
    u = (x + bound) / (2.0 * bound)
    if u < 0.0:
        u = 0.0
    elif u > 1.0:
        u = 1.0
    p = u * r
    lo = np.int64(np.floor(p))
    if lo > r - 1:
        lo = r - 1
    return lo, p - lo


@numba.njit(inline="always")
def _trilinear_corner(c, x0, y0, z0, fx, fy, fz, r, hashed, size, pow2, offset):
    """Weight and table row of corner c (bits: x, y, z) of the cell at (x0, y0, z0)."""
    dx, dy, dz = c & 1, (c >> 1) & 1, (c >> 2) & 1
    w = (fx if dx else 1.0 - fx) * (fy if dy else 1.0 - fy) * (fz if dz else 1.0 - fz)
    return w, offset + _corner(x0 + dx, y0 + dy, z0 + dz, r, hashed, size, size - 1, pow2)


@numba.njit(parallel=True, cache=True)
def hashgrid_forward(x, emb, resolutions, hashed, sizes, offsets, bound):
    """x (N, 3) float32, emb (R, F) float32 -> (N, L * F) float32.

    Levels outer, points inner (in parallel): one level's table stays in cache while every point reads
    it, instead of every point visiting all tables, which thrashes once they outgrow L2.
    """
    n = x.shape[0]
    nl = resolutions.shape[0]
    nf = emb.shape[1]
    out = np.zeros((n, nl * nf), dtype=np.float32)
    b = np.float32(bound)
    for lv in range(nl):
        r = resolutions[lv]
        rf = np.float32(r)
        size = sizes[lv]
        pow2 = (size & (size - 1)) == 0
        hsh = hashed[lv]
        off = offsets[lv]
        for i in numba.prange(n):
            x0, fx = _cell(x[i, 0], b, rf)
            y0, fy = _cell(x[i, 1], b, rf)
            z0, fz = _cell(x[i, 2], b, rf)
            a0 = np.float32(0.0)
            a1 = np.float32(0.0)
            for c in range(8):
                w, row = _trilinear_corner(c, x0, y0, z0, fx, fy, fz, r, hsh, size, pow2, off)
                if nf == 2:  # the paper's width: accumulate in registers, one store per feature
                    a0 += w * emb[row, 0]
                    a1 += w * emb[row, 1]
                else:
                    for f in range(nf):
                        out[i, lv * nf + f] += w * emb[row, f]
            if nf == 2:
                out[i, lv * 2] = a0
                out[i, lv * 2 + 1] = a1
    return out


@numba.njit(parallel=True, cache=True)
def hashgrid_backward(x, grad_out, num_rows, resolutions, hashed, sizes, offsets, bound):
    """d loss / d emb (num_rows, F) float32 from x (N, 3) and grad_out (N, L * F)."""
    n = x.shape[0]
    nl = resolutions.shape[0]
    nf = grad_out.shape[1] // nl
    grad = np.zeros((num_rows, nf), dtype=np.float32)
    b = np.float32(bound)
    for lv in numba.prange(nl):
        r = resolutions[lv]
        rf = np.float32(r)
        size = sizes[lv]
        pow2 = (size & (size - 1)) == 0
        hsh = hashed[lv]
        off = offsets[lv]
        for i in range(n):
            x0, fx = _cell(x[i, 0], b, rf)
            y0, fy = _cell(x[i, 1], b, rf)
            z0, fz = _cell(x[i, 2], b, rf)
            g0 = grad_out[i, lv * nf]
            g1 = grad_out[i, lv * nf + 1] if nf > 1 else np.float32(0.0)
            for c in range(8):
                w, row = _trilinear_corner(c, x0, y0, z0, fx, fy, fz, r, hsh, size, pow2, off)
                if nf == 2:
                    grad[row, 0] += w * g0
                    grad[row, 1] += w * g1
                else:
                    for f in range(nf):
                        grad[row, f] += w * grad_out[i, lv * nf + f]
    return grad


@numba.njit(parallel=True, cache=True)
def march_count(o, d, t_in, t_out, offset, dt, max_k, occupied, res, bound):
    """Per ray, the number of steps k < max_k with t_k = t_in + (k + offset) dt < t_out in occupied cells."""
    n = o.shape[0]
    counts = np.zeros(n, dtype=np.int64)
    scale = np.float32(res)
    b32 = np.float32(bound)
    dt32 = np.float32(dt)
    for i in numba.prange(n):
        if not t_out[i] > t_in[i]:
            continue
        c = 0
        k = 0
        while k < max_k:
            t = t_in[i] + (np.float32(k) + offset[i]) * dt32
            if t >= t_out[i]:
                break
            if _occupied(o[i, 0] + t * d[i, 0], o[i, 1] + t * d[i, 1], o[i, 2] + t * d[i, 2],
                         occupied, res, b32, scale):
                c += 1
            k += 1
        counts[i] = c
    return counts


@numba.njit(parallel=True, cache=True)
def march_fill(o, d, t_in, t_out, offset, dt, max_k, occupied, res, bound, starts, ray, step, ts, points):
    """Second pass of ``march_count``: writes each ray's samples at starts[i] onward, in step order."""
    n = o.shape[0]
    scale = np.float32(res)
    b32 = np.float32(bound)
    dt32 = np.float32(dt)
    for i in numba.prange(n):
        if not t_out[i] > t_in[i]:
            continue
        j = starts[i]
        k = 0
        while k < max_k:
            t = t_in[i] + (np.float32(k) + offset[i]) * dt32
            if t >= t_out[i]:
                break
            px, py, pz = o[i, 0] + t * d[i, 0], o[i, 1] + t * d[i, 1], o[i, 2] + t * d[i, 2]
            if _occupied(px, py, pz, occupied, res, b32, scale):
                ray[j] = i
                step[j] = k
                ts[j] = t
                points[j, 0] = px
                points[j, 1] = py
                points[j, 2] = pz
                j += 1
            k += 1


@numba.njit(inline="always")
def _occupied(x, y, z, occupied, res, b, rf):
    """float32 arithmetic in the order of OccupancyGrid.cell_index, so both agree at cell faces."""
    i = min(max(np.int64(np.floor((x + b) / (b + b) * rf)), 0), res - 1)
    j = min(max(np.int64(np.floor((y + b) / (b + b) * rf)), 0), res - 1)
    k = min(max(np.int64(np.floor((z + b) / (b + b) * rf)), 0), res - 1)
    return occupied[(i * res + j) * res + k]


@numba.njit(parallel=True, cache=True)
def composite_forward(sigma, colour, t, starts, ends, dt):
    """Front-to-back compositing of each ray's contiguous samples [starts[r], ends[r]).

    Returns weights (M,), opacity (N,), depth (N,), rgb (N, 3), all float32.
    """
    n = starts.shape[0]
    w = np.zeros(sigma.shape[0], dtype=np.float32)
    opacity = np.zeros(n, dtype=np.float32)
    depth = np.zeros(n, dtype=np.float32)
    rgb = np.zeros((n, 3), dtype=np.float32)
    for r in numba.prange(n):
        trans = 1.0
        o = 0.0
        dep = 0.0
        c0 = c1 = c2 = 0.0
        for j in range(starts[r], ends[r]):
            e = np.exp(-sigma[j] * dt)
            wj = trans * (1.0 - e)
            w[j] = wj
            o += wj
            dep += wj * t[j]
            c0 += wj * colour[j, 0]
            c1 += wj * colour[j, 1]
            c2 += wj * colour[j, 2]
            trans *= e
        opacity[r] = o
        depth[r] = dep
        rgb[r, 0] = c0
        rgb[r, 1] = c1
        rgb[r, 2] = c2
    return w, opacity, depth, rgb


@numba.njit(parallel=True, cache=True)
def composite_backward(sigma, colour, t, starts, ends, dt, w, g_op, g_depth, g_rgb):
    """Gradients of composite_forward w.r.t. sigma (M,) and colour (M, 3).

    With s_j = g_op + g_depth t_j + g_rgb . c_j and Y = sum_j w_j s_j, d w_j / d tau_j = T_{j+1} and
    d w_k / d tau_j = -w_k for k > j, so dY / d tau_j = T_{j+1} s_j - sum_{k>j} w_k s_k; tau = sigma dt.
    """
    n = starts.shape[0]
    gs = np.zeros(sigma.shape[0], dtype=np.float32)
    gc = np.zeros(colour.shape, dtype=np.float32)
    for r in numba.prange(n):
        a, b, g0, g1, g2 = g_op[r], g_depth[r], g_rgb[r, 0], g_rgb[r, 1], g_rgb[r, 2]
        total = 0.0
        for j in range(starts[r], ends[r]):
            total += w[j] * (a + b * t[j] + g0 * colour[j, 0] + g1 * colour[j, 1] + g2 * colour[j, 2])
        trans = 1.0
        prefix = 0.0
        for j in range(starts[r], ends[r]):
            s = a + b * t[j] + g0 * colour[j, 0] + g1 * colour[j, 1] + g2 * colour[j, 2]
            trans *= np.exp(-sigma[j] * dt)
            prefix += w[j] * s
            gs[j] = dt * (trans * s - (total - prefix))
            gc[j, 0] = w[j] * g0
            gc[j, 1] = w[j] * g1
            gc[j, 2] = w[j] * g2
    return gs, gc

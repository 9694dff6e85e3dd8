"""The fast path of ``dwg.runtime.splat.splat``: numba projection, one depth sort, numba tile
binning and per-tile compositing. The only module of the package that imports numba.

A numba per-Gaussian projection (the same float64 formulas as the reference, written as scalars;
it also counts NaN and inf inputs), one depth sort per frame (numpy's SIMD sort of packed
depth|index keys, equal to the stable argsort), numba tile binning (over slices of the depth
order) and per-tile compositing (each thread takes the next tile, heaviest first, from an atomic
counter, since tile costs differ by orders of magnitude; it reads the splats' rows regrouped
by screen tile, not in input order, so they stay in cache; a pixel leaves its row's live bitmask
when its transmittance is spent, so later splats skip it; JIT cached on disk, so only the first run
on a machine pays the compile). The kernels are plain ``nogil`` functions over one slice of the
work, run at once on Python threads (``_on_threads``), not numba ``parallel=True`` loops: those
compile several times slower, for the same speed. The fast path bins a splat only into the getRect tiles that hold a
pixel centre of its alpha >= 1/255 box: the tiles it drops are ones where every pixel would skip
the splat, so the image is the getRect image bit for bit, with fewer (tile, splat) pairs. In a
tile, a pixel whose quadratic form already puts alpha under 1/255 skips the exp, and a splat that
misses the rows and columns still compositing costs one test.
"""
from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np
from numba.core import cgutils, types
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic

from dwg.runtime.splat._checks import check_inputs
from dwg.runtime.splat._conventions import (ALPHA_MAX, ALPHA_MIN, BLUR, FOV_CLAMP, NEAR, T_MIN, TILE,
                                            eval_sh)


@intrinsic
def _fetch_add(typingctx, counter, index, value):
    """``counter[index] += value`` as one atomic instruction; returns the old value (int64)."""
    if not (isinstance(counter, types.Array) and counter.dtype == types.int64):
        return None

    def codegen(context, builder, signature, args):
        ary, i, v = args
        aryty = signature.args[0]
        ptr = cgutils.get_item_pointer(context, builder, aryty,
                                       context.make_array(aryty)(context, builder, ary), [i])
        return builder.atomic_rmw("add", ptr, v, "monotonic")

    return types.int64(counter, types.intp, types.int64), codegen

_F0 = np.float32(0.0)
_F0_5 = np.float32(0.5)
_F1 = np.float32(1.0)
_FM0_5 = np.float32(-0.5)
_ALPHA_MAX = np.float32(ALPHA_MAX)
_ALPHA_MIN = np.float32(ALPHA_MIN)
_T_MIN = np.float32(T_MIN)
# Cephes' expf: exp(x) = 2^n exp(x - n ln 2), ln 2 split in two for an exact product, and a degree-7
# polynomial on [-ln2/2, ln2/2]; below _EXP_LO the result would be a denormal (and alpha < 1/255).
_EXP_LO = np.float32(-87.0)
_LOG2E = np.float32(1.44269504088896341)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_EXP_P0, _EXP_P1, _EXP_P2, _EXP_P3, _EXP_P4, _EXP_P5 = (np.float32(c) for c in (
    1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1, 5.0000001201e-1))
# Columns of the per-splat parameter rows handed to the compositor (front-to-back order).
_U, _V, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _EX, _EY, _RE = range(13)
_NPARAM = 13
# Boxes narrower than this many columns in a tile are composited pixel by pixel, wider ones a
# 16-lane row at a time (measured: the sample's mesh-bound splats are 1-3 px wide).
_NARROW = 4


@dataclass
class Prepared:
    """Projected splats in front-to-back order, ready for binning.

    params (N, 13) float32 rows (u, v, conic a b c, opacity, r g b, z, x/y half-extent of the
    alpha >= 1/255 ellipse, its bound on d^T conic d with margins); rects (4, N) int32 tile ranges
    x0 x1 y0 y1 (getRect cut to that ellipse's box); order (M,) the drawn Gaussians front to back
    (rows are not moved: the tile lists index them); radii (N,) int32 (Inria's); background (3,)
    float32.
    """

    params: np.ndarray
    rects: np.ndarray
    order: np.ndarray
    radii: np.ndarray
    background: np.ndarray
    width: int
    height: int


@numba.njit(nogil=True, cache=True)
def _project_slice(th, n_threads, means, quats, scales, opacities, rgb, viewmat, K, width, height,
                   params, rects, radii, depth, drawn):
    """Per-Gaussian EWA projection, the scalar twin of ``project_gaussians`` (float64 maths).

    The inputs may be float32 or float64 (each value is read into float64, exactly as a cast of
    the array would). Returns the number of Gaussians with a NaN or inf among their inputs;
    drawn (N,) says which ones the compositor can see (on screen, opacity >= 1/255 in float32).
    """
    gx = (width + TILE - 1) // TILE
    gy = (height + TILE - 1) // TILE
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    limx = FOV_CLAMP * width / (2 * fx)
    limy = FOV_CLAMP * height / (2 * fy)
    V = viewmat
    bad = 0
    n = means.shape[0]
    for g in range(n * th // n_threads, n * (th + 1) // n_threads):
        radii[g] = 0
        drawn[g] = False
        mx, my, mz = np.float64(means[g, 0]), np.float64(means[g, 1]), np.float64(means[g, 2])
        qw, qx, qy, qz = (np.float64(quats[g, 0]), np.float64(quats[g, 1]), np.float64(quats[g, 2]),
                          np.float64(quats[g, 3]))
        s0, s1, s2 = np.float64(scales[g, 0]), np.float64(scales[g, 1]), np.float64(scales[g, 2])
        o = np.float64(opacities[g])
        cr, cg, cb = np.float64(rgb[g, 0]), np.float64(rgb[g, 1]), np.float64(rgb[g, 2])
        # x * 0 is 0 for every finite x and NaN for NaN or inf: one test for all 14 inputs.
        if (mx * 0 + my * 0 + mz * 0 + qw * 0 + qx * 0 + qy * 0 + qz * 0 + s0 * 0 + s1 * 0
                + s2 * 0 + o * 0 + cr * 0 + cg * 0 + cb * 0) != 0:
            bad += 1
            depth[g] = 0.0
            continue
        px = V[0, 0] * mx + V[0, 1] * my + V[0, 2] * mz + V[0, 3]
        py = V[1, 0] * mx + V[1, 1] * my + V[1, 2] * mz + V[1, 3]
        pz = V[2, 0] * mx + V[2, 1] * my + V[2, 2] * mz + V[2, 3]
        depth[g] = pz
        if not pz > NEAR:
            continue
        u = fx * px / pz + cx
        v = fy * py / pz + cy
        tx = min(limx, max(-limx, px / pz))
        ty = min(limy, max(-limy, py / pz))
        qn = np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if qn > 0:
            qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        else:
            qw, qx, qy, qz = 1.0, 0.0, 0.0, 0.0
        # Columns of R S (no per-Gaussian heap arrays: this loop runs 1e5 times a frame).
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        # Rows of J W with J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] (tx = clamped x/z).
        w00 = fx / pz * (V[0, 0] - tx * V[2, 0])
        w01 = fx / pz * (V[0, 1] - tx * V[2, 1])
        w02 = fx / pz * (V[0, 2] - tx * V[2, 2])
        w10 = fy / pz * (V[1, 0] - ty * V[2, 0])
        w11 = fy / pz * (V[1, 1] - ty * V[2, 1])
        w12 = fy / pz * (V[1, 2] - ty * V[2, 2])
        a00 = (w00 * r00 + w01 * r10 + w02 * r20) * s0
        a01 = (w00 * r01 + w01 * r11 + w02 * r21) * s1
        a02 = (w00 * r02 + w01 * r12 + w02 * r22) * s2
        a10 = (w10 * r00 + w11 * r10 + w12 * r20) * s0
        a11 = (w10 * r01 + w11 * r11 + w12 * r21) * s1
        a12 = (w10 * r02 + w11 * r12 + w12 * r22) * s2
        cxx = a00 * a00 + a01 * a01 + a02 * a02 + BLUR
        cxy = a00 * a10 + a01 * a11 + a02 * a12
        cyy = a10 * a10 + a11 * a11 + a12 * a12 + BLUR
        det = cxx * cyy - cxy * cxy
        if not det > 0:
            continue
        mid = 0.5 * (cxx + cyy)
        lam = mid + np.sqrt(max(0.1, mid * mid - det))
        rad = np.ceil(3.0 * np.sqrt(lam))
        x0 = min(gx, max(0, int(np.floor((u - 0.5 - rad) / TILE))))
        x1 = min(gx, max(0, int(np.floor((u - 0.5 + rad + TILE - 1) / TILE))))
        y0 = min(gy, max(0, int(np.floor((v - 0.5 - rad) / TILE))))
        y1 = min(gy, max(0, int(np.floor((v - 0.5 + rad + TILE - 1) / TILE))))
        if x1 <= x0 or y1 <= y0:
            continue
        radii[g] = int(rad)
        drawn[g] = np.float32(o) >= _ALPHA_MIN
        # Outside this ellipse o exp(power) < 1/255; the margins keep rounding from dropping a pixel.
        reach = 2.0 * (np.log(255.0 * max(o, ALPHA_MIN)) + 1e-3)
        params[g, _U] = u
        params[g, _V] = v
        params[g, _CA] = cyy / det
        params[g, _CB] = -cxy / det
        params[g, _CC] = cxx / det
        params[g, _OP] = o
        params[g, _R] = cr
        params[g, _G] = cg
        params[g, _B] = cb
        params[g, _Z] = pz
        params[g, _EX] = np.sqrt(reach * cxx) * (1 + 1e-4) + 1e-3
        params[g, _EY] = np.sqrt(reach * cyy) * (1 + 1e-4) + 1e-3
        params[g, _RE] = reach * (1 + 1e-3)
        # Bin only the getRect tiles that hold a pixel centre of the alpha >= 1/255 box, computed
        # in float32 exactly as the compositor computes its pixel box: the tiles dropped are the
        # ones it would skip anyway, so the image is unchanged and the tile lists get shorter.
        u32, v32 = params[g, _U], params[g, _V]
        ex32, ey32 = params[g, _EX], params[g, _EY]
        ra = int(np.ceil(v32 - ey32 - _F0_5))
        rb = int(np.floor(v32 + ey32 - _F0_5))
        ca = int(np.ceil(u32 - ex32 - _F0_5))
        cb = int(np.floor(u32 + ex32 - _F0_5))
        rects[0, g] = max(x0, ca // TILE)
        rects[1, g] = max(rects[0, g], min(x1, cb // TILE + 1))
        rects[2, g] = max(y0, ra // TILE)
        rects[3, g] = max(rects[2, g], min(y1, rb // TILE + 1))
    return bad


def prepare_splats(means, quats, scales, opacities, colors, viewmat, K, width, height,
                   background=None, sh_degree=None) -> Prepared:
    """Stage 1 of ``splat``: check, project (numba, per Gaussian) and depth-sort once per frame."""
    args = (means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree)
    # Shapes here; the values of the per-Gaussian arrays are checked by the projection kernel.
    (means, quats, scales, opacities, colors, viewmat, K, width, height, background,
     sh_degree) = check_inputs(*args, lazy=True)
    if colors.ndim == 3:
        centre = -viewmat[:3, :3].T @ viewmat[:3, 3]
        d = means - centre
        with np.errstate(invalid="ignore"):  # NaN means are reported below, by name
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            rgb = np.maximum(eval_sh(colors, d, sh_degree) + 0.5, 0.0)
    else:
        rgb = colors
    n = means.shape[0]
    params = np.empty((n, _NPARAM), np.float32)
    rects = np.empty((4, n), np.int32)
    radii = np.empty(n, np.int32)
    depth = np.empty(n, np.float64)
    drawn = np.empty(n, np.bool_)
    bad = _on_threads(_project_slice, _threads(), _c(means), _c(quats), _c(scales), _c(opacities), _c(rgb),
                      viewmat, K, width, height, params, rects, radii, depth, drawn)
    if sum(bad):
        check_inputs(*args)  # raises, naming the array that holds the NaN or inf
    # drawn leaves out splats whose peak alpha (their opacity) is under 1/255: skipped everywhere.
    order = _depth_order_fast(depth, drawn)
    return Prepared(params, rects, order, radii, background.astype(np.float32), width, height)


def _depth_order_fast(depths: np.ndarray, drawn: np.ndarray) -> np.ndarray:
    """``depth_order`` of the ``drawn`` splats, by one numpy SIMD sort of packed uint64 keys.

    A key is the depth's float64 bit pattern (monotonic for positive floats) with its low
    ``shift`` bits replaced by the Gaussian's index, so sorting the keys orders by truncated depth,
    then by index; the rare runs of equal truncated depth are then put in full-depth order by a
    stable insertion sort, which gives the stable float64 argsort's order exactly.
    """
    shift = max(1, int(depths.size - 1).bit_length())
    keys, m = _depth_keys(depths, drawn, np.uint64(shift))
    keys.sort()
    return _keys_to_order(keys, m, depths, np.uint64(shift))


@numba.njit(cache=True)
def _depth_keys(depths, drawn, shift):
    # Serial: one pass of shifts is memory-bound; parallel it measured 11 ms vs 0.26 ms serial for
    # 100k on the loaded 2-core box (it waits for the busy core), and compiles 1 s slower.
    bits = depths.view(np.uint64)
    keys = np.empty(depths.size, np.uint64)
    m = 0
    for g in range(depths.size):
        if drawn[g]:  # drawn depths are > NEAR > 0
            keys[g] = ((bits[g] >> shift) << shift) | np.uint64(g)
            m += 1
        else:
            keys[g] = np.uint64(0xFFFFFFFFFFFFFFFF)  # sorts after every drawn key
    return keys, m


@numba.njit(cache=True)
def _keys_to_order(keys, m, depths, shift):
    mask = (np.uint64(1) << shift) - np.uint64(1)
    order = np.empty(m, np.int64)
    for q in range(m):
        order[q] = keys[q] & mask
    a = 0
    while a < m:
        b = a + 1
        while b < m and (keys[b] >> shift) == (keys[a] >> shift):
            b += 1
        for i in range(a + 1, b):  # stable insertion sort of order[a:b] by depth (runs are short)
            x = order[i]
            zx = depths[x]
            j = i - 1
            while j >= a and depths[order[j]] > zx:
                order[j + 1] = order[j]
                j -= 1
            order[j + 1] = x
        a = b
    return order


@numba.njit(nogil=True, cache=True)
def _bin_count(th, n_threads, rects, order, r, counts, grid_x):
    """Slice ``th`` of the depth order: gather its tile ranges into r (so the fill pass reads
    them in sequence) and count its (tile, splat) pairs per tile into counts (T,)."""
    n = order.size
    for q in range(n * th // n_threads, n * (th + 1) // n_threads):
        k = order[q]
        r[q, 0], r[q, 1], r[q, 2], r[q, 3] = rects[0, k], rects[1, k], rects[2, k], rects[3, k]
        for ty in range(r[q, 2], r[q, 3]):
            for tx in range(r[q, 0], r[q, 1]):
                counts[ty * grid_x + tx] += 1


@numba.njit(nogil=True, cache=True)
def _bin_fill(th, n_threads, r, order, cursor, ids, grid_x):
    """Slice ``th`` of the depth order: write its splats into the tile lists from cursor (T,) on."""
    n = order.size
    for q in range(n * th // n_threads, n * (th + 1) // n_threads):
        k = order[q]
        for ty in range(r[q, 2], r[q, 3]):
            for tx in range(r[q, 0], r[q, 1]):
                t = ty * grid_x + tx
                ids[cursor[t]] = k
                cursor[t] += 1


def _slice_cursors(counts):
    """counts (threads, T) -> (offsets (T+1,), cursor (threads, T)): where each slice's entries of
    each tile start, the slices of a tile one after another in slice (depth) order."""
    ends = np.cumsum(counts.sum(0))
    offsets = np.zeros(counts.shape[1] + 1, np.int64)
    offsets[1:] = ends
    cursor = offsets[:-1] + np.cumsum(counts, axis=0) - counts
    return offsets, np.ascontiguousarray(cursor)


def bin_splats(prep: Prepared):
    """Stage 2 of ``splat``: (offsets (T+1,), ids (P,)) tile lists in front-to-back order.

    Each thread counts, then fills, the pairs of one contiguous slice of the depth order; a
    slice's entries go after those of the slices before it in every tile, so the lists are the
    serial ones whatever the thread count.
    """
    gx = (prep.width + TILE - 1) // TILE
    gy = (prep.height + TILE - 1) // TILE
    n_threads = _threads()
    r = np.empty((prep.order.size, 4), np.int32)
    counts = np.zeros((n_threads, gx * gy), np.int64)
    _on_threads(_bin_count, n_threads, prep.rects, prep.order, r, counts, gx, per_thread=(counts,))
    offsets, cursor = _slice_cursors(counts)
    ids = np.empty(offsets[-1], np.int32)
    _on_threads(_bin_fill, n_threads, r, prep.order, cursor, ids, gx, per_thread=(cursor,))
    return offsets, ids


@intrinsic
def _pow2(typingctx, n):
    """2^n as float32 for a float32 ``n`` holding a whole number in [-126, 127], built in the
    exponent bits (int32 lanes only, so a row of them stays one SIMD vector)."""
    if n != types.float32:
        return None

    def codegen(context, builder, signature, args):
        i32 = context.get_value_type(types.int32)
        e = builder.add(builder.fptosi(args[0], i32), i32(127))
        return builder.bitcast(builder.shl(e, i32(23)), context.get_value_type(types.float32))

    return types.float32(types.float32), codegen


@numba.njit(cache=True, inline="always")
def _exp_neg(x):
    """exp(x) in float32 for x <= 0 (Cephes' expf: within 2 ulp of libm), branch-free so that a
    row of pixels evaluates as one SIMD loop (numba has no vector exp without Intel's SVML)."""
    x = max(x, _EXP_LO)
    n = np.floor(x * _LOG2E + _F0_5)
    x = x - n * _LN2_HI
    x = x - n * _LN2_LO
    z = x * x
    y = ((((((_EXP_P0 * x + _EXP_P1) * x + _EXP_P2) * x + _EXP_P3) * x + _EXP_P4) * x + _EXP_P5) * z
         + x + _F1)
    return y * _pow2(n)


@numba.njit(cache=True)
def _composite_tile(t, offsets, ids, params, grid_x, width, height, background, image, depth):
    """Composite one 16x16 tile front to back.

    A splat is evaluated a tile row at a time: the 16 pixels of a row are one branch-free loop
    that LLVM turns into SIMD (16 float32 lanes), pixels outside the splat's box, finished or off
    the image getting alpha 0, which leaves them exactly unchanged. Rows and whole splats that
    miss what is still compositing are skipped with bit tests, as before.
    """
    full = (1 << TILE) - 1
    i0 = (t // grid_x) * TILE
    j0 = (t % grid_x) * TILE
    i1 = min(i0 + TILE, height)
    j1 = min(j0 + TILE, width)
    # Planar per-pixel state (row-major 16x16), so a row is 16 consecutive lanes of each.
    buf = np.zeros((6, TILE * TILE), np.float32)
    trans, acc_r, acc_g, acc_b, acc_z, live = buf[0], buf[1], buf[2], buf[3], buf[4], buf[5]
    # One bit per pixel still compositing, per tile row: finished pixels cost nothing later.
    rows = np.zeros(TILE, np.int64)
    for i in range(i1 - i0):
        rows[i] = (1 << (j1 - j0)) - 1
        for c in range(j1 - j0):
            live[i * TILE + c] = _F1
    for p in range(TILE * TILE):
        trans[p] = _F1
    active = (i1 - i0) * (j1 - j0)
    # Bounding bits of what is still live: rows holding a live pixel and the union of live
    # columns; a splat whose box misses them costs one test (a body's inner tiles fill up early).
    live_rows = (1 << (i1 - i0)) - 1
    live_cols = rows[0]
    # Pixel centres' x offsets in the tile, in float32 as the scalar loop had them.
    xs = np.empty(TILE, np.float32)
    for c in range(TILE):
        xs[c] = np.float32(j0 + c) + _F0_5
    for s in range(offsets[t], offsets[t + 1]):
        k = ids[s]
        # Scalars in locals: the stores into the pixel state could alias params for the compiler.
        u, v, op = params[k, _U], params[k, _V], params[k, _OP]
        qa, qb, qc = params[k, _CA], params[k, _CB], params[k, _CC]
        cr, cg, cb_, cz = params[k, _R], params[k, _G], params[k, _B], params[k, _Z]
        ex, ey = params[k, _EX], params[k, _EY]
        # power below this gives alpha < 1/255 (with a margin): those pixels are skipped.
        low = _FM0_5 * params[k, _RE]
        # Pixel rows/columns whose centre lies in the splat's alpha >= 1/255 box, within the tile.
        ra = max(i0, int(np.ceil(v - ey - _F0_5)))
        rb = min(i1 - 1, int(np.floor(v + ey - _F0_5)))
        ca = max(j0, int(np.ceil(u - ex - _F0_5))) - j0
        cb = min(j1 - 1, int(np.floor(u + ex - _F0_5))) - j0
        if ra > rb or ca > cb:
            continue
        span = (full >> (TILE - 1 - cb)) & ~((1 << ca) - 1)
        rspan = live_rows & (full >> (TILE - 1 - (rb - i0))) & ~((1 << (ra - i0)) - 1)
        if rspan == 0 or (live_cols & span) == 0:
            continue
        # The box's columns as pixel-centre x (whole numbers + 0.5: exact in float32).
        x_lo = np.float32(j0 + ca) + _F0_5
        x_hi = np.float32(j0 + cb) + _F0_5
        narrow = cb - ca < _NARROW
        stopped = 0
        while rspan != 0:
            r = trailing_zeros(rspan)
            rspan &= rspan - 1
            m = rows[r] & span
            if m == 0:
                continue
            dy = v - (np.float32(i0 + r) + _F0_5)
            if narrow:
                # A box a few pixels wide (mesh-bound splats): pixel by pixel, as a row pass
                # would spend 16 lanes on 2 or 3 of them.
                while m != 0:
                    c = trailing_zeros(m)
                    m &= m - 1
                    dx = u - xs[c]
                    power = _FM0_5 * (qa * dx * dx + qc * dy * dy) - qb * dx * dy
                    if power < low:
                        continue
                    alpha = min(_ALPHA_MAX, op * np.exp(power))
                    alpha = alpha if (power <= 0) & (alpha >= _ALPHA_MIN) else _F0
                    p = r * TILE + c
                    t_next = trans[p] * (_F1 - alpha)
                    if t_next < _T_MIN:
                        rows[r] &= ~(1 << c)
                        live[p] = _F0
                        stopped += 1
                        continue
                    w = alpha * trans[p]
                    acc_r[p] += cr * w
                    acc_g[p] += cg * w
                    acc_b[p] += cb_ * w
                    acc_z[p] += cz * w
                    trans[p] = t_next
            elif _composite_row(buf, r * TILE, xs, u, dy, qa, qb, qc, op, low, cr, cg, cb_, cz, x_lo, x_hi):
                m = 0
                for c in range(TILE):
                    if buf[5, r * TILE + c] != _F0:
                        m |= 1 << c
                    elif rows[r] & (1 << c):
                        stopped += 1
                rows[r] = m
        if stopped:
            active -= stopped
            if active == 0:
                break
            live_rows = 0
            live_cols = 0
            for q in range(i1 - i0):
                live_cols |= rows[q]
                if rows[q] != 0:
                    live_rows |= 1 << q
    for i in range(i0, i1):
        for j in range(j0, j1):
            p = (i - i0) * TILE + (j - j0)
            image[i, j, 0] = acc_r[p] + trans[p] * background[0]
            image[i, j, 1] = acc_g[p] + trans[p] * background[1]
            image[i, j, 2] = acc_b[p] + trans[p] * background[2]
            image[i, j, 3] = _F1 - trans[p]
            depth[i, j] = acc_z[p]


@numba.njit(cache=True, inline="always", fastmath={"contract"})
def _composite_row(buf, base, xs, u, dy, qa, qb, qc, op, low, cr, cg, cb_, cz, x_lo, x_hi):
    """One splat over the 16 pixels of a tile row (buf[:, base:base + 16]: T, r, g, b, depth,
    live; xs their centres' x), branch-free; returns whether it finished a pixel.

    Pixels whose centre x is outside [x_lo, x_hi] are outside the splat's box. Everything is
    float32 or a float32 comparison, so LLVM makes the loop SIMD (two 8-lane AVX registers here;
    contract: multiply-adds fuse, each rounding once). An 8-lane pass for narrow boxes measured
    twice slower (LLVM unrolls the short loop fully and then leaves it scalar), and so did a
    per-row chord of the ellipse (its sqrt per row costs as much as the row's SIMD pass).
    """
    qdy = qc * dy * dy
    stops = False
    for c in range(TILE):
        p = base + c
        x = xs[c]
        dx = u - x
        power = _FM0_5 * (qa * dx * dx + qdy) - qb * dx * dy
        alpha = min(_ALPHA_MAX, op * _exp_neg(min(power, _F0)))
        # A pixel the splat does not reach, or one already finished, gets alpha 0: T, colour and
        # depth stay exactly as they are.
        keep = ((buf[5, p] != _F0) & (x >= x_lo) & (x <= x_hi) & (power >= low)
                & (power <= _F0) & (alpha >= _ALPHA_MIN))
        alpha = alpha if keep else _F0
        t = buf[0, p]
        t_next = t * (_F1 - alpha)
        # The splat that would take T under 1e-4 is not drawn; the pixel stops before it.
        stop = t_next < _T_MIN
        w = _F0 if stop else alpha * t
        buf[1, p] += cr * w
        buf[2, p] += cg * w
        buf[3, p] += cb_ * w
        buf[4, p] += cz * w
        buf[0, p] = t if stop else t_next
        buf[5, p] = _F0 if stop else buf[5, p]
        stops |= stop
    return stops


@numba.njit(nogil=True, cache=True)
def _composite_worker(th, n_threads, offsets, ids, params, tiles, grid_x, width, height, background,
                      image, depth, counter):
    # Every thread takes the next tile from a shared atomic counter: tile costs differ by orders
    # of magnitude (background vs torso), so a static split would leave one core idle.
    while True:
        q = _fetch_add(counter, 0, 1)
        if q >= tiles.size:
            break
        _composite_tile(tiles[q], offsets, ids, params, grid_x, width, height, background, image, depth)


@numba.njit(nogil=True, cache=True)
def _coherent_count(th, n_threads, rects, order, counts, grid_x):
    """Slice ``th`` of the depth order: splats per corner tile into counts (T,)."""
    m = order.size
    n_tiles = counts.size
    for q in range(m * th // n_threads, m * (th + 1) // n_threads):
        k = order[q]
        # A rect can be empty past the screen's edge (no list holds it): any slot will do.
        counts[min(n_tiles - 1, rects[2, k] * grid_x + rects[0, k])] += 1


@numba.njit(nogil=True, cache=True)
def _coherent_fill(th, n_threads, rects, order, params, cursor, grid_x, params2, slot):
    """Slice ``th`` of the depth order: copy its rows to their regrouped places, slot[k] = place."""
    m = order.size
    n_tiles = cursor.size
    for q in range(m * th // n_threads, m * (th + 1) // n_threads):
        k = order[q]
        t = min(n_tiles - 1, rects[2, k] * grid_x + rects[0, k])
        j = cursor[t]
        cursor[t] = j + 1
        slot[k] = j
        for f in range(params.shape[1]):
            params2[j, f] = params[k, f]


@numba.njit(nogil=True, cache=True)
def _remap_slice(th, n_threads, ids, slot, ids2):
    n = ids.size
    for s in range(n * th // n_threads, n * (th + 1) // n_threads):
        ids2[s] = slot[ids[s]]


def _tile_coherent(prep: Prepared, ids, grid_x, n_tiles, n_threads):
    """(params2, ids2): the drawn rows regrouped by the tile of their rect's corner, ids remapped.

    The tile lists visit splats spread over the whole input order, so the compositor's reads of
    their rows would miss the cache; regrouped, one tile's splats sit in a few compact blocks.
    Only storage moves: each list keeps its splats and their depth order, so the image is the same.
    A counting sort by corner tile, stable in depth order, per thread slice as in ``bin_splats``.
    """
    counts = np.zeros((n_threads, n_tiles), np.int64)
    _on_threads(_coherent_count, n_threads, prep.rects, prep.order, counts, grid_x, per_thread=(counts,))
    _, cursor = _slice_cursors(counts)
    params2 = np.empty((prep.order.size, _NPARAM), np.float32)
    slot = np.empty(prep.params.shape[0], np.int32)
    _on_threads(_coherent_fill, n_threads, prep.rects, prep.order, prep.params, cursor, grid_x, params2, slot,
                per_thread=(cursor,))
    ids2 = np.empty(ids.size, np.int32)
    _on_threads(_remap_slice, n_threads, ids, slot, ids2)
    return params2, ids2


def composite_splats(prep: Prepared, offsets, ids):
    """Stage 3 of ``splat``: (rgba (H, W, 4), depth (H, W)) float32."""
    gx = (prep.width + TILE - 1) // TILE
    image = np.empty((prep.height, prep.width, 4), np.float32)
    depth = np.empty((prep.height, prep.width), np.float32)
    # Heaviest tiles first (empty ones last: they only write the background), so the tile a
    # thread takes last is short and both cores finish together.
    tiles = np.argsort(-np.diff(offsets), kind="stable")
    n_threads = _threads()
    params, ids = _tile_coherent(prep, _c(ids, np.int32), gx, offsets.size - 1, n_threads)
    _on_threads(_composite_worker, n_threads, _c(offsets, np.int64), ids, params, tiles, gx, prep.width,
                prep.height, prep.background, image, depth, np.zeros(1, np.int64))
    return image, depth


# --------------------------------------------------------------------------- threads

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()


def _threads() -> int:
    """Threads a stage runs on: numba's setting (NUMBA_NUM_THREADS, numba.set_num_threads)."""
    return max(1, int(numba.get_num_threads()))


def _c(a, dtype=None):
    """``a`` C-contiguous (and of ``dtype``): one compiled signature per kernel, not one per layout."""
    return np.ascontiguousarray(a, dtype)


def _on_threads(kernel, n_threads, *args, per_thread=()):
    """[kernel(th, n_threads, *args) for th in range(n_threads)], run at once: slice 0 on this
    thread, the others on a pool of worker threads (the kernels are nogil). Arguments listed in
    ``per_thread`` are (threads, ...) arrays: slice th gets row th.

    Plain njit kernels over a slice, driven from Python threads, rather than numba's parallel=True:
    a parfor kernel compiles several times slower (seconds each on a fresh install), for the same
    speed once compiled.
    """
    def call(th):
        a = tuple(x[th] if any(x is p for p in per_thread) else x for x in args)
        return kernel(th, n_threads, *a)

    if n_threads == 1:
        return [call(0)]
    pool = _worker_pool(n_threads - 1)
    futures = [pool.submit(call, th) for th in range(1, n_threads)]
    try:
        first = call(0)
    finally:
        rest = [f.result() for f in futures]  # the workers write into our arrays: wait for them
    return [first] + rest


def _worker_pool(size: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < size:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=size, thread_name_prefix="dwg-splat")
            _pool_size = size
        return _pool

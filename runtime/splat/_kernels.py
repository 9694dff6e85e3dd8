"""The fast path of ``dwg.runtime.splat.splat``: numba projection, one depth sort, numba tile
binning and per-tile compositing. The splatter's only module that imports numba.

A numba per-Gaussian projection (the same float64 formulas as the reference, written as scalars;
it also counts NaN and inf inputs), one depth sort per frame (numpy's SIMD sort of packed
depth|index keys, equal to the stable argsort), numba tile binning (over slices of the depth
order) and per-tile compositing (each thread takes the next pair of side-by-side tiles,
heaviest first, from an atomic counter, since tile costs differ by orders of magnitude; it reads
the splats' rows regrouped by screen tile, not in input order, so they stay in cache; a pixel
leaves its block's live bitmask when its transmittance is spent, so later splats skip it; JIT
cached on disk, so only the first run on a machine pays the compile). The kernels are plain
``nogil`` functions over one slice of the work, run at once on Python threads (``_on_threads``),
not numba ``parallel=True`` loops: those compile several times slower, for the same speed.

The fast path bins a splat only into the getRect tiles that hold a pixel centre of its
alpha >= 1/255 box: the tiles it drops are ones where every pixel would skip the splat, so the
image is the getRect image bit for bit, with fewer (tile, splat) pairs. In a tile, a splat is
evaluated one 4x4 pixel block at a time as one 16-lane LLVM vector (``_block_pass``, written as
LLVM IR), on the blocks of its box that still hold a live pixel (the masks of a box's rows and
columns come from lookup tables, ``_SPANS``); a splat whose box misses the blocks still
compositing costs one test. A frame's arrays come from the calling thread's reused buffers
(``Scratch``).
"""
from __future__ import annotations

import atexit
import functools
import math
import os
import subprocess
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import llvmlite.binding as llvm
import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
# The intrinsics behind numba's min(), max() and int(): called directly, they lower to the same
# instructions, without compiling one overload function per argument type on a fresh install.
from numba.cpython.builtins import cast_int as _int
from numba.cpython.builtins import max_vararg as _max
from numba.cpython.builtins import min_vararg as _min
from numba.cpython.unsafe.numbers import trailing_zeros
from numba.extending import intrinsic

from dwg.runtime.pipeline import at_once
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


@intrinsic
def _prefetch(typingctx, array, row):
    """Ask the CPU to start loading row ``row`` of the 2D C-contiguous ``array`` into cache: the
    binning reads rows in depth order, random in memory, and would wait on each miss."""
    if not (isinstance(array, types.Array) and array.ndim == 2 and isinstance(row, types.Integer)):
        return None

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        i = context.cast(builder, args[1], signature.args[1], types.intp)
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [i, context.get_constant(types.intp, 0)])
        i8p = ir.IntType(8).as_pointer()
        i32 = ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0i8")
        # read, locality 3 (keep in all cache levels), data cache
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 3), ir.Constant(i32, 1)])
        return context.get_dummy_value()

    return types.none(array, row), codegen


# How many splats ahead (in depth order) the binning prefetches rows, and how many entries of a
# tile's list ahead the compositor prefetches theirs: a tile's rows lie in a few compact runs,
# but tiles are taken heaviest pair first, not in screen order, so they are seldom in cache.
_AHEAD = 16
_AHEAD_ROWS = 8


@intrinsic
def _as_float32_bits(typingctx, value):
    """The float32 whose bit pattern is the int32 ``value`` (stored into a float32 row, it reads
    back as ``value`` through an int32 view)."""
    if not isinstance(value, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        v = context.cast(builder, args[0], signature.args[0], types.int32)
        return builder.bitcast(v, ir.FloatType())

    return types.float32(value), codegen


@intrinsic
def _as_uint64_bits(typingctx, value):
    """The bit pattern of the float64 ``value`` as a uint64."""
    if value != types.float64:
        return None

    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(64))

    return types.uint64(value), codegen


# The sort key of a splat that is not drawn: after every drawn one.
_NOT_DRAWN = np.uint64(2**64 - 1)
_F0_5 = np.float32(0.5)
_F1 = np.float32(1.0)
_ALPHA_MIN = np.float32(ALPHA_MIN)
# Cephes' expf (see _vector_math's exp_neg).
_EXP_LO = -30.0
_LOG2E = 1.44269504088896341
_LN2_HI, _LN2_LO = 0.693359375, -2.12194440e-4
_EXP_POLY = (1.9875691500e-4, 1.3981999507e-3, 8.3334519073e-3, 4.1665795894e-2, 1.6666665459e-1,
             5.0000001201e-1)
# Columns of the per-splat parameter rows handed to the compositor (front-to-back order): 10
# float32, then the pixel box of the alpha >= 1/255 ellipse (first and last row, first and last
# column whose pixel centre it holds) as int32 bit patterns, read through an int32 view of the
# rows, so the compositor does no float -> int work per (tile, splat) pair; two unused columns
# make a row 64 bytes, one cache line.
_U, _V, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _ROW0, _ROW1, _COL0, _COL1 = range(14)
_NPARAM = 16


@dataclass
class Prepared:
    """Projected splats in front-to-back order, ready for binning.

    params (N, 16) float32 rows (u, v, conic a b c, opacity, r g b, z, then the pixel box of the
    alpha >= 1/255 ellipse, with margins, as int32 bit patterns: first and last pixel row and
    column whose centre it holds, and two unused columns); rects (N, 4) int32 tile ranges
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


# The projection loop is written to be vectorised by LLVM (8 or 4 Gaussians per instruction):
# no early exit (culled Gaussians compute on and are masked by selects), flat arrays indexed by
# unsigned integers (no negative-index wrap-around), the logarithm precomputed by numpy (a libm
# call would keep the loop scalar). Its two dozen arrays need more runtime overlap and
# index-wrap checks than LLVM's default budgets allow, so those budgets are raised (numba sets
# its own LLVM options the same way); this changes which loops vectorise, never a result.
llvm.set_option("", "-vectorize-scev-check-threshold=256")
llvm.set_option("", "-runtime-memory-check-threshold=256")
# Positions and extents in pixels are clamped to this, so u +- extent fits an int32 (a float ->
# int conversion that overflows is undefined in LLVM); no screen is near it.
_INT_LIMIT = 1e9


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _project_slice(th, n_threads, means, quats, scales, opacities, rgb, log_opacity, viewmat, K, width, height,
                   params, rects, radii, depth, drawn, keys, shift):
    """Per-Gaussian EWA projection, the scalar twin of ``project_gaussians`` (float64 maths).

    means, quats, scales, rgb and params, rects are the flat (N * columns,) views of the (N, 3),
    (N, 4), (N, 3), (N, 3), (N, 16), (N, 4) arrays; log_opacity (N,) float64 is
    log(255 max(opacity, 1/255)). The inputs may be float32 or float64 (each value is read into
    float64, exactly as a cast of the array would). Returns the number of Gaussians with a NaN or
    inf among their inputs; drawn (N,) says which ones the compositor can see (on screen, opacity
    >= 1/255 in float32); params and rects rows are meaningful for those only. keys (N,) uint64
    get each drawn splat's depth-sort key (``_depth_order_fast``: its depth's bits with the low
    ``shift`` (uint64) replaced by its index), the others ``_NOT_DRAWN``, which sorts after them.
    """
    gx = (width + TILE - 1) // TILE
    gy = (height + TILE - 1) // TILE
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    limx = FOV_CLAMP * width / (2 * fx)
    limy = FOV_CLAMP * height / (2 * fy)
    v00, v01, v02, v03 = viewmat[0, 0], viewmat[0, 1], viewmat[0, 2], viewmat[0, 3]
    v10, v11, v12, v13 = viewmat[1, 0], viewmat[1, 1], viewmat[1, 2], viewmat[1, 3]
    v20, v21, v22, v23 = viewmat[2, 0], viewmat[2, 1], viewmat[2, 2], viewmat[2, 3]
    bad = 0
    n = opacities.shape[0]
    for i in range(n * th // n_threads, n * (th + 1) // n_threads):
        g = np.uintp(i)  # unsigned: no negative-index wrap-around in the loop
        i3, i4 = i * 3, i * 4  # first element of the Gaussian's row in the (N * 3,) and (N * 4,) arrays
        mx, my, mz = (np.float64(means[np.uintp(i3)]), np.float64(means[np.uintp(i3 + 1)]),
                      np.float64(means[np.uintp(i3 + 2)]))
        qw, qx, qy, qz = (np.float64(quats[np.uintp(i4)]), np.float64(quats[np.uintp(i4 + 1)]),
                          np.float64(quats[np.uintp(i4 + 2)]), np.float64(quats[np.uintp(i4 + 3)]))
        s0, s1, s2 = (np.float64(scales[np.uintp(i3)]), np.float64(scales[np.uintp(i3 + 1)]),
                      np.float64(scales[np.uintp(i3 + 2)]))
        o = np.float64(opacities[g])
        cr, cg, cb = np.float64(rgb[np.uintp(i3)]), np.float64(rgb[np.uintp(i3 + 1)]), np.float64(rgb[np.uintp(i3 + 2)])
        # x * 0 is 0 for every finite x and NaN for NaN or inf: one test for all 14 inputs.
        finite = (mx * 0 + my * 0 + mz * 0 + qw * 0 + qx * 0 + qy * 0 + qz * 0 + s0 * 0 + s1 * 0
                  + s2 * 0 + o * 0 + cr * 0 + cg * 0 + cb * 0) == 0
        bad += 0 if finite else 1
        px = v00 * mx + v01 * my + v02 * mz + v03
        py = v10 * mx + v11 * my + v12 * mz + v13
        pz = v20 * mx + v21 * my + v22 * mz + v23
        depth[g] = pz if finite else 0.0
        u = fx * px / pz + cx
        v = fy * py / pz + cy
        tx = _min((limx, _max((-limx, px / pz))))
        ty = _min((limy, _max((-limy, py / pz))))
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        unit = qn > 0
        qn = qn if unit else 1.0
        qw = qw / qn if unit else 1.0
        qx = qx / qn if unit else 0.0
        qy = qy / qn if unit else 0.0
        qz = qz / qn if unit else 0.0
        # Columns of R S (no per-Gaussian heap arrays: this loop runs 1e5 times a frame).
        r00, r01, r02 = 1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qw * qz), 2 * (qx * qz + qw * qy)
        r10, r11, r12 = 2 * (qx * qy + qw * qz), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qw * qx)
        r20, r21, r22 = 2 * (qx * qz - qw * qy), 2 * (qy * qz + qw * qx), 1 - 2 * (qx * qx + qy * qy)
        # Rows of J W with J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] (tx = clamped x/z).
        w00 = fx / pz * (v00 - tx * v20)
        w01 = fx / pz * (v01 - tx * v21)
        w02 = fx / pz * (v02 - tx * v22)
        w10 = fy / pz * (v10 - ty * v20)
        w11 = fy / pz * (v11 - ty * v21)
        w12 = fy / pz * (v12 - ty * v22)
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
        kept = finite and pz > NEAR and det > 0  # not culled (on screen is tested below)
        mid = 0.5 * (cxx + cyy)
        lam = mid + math.sqrt(_max((0.1, mid * mid - det)))
        # Culled Gaussians go on with zeros, so every float -> int conversion below is defined.
        rad = _min((_INT_LIMIT, math.ceil(3.0 * math.sqrt(lam)))) if kept else 0.0
        u = _min((_INT_LIMIT, _max((-_INT_LIMIT, u)))) if kept else 0.0
        v = _min((_INT_LIMIT, _max((-_INT_LIMIT, v)))) if kept else 0.0
        x0 = _min((gx, _max((0, _int(math.floor((u - 0.5 - rad) / TILE))))))
        x1 = _min((gx, _max((0, _int(math.floor((u - 0.5 + rad + TILE - 1) / TILE))))))
        y0 = _min((gy, _max((0, _int(math.floor((v - 0.5 - rad) / TILE))))))
        y1 = _min((gy, _max((0, _int(math.floor((v - 0.5 + rad + TILE - 1) / TILE))))))
        shown = kept and x1 > x0 and y1 > y0
        radii[g] = _int(rad) if shown else 0
        visible = shown and np.float32(o) >= _ALPHA_MIN
        # The keys alone would give the drawn count, but LLVM vectorised this loop 20% slower
        # without this store (100k Gaussians, one thread: 3.2 vs 2.6 ms).
        drawn[g] = visible
        keys[g] = (((_as_uint64_bits(pz) >> shift) << shift) | g) if visible else _NOT_DRAWN
        # Outside this ellipse o exp(power) < 1/255; the margins keep rounding from dropping a pixel.
        reach = 2.0 * (log_opacity[g] + 1e-3)
        ex = _min((_INT_LIMIT, math.sqrt(reach * cxx) * (1 + 1e-4) + 1e-3)) if kept else 0.0
        ey = _min((_INT_LIMIT, math.sqrt(reach * cyy) * (1 + 1e-4) + 1e-3)) if kept else 0.0
        u32, v32, ex32, ey32 = np.float32(u), np.float32(v), np.float32(ex), np.float32(ey)
        row = i * _NPARAM
        params[np.uintp(row + _U)] = u32
        params[np.uintp(row + _V)] = v32
        params[np.uintp(row + _CA)] = cyy / det
        params[np.uintp(row + _CB)] = -cxy / det
        params[np.uintp(row + _CC)] = cxx / det
        params[np.uintp(row + _OP)] = o
        params[np.uintp(row + _R)] = cr
        params[np.uintp(row + _G)] = cg
        params[np.uintp(row + _B)] = cb
        params[np.uintp(row + _Z)] = pz
        # Bin only the getRect tiles that hold a pixel centre of the alpha >= 1/255 box, computed
        # in float32 exactly as the compositor computes its pixel box: the tiles dropped are the
        # ones it would skip anyway, so the image is unchanged and the tile lists get shorter.
        ra = _int(math.ceil(v32 - ey32 - _F0_5))
        rb = _int(math.floor(v32 + ey32 - _F0_5))
        ca = _int(math.ceil(u32 - ex32 - _F0_5))
        cb_ = _int(math.floor(u32 + ex32 - _F0_5))
        params[np.uintp(row + _ROW0)] = _as_float32_bits(ra)
        params[np.uintp(row + _ROW1)] = _as_float32_bits(rb)
        params[np.uintp(row + _COL0)] = _as_float32_bits(ca)
        params[np.uintp(row + _COL1)] = _as_float32_bits(cb_)
        params[np.uintp(row + _COL1 + 1)] = 0
        params[np.uintp(row + _COL1 + 2)] = 0
        r0 = _max((x0, ca // TILE))
        r2 = _max((y0, ra // TILE))
        rects[np.uintp(i4)] = r0
        rects[np.uintp(i4 + 1)] = _max((r0, _min((x1, cb_ // TILE + 1))))
        rects[np.uintp(i4 + 2)] = r2
        rects[np.uintp(i4 + 3)] = _max((r2, _min((y1, rb // TILE + 1))))
    return bad


class Scratch:
    """Buffers a thread's frames reuse, so a frame's arrays are not fresh pages to fault in: at
    100k Gaussians a frame's ~10 MB of new arrays cost ~2700 page faults, 6 ms of kernel time a
    frame on one core (and the faults of two threads queue on one lock). ``splat`` draws from one
    per thread; the stage functions allocate afresh unless given one, since what they return
    lives in it until its next frame."""

    def __init__(self):
        self._buffers: dict[str, np.ndarray] = {}

    def array(self, name: str, shape, dtype) -> np.ndarray:
        """An uninitialised ``shape`` array of ``dtype``, in the buffer kept under ``name`` (grown
        by half again when too small, so a scene that grows a little does not realloc each frame)."""
        dtype = np.dtype(dtype)
        shape = tuple(int(d) for d in np.atleast_1d(shape))
        nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        buf = self._buffers.get(name)
        if buf is None or buf.size < nbytes:
            buf = np.empty(max(nbytes, 0 if buf is None else buf.size * 3 // 2), np.uint8)
            self._buffers[name] = buf
        return buf[:nbytes].view(dtype).reshape(shape)


def _fresh(name, shape, dtype):
    return np.empty(shape, dtype)


_thread_scratch = threading.local()


def thread_scratch() -> Scratch:
    """The calling thread's ``Scratch`` (``splat``'s: its frames never outlive the call)."""
    scratch = getattr(_thread_scratch, "scratch", None)
    if scratch is None:
        scratch = _thread_scratch.scratch = Scratch()
    return scratch


def prepare_splats(means, quats, scales, opacities, colors, viewmat, K, width, height,
                   background=None, sh_degree=None, scratch: Scratch | None = None) -> Prepared:
    """Stage 1 of ``splat``: check, project (numba, per Gaussian) and depth-sort once per frame.
    With ``scratch`` the arrays it returns live in those buffers (until their next frame)."""
    _join_helper()
    args = (means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree)
    # Shapes here; the values of the per-Gaussian arrays are checked by the projection kernel.
    (means, quats, scales, opacities, colors, viewmat, K, width, height, background,
     sh_degree) = check_inputs(*args, lazy=True)
    if colors.ndim == 3 and sh_degree == 0:  # view-independent: no view directions needed
        rgb = np.maximum(eval_sh(colors, None, 0) + 0.5, 0.0)
    elif colors.ndim == 3:
        centre = -viewmat[:3, :3].T @ viewmat[:3, 3]
        d = means - centre
        with np.errstate(invalid="ignore"):  # NaN means are reported below, by name
            d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            rgb = np.maximum(eval_sh(colors, d, sh_degree) + 0.5, 0.0)
    else:
        rgb = colors
    n = means.shape[0]
    new = _fresh if scratch is None else scratch.array
    params = new("params", (n, _NPARAM), np.float32)
    rects = new("rects", (n, 4), np.int32)
    radii = new("radii", n, np.int32)
    depth = new("depth", n, np.float64)
    drawn = new("drawn", n, np.bool_)
    opacities = _c(opacities)
    log_opacity = new("log_opacity", n, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN opacities are reported below, by name
        np.maximum(opacities, ALPHA_MIN, out=log_opacity, dtype=np.float64)
        np.log(np.multiply(log_opacity, 255.0, out=log_opacity), out=log_opacity)
    keys = new("keys", n, np.uint64)
    shift = np.uint64(max(1, int(n - 1).bit_length()))
    bad = _on_threads(_project_slice, _threads(), _flat(means), _flat(quats), _flat(scales), opacities, _flat(rgb),
                      log_opacity, viewmat, K, width, height, params.reshape(-1), rects.reshape(-1), radii,
                      depth, drawn, keys, shift)
    if sum(bad):
        check_inputs(*args)  # raises, naming the array that holds the NaN or inf
    # Splats whose peak alpha (their opacity) is under 1/255 are not drawn: skipped everywhere.
    order = _depth_order_fast(keys, depth, int(np.count_nonzero(drawn)), shift, new("order", n, np.int64))
    return Prepared(params, rects, order, radii, background.astype(np.float32), width, height)


def _depth_order_fast(keys: np.ndarray, depths: np.ndarray, count: int, shift: np.uint64,
                      out: np.ndarray) -> np.ndarray:
    """``depth_order`` of the ``count`` drawn splats, by one numpy SIMD sort of packed uint64 keys
    (sorted in place; the projection kernel writes them, ``_NOT_DRAWN`` for the others).

    A key is the depth's float64 bit pattern (monotonic for positive floats: drawn depths are
    > NEAR) with its low ``shift`` bits replaced by the Gaussian's index, so sorting the keys
    orders by truncated depth, then by index (splats not drawn sort last); the rare runs of equal
    truncated depth are then put in full-depth order, ties by index, which gives the stable
    float64 argsort's order exactly.
    """
    keys.sort()
    keys = keys[:count]
    order = out[:count]
    np.bitwise_and(keys, (np.uint64(1) << shift) - np.uint64(1), out=order.view(np.uint64))
    truncated = keys >> shift
    tie = truncated[1:] == truncated[:-1]
    if tie.any():
        tied = np.zeros(order.size, bool)
        tied[1:] |= tie
        tied[:-1] |= tie
        at = np.flatnonzero(tied)
        run = np.cumsum(np.concatenate(([True], ~tie)))[at]  # which run of equal keys
        sub = order[at]  # index order within each run
        order[at] = sub[np.lexsort((sub, depths[sub], run))]
    return order


@dataclass
class Bins:
    """The splats of each screen tile, front to back.

    offsets (T+1,) int64: tile t's list is ids[offsets[t]:offsets[t + 1]] (tiles row-major);
    ids (P,) int32 rows of params; params (M, 16) float32: the drawn splats' Prepared.params rows,
    regrouped by the tile of their rect's corner (stable in depth order). The lists visit splats
    spread over the whole input order, so the compositor's reads of input-order rows would miss
    the cache; regrouped, one tile's splats sit in a few compact blocks.
    """

    offsets: np.ndarray
    ids: np.ndarray
    params: np.ndarray


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _bin_count(th, n_threads, rects, order, r, counts, corners, grid_x):
    """Slice ``th`` of the depth order: gather its tile ranges into r (so the fill pass reads
    them in sequence), count its (tile, splat) pairs per tile into counts (T,) and its splats per
    corner tile into corners (T,)."""
    n = order.size
    n_tiles = counts.size
    end = n * (th + 1) // n_threads
    for q in range(n * th // n_threads, end):
        if q + _AHEAD < end:
            _prefetch(rects, order[q + _AHEAD])
        k = order[q]
        r[q, 0], r[q, 1], r[q, 2], r[q, 3] = rects[k, 0], rects[k, 1], rects[k, 2], rects[k, 3]
        # A rect can be empty past the screen's edge (no list holds it): any corner will do.
        corners[_min((n_tiles - 1, r[q, 2] * grid_x + r[q, 0]))] += 1
        for ty in range(r[q, 2], r[q, 3]):
            for tx in range(r[q, 0], r[q, 1]):
                counts[ty * grid_x + tx] += 1


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _bin_fill(th, n_threads, r, order, params, cursor, corner_cursor, grid_x, ids, grouped):
    """Slice ``th`` of the depth order: copy each splat's row to its place in ``grouped`` (the
    next of its corner tile) and write that place into the lists of its tiles from cursor on."""
    n = order.size
    n_tiles = cursor.size
    end = n * (th + 1) // n_threads
    for q in range(n * th // n_threads, end):
        if q + _AHEAD < end:
            _prefetch(params, order[q + _AHEAD])
        k = order[q]
        c = _min((n_tiles - 1, r[q, 2] * grid_x + r[q, 0]))
        j = corner_cursor[c]
        corner_cursor[c] = j + 1
        for f in range(params.shape[1]):
            grouped[j, f] = params[k, f]
        for ty in range(r[q, 2], r[q, 3]):
            for tx in range(r[q, 0], r[q, 1]):
                t = ty * grid_x + tx
                ids[cursor[t]] = j
                cursor[t] += 1


def _slice_cursors(counts):
    """counts (threads, T) -> (offsets (T+1,), cursor (threads, T)): where each slice's entries of
    each tile start, the slices of a tile one after another in slice (depth) order."""
    ends = np.cumsum(counts.sum(0))
    offsets = np.zeros(counts.shape[1] + 1, np.int64)
    offsets[1:] = ends
    cursor = offsets[:-1] + np.cumsum(counts, axis=0) - counts
    return offsets, np.ascontiguousarray(cursor)


def bin_splats(prep: Prepared, scratch: Scratch | None = None) -> Bins:
    """Stage 2 of ``splat``: the tile lists in front-to-back order, over regrouped rows (in
    ``scratch``'s buffers, if given, until their next frame).

    Each thread counts, then fills, the pairs of one contiguous slice of the depth order; a
    slice's entries go after those of the slices before it in every tile (and in every corner
    group), so the lists are the serial ones whatever the thread count. Only storage moves in the
    regrouping: each list keeps its splats and their depth order, so the image is the same.
    """
    gx = (prep.width + TILE - 1) // TILE
    gy = (prep.height + TILE - 1) // TILE
    n_threads = _threads()
    new = _fresh if scratch is None else scratch.array
    r = new("bin_rects", (prep.order.size, 4), np.int32)
    counts = np.zeros((n_threads, gx * gy), np.int64)
    corners = np.zeros((n_threads, gx * gy), np.int64)
    _on_threads(_bin_count, n_threads, prep.rects, prep.order, r, counts, corners, gx,
                per_thread=(counts, corners))
    offsets, cursor = _slice_cursors(counts)
    _, corner_cursor = _slice_cursors(corners)
    ids = new("ids", offsets[-1], np.int32)
    grouped = new("grouped", (prep.order.size, _NPARAM), np.float32)
    # Copied as int32 bit patterns: a row holds int32 columns too.
    _on_threads(_bin_fill, n_threads, r, prep.order, prep.params.view(np.int32), cursor, corner_cursor, gx, ids,
                grouped.view(np.int32),
                per_thread=(cursor, corner_cursor))
    return Bins(offsets, ids, grouped)


# The pixel state of a tile: planes of TILE * TILE float32 (row-major), T first.
_T_PLANE, _R_PLANE, _G_PLANE, _B_PLANE, _Z_PLANE = range(5)
_PLANE = TILE * TILE


def _vector_math(builder, module):
    """Helpers emitting <TILE x float> LLVM IR (a 4x4 block is one vector: one AVX-512 register,
    or two AVX2 ones, as LLVM legalises it for the CPU)."""
    f32 = ir.FloatType()
    vec = ir.VectorType(f32, TILE)

    def const(x):
        return ir.Constant(vec, [ir.Constant(f32, float(np.float32(x)))] * TILE)

    def splat_(x):
        v = builder.insert_element(ir.Constant(vec, ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
        return builder.shuffle_vector(v, ir.Constant(vec, ir.Undefined),
                                      ir.Constant(ir.VectorType(ir.IntType(32), TILE), [0] * TILE))

    name = f"v{TILE}f32"
    fma_fn = cgutils.get_or_insert_function(module, ir.FunctionType(vec, [vec] * 3), f"llvm.fma.{name}")
    floor_fn = cgutils.get_or_insert_function(module, ir.FunctionType(vec, [vec]), f"llvm.floor.{name}")

    def fma(a, b, c):
        return builder.call(fma_fn, [a, b, c])

    def vmin(a, b):
        return builder.select(builder.fcmp_ordered("<", a, b), a, b)

    def vmax(a, b):
        return builder.select(builder.fcmp_ordered(">", a, b), a, b)

    def exp_neg(x):
        """Cephes' expf (within 2 ulp of libm) for x <= 0, lane-wise and branch-free (numba has no
        vector exp without Intel's SVML): exp(x) = 2^n exp(x - n ln 2), ln 2 split in two for an
        exact product, a degree-7 polynomial on [-ln2/2, ln2/2]; 2^n built in the exponent bits.
        Below _EXP_LO the result would be a denormal (and alpha < 1/255)."""
        x = vmax(x, const(_EXP_LO))
        n = builder.call(floor_fn, [fma(x, const(_LOG2E), const(0.5))])
        neg_n = builder.fneg(n)
        x = fma(neg_n, const(_LN2_HI), x)
        x = fma(neg_n, const(_LN2_LO), x)
        z = builder.fmul(x, x)
        y = const(_EXP_POLY[0])
        for c in _EXP_POLY[1:]:
            y = fma(y, x, const(c))
        y = builder.fadd(fma(y, z, x), const(1.0))
        i32v = ir.VectorType(ir.IntType(32), TILE)
        e = builder.add(builder.fptosi(n, i32v), ir.Constant(i32v, [127] * TILE))
        pow2 = builder.bitcast(builder.shl(e, ir.Constant(i32v, [23] * TILE)), vec)
        return builder.fmul(y, pow2)

    return vec, const, splat_, fma, vmin, exp_neg


# A tile's pixels as 16 blocks of 4x4 (one 16-lane vector each), blocks and the pixels in a
# block row-major: splats are ~5x7 pixels, so a 4x4 block wastes fewer lanes than a 16-pixel row
# (100k Gaussians at 512: 0.65 M block passes a frame against 1.12 M row passes, 4.8 live lanes
# in 16 a row pass).
_BLOCK = 4
# After the five planes, a tile's state holds its pixel centres: x of the 16 lanes of a block in
# each of the 4 block columns, then y in each of the 4 block rows (one load per block pass).
_X_CENTRES = 5 * _PLANE
_Y_CENTRES = _X_CENTRES + _BLOCK * TILE
_STATE = _Y_CENTRES + _BLOCK * TILE


@intrinsic
def _block_pass(typingctx, state, block, lanes, u, v, qa, qb, qc, op, cr, cg, cb, cz):
    """One splat over the 16 pixels of one 4x4 block of a tile, as one vector of 16 float32 lanes.

    state: the tile's pixel planes, then its pixel centres (``_STATE``,) float32 (``_X_CENTRES``,
    ``_Y_CENTRES``); block: the block's index in the tile's 4x4 grid (row-major); lanes: bits of
    the pixels to composite
    (live and in the splat's box). Per lane: power = -(a dx^2 + c dy^2) / 2 - b dx dy; alpha =
    min(0.99, op exp(power)), 0 where power > 0 or alpha < 1/255 (T, colour and depth then stay
    exactly as they are; the pixels outside the alpha >= 1/255 ellipse fail the alpha test); a
    pixel whose T would fall under 1e-4 stops before this splat. Returns the bits of the pixels
    that stopped (int64).
    """
    f32 = types.float32
    if not (isinstance(state, types.Array) and state.dtype == f32 and state.ndim == 1
            and isinstance(block, types.Integer) and all(t == f32 for t in (u, v, qa, qb, qc, op, cr, cg, cb, cz))):
        return None

    def codegen(context, builder, signature, args):
        (st, block_, lanes_, u_, v_, qa_, qb_, qc_, op_, cr_, cg_, cb_, cz_) = args
        vec, const, splat_, fma, vmin, exp_neg = _vector_math(builder, builder.module)
        i64 = ir.IntType(64)
        data = context.make_array(signature.args[0])(context, builder, st).data
        b64 = context.cast(builder, block_, signature.args[1], types.int64)

        def at(offset):
            return builder.bitcast(builder.gep(data, [offset]), vec.as_pointer())

        def plane(k):
            return at(builder.add(builder.mul(b64, ir.Constant(i64, TILE)), ir.Constant(i64, k * _PLANE)))

        # The centres of the block's pixels, kept per tile (integers + 0.5, exact in float32): dx,
        # dy and every product below are those of a pixel-by-pixel evaluation, so the image does
        # not depend on the block shape.
        column = builder.and_(b64, ir.Constant(i64, _BLOCK - 1))
        row = builder.lshr(b64, ir.Constant(i64, 2))
        def centres(index, first):
            return builder.load(at(builder.add(builder.mul(index, ir.Constant(i64, TILE)), ir.Constant(i64, first))),
                                align=4)

        x, y = centres(column, _X_CENTRES), centres(row, _Y_CENTRES)
        dx = builder.fsub(splat_(u_), x)
        dy = builder.fsub(splat_(v_), y)
        qdy = builder.fmul(builder.fmul(splat_(qc_), dy), dy)
        bdy = builder.fmul(splat_(qb_), dy)
        quad = fma(builder.fmul(splat_(qa_), dx), dx, qdy)
        power = fma(const(-0.5), quad, builder.fneg(builder.fmul(bdy, dx)))
        zero = const(0.0)
        alpha = vmin(const(ALPHA_MAX), builder.fmul(splat_(op_), exp_neg(vmin(power, zero))))
        bits = builder.trunc(context.cast(builder, lanes_, signature.args[4], types.int64), ir.IntType(TILE))
        keep = builder.and_(builder.bitcast(bits, ir.VectorType(ir.IntType(1), TILE)),
                            builder.and_(builder.fcmp_ordered("<=", power, zero),
                                         builder.fcmp_ordered(">=", alpha, const(ALPHA_MIN))))
        alpha = builder.select(keep, alpha, zero)
        t_ptr = plane(_T_PLANE)
        t = builder.load(t_ptr, align=4)
        t_next = builder.fmul(t, builder.fsub(const(1.0), alpha))
        stop = builder.and_(keep, builder.fcmp_ordered("<", t_next, const(T_MIN)))
        w = builder.select(stop, zero, builder.fmul(alpha, t))
        for k, c in ((_R_PLANE, cr_), (_G_PLANE, cg_), (_B_PLANE, cb_), (_Z_PLANE, cz_)):
            ptr = plane(k)
            builder.store(fma(splat_(c), w, builder.load(ptr, align=4)), ptr, align=4)
        builder.store(builder.select(stop, t, t_next), t_ptr, align=4)
        return builder.zext(builder.bitcast(stop, ir.IntType(TILE)), i64)

    return types.int64(*([state, block, lanes] + [f32] * 10)), codegen


def _span_masks() -> np.ndarray:
    """(4, 256) int64 lookup tables, indexed by lo * 16 + hi for a span lo..hi (0 <= lo <= hi < 16)
    of a tile's pixel rows or columns, so the compositor builds no mask bit by bit: [0] and [1]
    pack, 16 bits per block row (for rows) or block column (for columns), the block pixels in the
    span; [2] and [3] are the blocks of the tile's 4x4 grid in the span's block rows or columns."""
    masks = np.zeros((4, TILE * TILE), np.uint64)
    for lo in range(TILE):
        for hi in range(lo, TILE):
            at = lo * TILE + hi
            for g in range(TILE // _BLOCK):  # block row or column g
                a, b = max(lo - g * _BLOCK, 0), min(hi - g * _BLOCK, _BLOCK - 1)
                if a > b:
                    continue
                rows = sum(1 << (r * _BLOCK + c) for r in range(a, b + 1) for c in range(_BLOCK))
                cols = sum(1 << (r * _BLOCK + c) for r in range(_BLOCK) for c in range(a, b + 1))
                masks[0, at] |= np.uint64(rows << (TILE * g))
                masks[1, at] |= np.uint64(cols << (TILE * g))
                masks[2, at] |= np.uint64(0xF << (_BLOCK * g))
                masks[3, at] |= np.uint64(0x1111 << g)
    return masks.view(np.int64)  # (shifted right, the sign bits they may carry are masked off)


_SPANS = _span_masks()


@numba.njit(cache=True, error_model="numpy")
def _composite_tile(t, offsets, ids, params, boxes, grid_x, width, height, background, image, depth, state, live):
    """Composite one 16x16 tile front to back.

    A splat is evaluated a 4x4 block at a time (``_block_pass``: the block's 16 pixels as one
    vector), only on the blocks of its box that hold a live pixel. One bit per pixel still
    compositing, per block, and one per block holding such a pixel: finished pixels and blocks
    cost nothing later, and a splat whose box misses the live blocks costs one test. Returns the
    block passes it made. state (``_STATE``,) float32 and live (16,) int64 are the calling
    thread's scratch, overwritten.
    """
    passes = 0
    i0 = (t // grid_x) * TILE
    j0 = (t % grid_x) * TILE
    rows, cols = _min((TILE, height - i0)), _min((TILE, width - j0))
    # Scratch from the caller, reset by loops: np.zeros and slice assignment would each compile
    # numba's generic allocation and fill code, a good part of a fresh install's first frame.
    for p in range(_PLANE):
        state[p] = _F1  # T
    for p in range(_PLANE, 5 * _PLANE):
        state[p] = 0
    for g in range(_BLOCK):  # pixel centres: lane % 4 + 0.5 right of, lane // 4 + 0.5 below the block's corner
        for lane in range(TILE):
            state[_X_CENTRES + g * TILE + lane] = np.float32(j0 + g * _BLOCK + lane % _BLOCK) + _F0_5
            state[_Y_CENTRES + g * TILE + lane] = np.float32(i0 + g * _BLOCK + lane // _BLOCK) + _F0_5
    live_blocks = 0
    tile_rows, tile_cols = _SPANS[0, np.uintp(rows - 1)], _SPANS[1, np.uintp(cols - 1)]
    for b in range(TILE):  # pixels of a block past the image's edge are never live
        live[b] = (tile_rows >> (TILE * (b >> 2))) & (tile_cols >> (TILE * (b & 3))) & 0xFFFF
        live_blocks |= (1 if live[b] != 0 else 0) << b
    end = offsets[t + 1]
    for s in range(offsets[t], end):
        if s + _AHEAD_ROWS < end:
            _prefetch(params, ids[s + _AHEAD_ROWS])
        k = ids[s]
        # Pixel rows/columns whose centre lies in the splat's alpha >= 1/255 box, in the tile.
        ra = _max((0, np.intp(boxes[k, _ROW0]) - i0))
        rb = _min((rows - 1, np.intp(boxes[k, _ROW1]) - i0))
        ca = _max((0, np.intp(boxes[k, _COL0]) - j0))
        cb = _min((cols - 1, np.intp(boxes[k, _COL1]) - j0))
        if ra > rb or ca > cb:
            continue
        row_span, col_span = np.uintp(ra * TILE + rb), np.uintp(ca * TILE + cb)
        todo = _SPANS[2, row_span] & _SPANS[3, col_span] & live_blocks  # the box's live blocks
        if todo == 0:
            continue
        u, v, op = params[k, _U], params[k, _V], params[k, _OP]
        qa, qb, qc = params[k, _CA], params[k, _CB], params[k, _CC]
        cr, cg, cb_, cz = params[k, _R], params[k, _G], params[k, _B], params[k, _Z]
        box_rows, box_cols = _SPANS[0, row_span], _SPANS[1, col_span]
        while todo != 0:
            b = trailing_zeros(todo)
            todo &= todo - 1
            m = live[b] & (box_rows >> (TILE * (b >> 2))) & (box_cols >> (TILE * (b & 3)))
            if m == 0:
                continue
            stop = _block_pass(state, b, m, u, v, qa, qb, qc, op, cr, cg, cb_, cz)
            passes += 1
            if stop != 0:
                live[b] &= ~stop
                if live[b] == 0:
                    live_blocks &= ~(1 << b)
        if live_blocks == 0:
            break
    for i in range(rows):
        for j in range(cols):
            p = (i // _BLOCK * _BLOCK + j // _BLOCK) * TILE + i % _BLOCK * _BLOCK + j % _BLOCK
            tr = state[p]
            image[i0 + i, j0 + j, 0] = state[_R_PLANE * _PLANE + p] + tr * background[0]
            image[i0 + i, j0 + j, 1] = state[_G_PLANE * _PLANE + p] + tr * background[1]
            image[i0 + i, j0 + j, 2] = state[_B_PLANE * _PLANE + p] + tr * background[2]
            image[i0 + i, j0 + j, 3] = _F1 - tr
            depth[i0 + i, j0 + j] = state[_Z_PLANE * _PLANE + p]
    return passes


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _composite_worker(th, n_threads, offsets, ids, params, boxes, pairs, grid_x, width, height, background,
                      image, depth, counter, state, live):
    # Every thread takes the next pair of tiles from a shared atomic counter: tile costs differ by
    # orders of magnitude (background vs torso), so a static split would leave one core idle.
    passes = 0
    while True:
        q = _fetch_add(counter, 0, 1)
        if q >= pairs.shape[0]:
            return passes
        for e in range(2):
            if pairs[q, e] >= 0:
                passes += _composite_tile(pairs[q, e], offsets, ids, params, boxes, grid_x, width, height,
                                          background, image, depth, state, live)


def _tile_pairs(costs: np.ndarray, grid_x: int) -> np.ndarray:
    """The order the compositor takes tiles in: (P, 2) int64 pairs of side-by-side tiles (-1 past
    the grid's right edge), the heaviest pair first (empty ones last: they only write the
    background), so the pair a thread takes last is short and both cores finish together. The
    two tiles of a pair share many splats, whose rows the second finds in cache (100k Gaussians
    at 512, two threads: composite 12.8 -> 11.9 ms against single tiles heaviest first)."""
    grid_y = costs.size // grid_x
    tiles = np.full((grid_y, grid_x + grid_x % 2), -1, np.int64)
    tiles[:, :grid_x] = np.arange(costs.size).reshape(grid_y, grid_x)
    pairs = tiles.reshape(-1, 2)
    pair_costs = np.where(pairs >= 0, costs[pairs], 0).sum(1)
    return np.ascontiguousarray(pairs[np.argsort(-pair_costs, kind="stable")])


def composite_splats(prep: Prepared, bins: Bins, stats: dict | None = None):
    """Stage 3 of ``splat``: (rgba (H, W, 4), depth (H, W)) float32. ``stats`` (a dict) gets
    "block_passes": the 4x4-block evaluations made (benchmarks/splat.py's throughput)."""
    gx = (prep.width + TILE - 1) // TILE
    image = np.empty((prep.height, prep.width, 4), np.float32)
    depth = np.empty((prep.height, prep.width), np.float32)
    pairs = _tile_pairs(np.diff(bins.offsets), gx)
    n_threads = _threads()
    state = np.empty((n_threads, _STATE), np.float32)
    live = np.empty((n_threads, TILE), np.int64)
    grouped = _c(bins.params, np.float32)
    passes = _on_threads(_composite_worker, n_threads, _c(bins.offsets, np.int64), _c(bins.ids, np.int32),
                         grouped, grouped.view(np.int32), pairs, gx, prep.width, prep.height, prep.background, image,
                         depth, np.zeros(1, np.int64), state, live, per_thread=(state, live))
    if stats is not None:
        stats["block_passes"] = int(sum(passes))
    return image, depth


@numba.njit(nogil=True, cache=True, error_model="numpy")
def _rgb8_rows(th, n_threads, rgba, out):
    """Slice ``th`` of the pixels: flat (P * 4,) float32 RGBA -> flat (P * 3,) uint8 RGB (flat and
    unsigned-indexed, so LLVM vectorises the loop)."""
    n = rgba.shape[0] // 4
    for i in range(n * th // n_threads, n * (th + 1) // n_threads):
        for c in range(3):
            x = rgba[np.uintp(i * 4 + c)]
            out[np.uintp(i * 3 + c)] = np.uint8(_min((_F1, _max((np.float32(0.0), x)))) * np.float32(255.0) + _F0_5)


def to_rgb8(rgba: np.ndarray, image: np.ndarray | None = None) -> np.ndarray:
    """A rendered frame's (H, W, 4) float32 RGBA -> (H, W, 3) uint8 RGB: round(clip(rgb, 0, 1) *
    255), half up; with ``image`` (H, W, 3) float in [0, 1], of rgb + (1 - alpha) image (the
    premultiplied RGBA rendered on black, over that image). Without an image, one numba pass
    (numpy's ``(np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)`` in float32 made four)."""
    if image is not None:
        return (np.clip(rgba[..., :3] + (1.0 - rgba[..., 3:4]) * image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    rgba = _c(rgba, np.float32)
    out = np.empty(rgba.shape[:2] + (3,), np.uint8)
    _on_threads(_rgb8_rows, _threads(), rgba.reshape(-1), out.reshape(-1))
    return out


# --------------------------------------------------------------------------- first frame

_helper: subprocess.Popen | None = None
_helper_lock = threading.Lock()


def start_compiling():
    """On a fresh install (no numba cache index for a kernel yet), compile the projection kernel
    (and the uint8 conversion) in a child process, into numba's disk cache, while this process goes
    on loading; the first ``prepare_splats`` compiles the binning and compositing kernels here
    meanwhile, waits for the child and loads the projection from the cache. This process starts
    compiling later (after the avatar loads), so it takes the smaller share: the child is done
    first. Does nothing once cached."""
    global _helper
    kernels = (_project_slice, _bin_count, _bin_fill, _composite_worker, _rgb8_rows)
    with _helper_lock:
        if _helper is not None or all(os.path.exists(k._cache._cache_file._index_path) for k in kernels):
            return
        _helper = subprocess.Popen([sys.executable, "-c", "from dwg.runtime.splat._kernels import "
                                    "_compile_projection; _compile_projection()"],
                                   stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        atexit.register(_helper.kill)  # a run that ends before its first frame leaves no child behind


def _join_helper():
    global _helper
    if _helper is None:
        return
    with _helper_lock:
        if _helper is None:
            return
        _compile_bins_and_compositor()
        try:
            _helper.wait(timeout=300)  # whatever its exit status: a kernel it did not cache compiles here
        except subprocess.TimeoutExpired:
            _helper.kill()
        _helper = None


def _compile_projection():
    """Compile the projection kernel for an avatar's argument types (float32 Gaussians, float64
    RGB as the SH evaluation gives, float64 camera): one splat's worth; and the uint8 conversion."""
    f32 = np.float32
    K = np.array([[16.0, 0, 8], [0, 16, 8], [0, 0, 1]])
    prepare_splats(np.array([[0, 0, 2]], f32), np.array([[1, 0, 0, 0]], f32), np.full((1, 3), 0.1, f32),
                   np.ones(1, f32), np.full((1, 3), 0.5), np.eye(4), K, TILE, TILE)
    to_rgb8(np.zeros((1, 1, 4), f32))


def _compile_bins_and_compositor():
    """Compile binning and compositing for their production argument types: an empty 16x16 frame."""
    f32 = np.float32
    empty = np.empty((0, _NPARAM), f32)
    prep = Prepared(empty, np.empty((0, 4), np.int32), np.empty(0, np.int64), np.empty(0, np.int32),
                    np.zeros(3, f32), TILE, TILE)
    composite_splats(prep, bin_splats(prep))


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


def _flat(a):
    """The flat C-order view of ``a`` (a copy only if ``a`` is not C-contiguous)."""
    return np.ascontiguousarray(a).reshape(-1)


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
    return at_once(_worker_pool(n_threads - 1), [functools.partial(call, th) for th in range(n_threads)])


def _worker_pool(size: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < size:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=size, thread_name_prefix="dwg-splat")
            _pool_size = size
        return _pool

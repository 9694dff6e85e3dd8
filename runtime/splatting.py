"""3D Gaussian splatting on the CPU (numpy + numba): the runtime twin of ``dwg.train.render.rasterize``.

Conventions and constants (REFERENCE 6; the Inria rasterizer the paper's authors trained with):

- ``means`` (N, 3) world positions; ``quats`` (N, 4) wxyz, normalised here; ``scales`` (N, 3)
  linear standard deviations; ``opacities`` (N,) in [0, 1]; ``colors`` (N, 3) RGB, or (N, K, 3)
  spherical-harmonic coefficients (DC first, K = (d + 1)^2, Inria's basis order) evaluated along
  the unit direction from the camera centre to the mean, colour = max(0, 0.5 + SH).
- ``viewmat`` (4, 4) world -> camera, OpenCV axes (x right, y down, z forward); ``K`` (3, 3).
  Pixel (row i, column j) is evaluated at its centre (j + 0.5, i + 0.5); the mean projects to
  (fx x / z + cx, fy y / z + cy).
- 3D covariance R S S^T R^T; 2D covariance J W Sigma W^T J^T + 0.3 I, with the EWA Jacobian
  evaluated at x/z, y/z clamped to +-1.3 tan(fov/2) (tan(fovx/2) = W / (2 fx)). Gaussians with
  camera z <= 0.2 (compared in float64) or a singular 2D covariance are culled (radius 0).
- Screen radius ceil(3 sqrt(lambda_max)) with lambda_max = mid + sqrt(max(0.1, mid^2 - det))
  (Inria's guard); a Gaussian is binned into every 16x16 tile that Inria's ``getRect`` gives for
  that radius, and inside a tile it is evaluated at every pixel (so binning is part of the image).
- alpha = min(0.99, o exp(-0.5 d^T Sigma'^-1 d)); splats with alpha < 1/255 are skipped; front to
  back in camera-z order (stable: ties keep input order); a pixel stops before the splat that would
  take its transmittance T below 1e-4.
- RGB = sum c_i a_i T_i + T_final * background; A = 1 - T_final; depth = sum z_i a_i T_i (the
  alpha-weighted camera z, not normalised: divide by A for the expected depth).

``splat_reference`` is the readable vectorised-numpy oracle; ``splat`` is the fast path: a parallel
numba per-Gaussian projection (the same float64 formulas, written as scalars; it also counts NaN and
inf inputs), one depth sort per frame (numpy's SIMD sort of packed depth|index keys, equal to the
stable argsort), numba tile binning (parallel over slices of the depth order) and per-tile
compositing (each thread takes the next tile, heaviest first, from an atomic counter, since tile
costs differ by orders of magnitude; it reads the splats' rows regrouped by screen tile, not in
input order, so they stay in cache; a pixel leaves its row's live bitmask when its
transmittance is spent, so later splats skip it; JIT cached on disk, so only the first run on a
machine pays the compile). The fast path bins a splat only into the getRect tiles that hold a pixel
centre of its alpha >= 1/255 box: the tiles it drops are ones where every pixel would skip the
splat, so the image is the getRect image bit for bit, with ~20% fewer (tile, splat) pairs. In
a tile, a pixel whose quadratic form already puts alpha under 1/255 skips the exp, and a splat
that misses the rows and columns still compositing costs one test.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwg.usd.errors import DwgError

TILE = 16
BLUR = 0.3
NEAR = 0.2
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
FOV_CLAMP = 1.3

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


class SplatInputError(DwgError):
    """A splatting argument is malformed (the message names the argument and the fix)."""


@dataclass
class Projected:
    """Per-Gaussian screen-space quantities (float64), culled ones have ``radii == 0``.

    means2d (N, 2) pixel coordinates (u, v); conics (N, 3) upper triangle (a, b, c) of the inverse
    2D covariance; cov2d (N, 3) the 2D covariance (xx, xy, yy) including the blur; depths (N,)
    camera z; radii (N,) int32 screen radius in pixels; colors (N, 3) RGB after SH evaluation.
    """

    means2d: np.ndarray
    conics: np.ndarray
    cov2d: np.ndarray
    depths: np.ndarray
    radii: np.ndarray
    colors: np.ndarray


def _as_finite(name: str, x, shape_desc: str, ndim: int | tuple[int, ...], lazy: bool = False) -> np.ndarray:
    # lazy: float32/float64 arrays are kept as they are and not scanned for NaN here (the fast
    # path's projection kernel reads them into float64 and counts the non-finite ones itself).
    if lazy and isinstance(x, np.ndarray) and x.dtype in (np.float32, np.float64):
        a = x
    else:
        a = np.asarray(x, dtype=np.float64)
        lazy = False
    ndims = (ndim,) if isinstance(ndim, int) else ndim
    if a.ndim not in ndims:
        raise SplatInputError(f"splat: {name} must have shape {shape_desc}, got {a.shape}")
    if not lazy and not np.all(np.isfinite(a)):
        raise SplatInputError(f"splat: {name} contains NaN or inf; remove or fix those Gaussians")
    return a


def check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height,
                 background=None, sh_degree=None, lazy=False):
    """Validate and convert the splatting arguments to float64 arrays.

    Returns (means, quats, scales, opacities, colors, viewmat, K, width, height, background,
    sh_degree) with sh_degree None for RGB colours. Raises SplatInputError naming the argument.
    ``lazy`` (the fast path): float32/float64 per-Gaussian arrays (colours only when RGB) are
    returned as they are, with their shapes checked but not their values.
    """
    means = _as_finite("means", means, "(N, 3)", 2, lazy)
    n = means.shape[0]
    if means.shape[1] != 3:
        raise SplatInputError(f"splat: means must have shape (N, 3), got {means.shape}")
    quats = _as_finite("quats", quats, "(N, 4) wxyz", 2, lazy)
    if quats.shape != (n, 4):
        raise SplatInputError(f"splat: quats must have shape ({n}, 4) wxyz, got {quats.shape}")
    scales = _as_finite("scales", scales, "(N, 3) linear", 2, lazy)
    if scales.shape != (n, 3):
        raise SplatInputError(f"splat: scales must have shape ({n}, 3) (linear, not log), got {scales.shape}")
    opacities = _as_finite("opacities", opacities, "(N,)", 1, lazy)
    if opacities.shape != (n,):
        raise SplatInputError(f"splat: opacities must have shape ({n},), got {opacities.shape}")
    colors = _as_finite("colors", colors, "(N, 3) RGB or (N, K, 3) SH", (2, 3),
                        lazy and np.ndim(colors) == 2)
    if colors.shape[0] != n or colors.shape[-1] != 3:
        raise SplatInputError(f"splat: colors must have shape ({n}, 3) or ({n}, K, 3), got {colors.shape}")
    if colors.ndim == 3:
        k = colors.shape[1]
        if sh_degree is None:
            sh_degree = int(round(np.sqrt(k))) - 1
            if (sh_degree + 1) ** 2 != k:
                raise SplatInputError(f"splat: colors has K={k} SH coefficients, not a square; pass sh_degree")
        sh_degree = int(sh_degree)
        if not 0 <= sh_degree <= 3 or (sh_degree + 1) ** 2 > k:
            raise SplatInputError(f"splat: sh_degree={sh_degree} needs 0..3 and (d+1)^2 <= K={k}")
    elif sh_degree is not None:
        raise SplatInputError("splat: sh_degree given but colors is (N, 3) RGB; pass (N, K, 3) SH coefficients")
    viewmat = _as_finite("viewmat", viewmat, "(4, 4)", 2)
    if viewmat.shape != (4, 4):
        raise SplatInputError(f"splat: viewmat must have shape (4, 4) world->camera, got {viewmat.shape}")
    K = _as_finite("K", K, "(3, 3)", 2)
    if K.shape != (3, 3):
        raise SplatInputError(f"splat: K must have shape (3, 3), got {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SplatInputError(f"splat: K focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise SplatInputError(f"splat: width/height must be positive, got {width}x{height}")
    if background is None:
        background = np.zeros(3)
    else:
        background = _as_finite("background", background, "(3,)", 1)
        if background.shape != (3,):
            raise SplatInputError(f"splat: background must have shape (3,), got {background.shape}")
    return means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree


def eval_sh(coeffs: np.ndarray, dirs: np.ndarray, degree: int) -> np.ndarray:
    """Real SH of ``degree`` (0..3) at unit ``dirs`` (N, 3): sum_k coeffs[:, k] Y_k, (N, 3).

    Basis order and signs are Inria's (and gsplat's); ``coeffs`` (N, K, 3) with K >= (degree+1)^2.
    """
    out = SH_C0 * coeffs[:, 0]
    if degree < 1:
        return out
    x, y, z = (dirs[:, i:i + 1] for i in range(3))
    out = out - SH_C1 * y * coeffs[:, 1] + SH_C1 * z * coeffs[:, 2] - SH_C1 * x * coeffs[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * coeffs[:, 4] + SH_C2[1] * yz * coeffs[:, 5]
           + SH_C2[2] * (2 * zz - xx - yy) * coeffs[:, 6] + SH_C2[3] * xz * coeffs[:, 7]
           + SH_C2[4] * (xx - yy) * coeffs[:, 8])
    if degree < 3:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * coeffs[:, 9] + SH_C3[1] * xy * z * coeffs[:, 10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[:, 11]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[:, 12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[:, 13] + SH_C3[5] * z * (xx - yy) * coeffs[:, 14]
            + SH_C3[6] * x * (xx - 3 * yy) * coeffs[:, 15])


def quat_to_rotmat(quats: np.ndarray) -> np.ndarray:
    """(N, 4) wxyz, any norm -> (N, 3, 3) rotation matrices (a zero quaternion gives identity)."""
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    q = np.where(norm > 0, quats / np.where(norm > 0, norm, 1.0), np.array([1.0, 0.0, 0.0, 0.0]))
    w, x, y, z = q.T
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1).reshape(-1, 3, 3)


def project_gaussians(means, quats, scales, opacities, colors, viewmat, K, width, height,
                      sh_degree=None) -> Projected:
    """EWA projection of checked float64 inputs (see the module docstring for the formulas)."""
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    p = means @ Rw.T + tw
    z = p[:, 2]
    in_front = z > NEAR
    zs = np.where(in_front, z, 1.0)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * p[:, 0] / zs + cx
    v = fy * p[:, 1] / zs + cy
    limx, limy = FOV_CLAMP * width / (2 * fx), FOV_CLAMP * height / (2 * fy)
    tx = np.clip(p[:, 0] / zs, -limx, limx)
    ty = np.clip(p[:, 1] / zs, -limy, limy)
    # Rows of J W: J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] (tx = clamped x/z).
    j0 = (fx / zs)[:, None] * (Rw[0][None] - tx[:, None] * Rw[2][None])
    j1 = (fy / zs)[:, None] * (Rw[1][None] - ty[:, None] * Rw[2][None])
    M = quat_to_rotmat(quats) * scales[:, None, :]  # R S: covariance = M M^T
    a0 = np.einsum("ni,nij->nj", j0, M)
    a1 = np.einsum("ni,nij->nj", j1, M)
    cxx = np.einsum("ni,ni->n", a0, a0) + BLUR
    cxy = np.einsum("ni,ni->n", a0, a1)
    cyy = np.einsum("ni,ni->n", a1, a1) + BLUR
    det = cxx * cyy - cxy * cxy
    ok = in_front & (det > 0)
    dets = np.where(ok, det, 1.0)
    conics = np.stack([cyy / dets, -cxy / dets, cxx / dets], axis=1)
    mid = 0.5 * (cxx + cyy)
    lam = mid + np.sqrt(np.maximum(0.1, mid * mid - det))
    radii = np.where(ok, np.ceil(3.0 * np.sqrt(lam)), 0).astype(np.int32)
    means2d = np.stack([u, v], axis=1)
    x0, x1, y0, y1 = tile_rects(means2d, radii, width, height)
    radii = np.where((x1 > x0) & (y1 > y0), radii, 0).astype(np.int32)
    if colors.ndim == 3:
        centre = -Rw.T @ tw
        d = means - centre
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        rgb = np.maximum(eval_sh(colors, d, sh_degree) + 0.5, 0.0)
    else:
        rgb = colors
    return Projected(means2d, conics, np.stack([cxx, cxy, cyy], axis=1), z, radii, rgb)


def tile_rects(means2d: np.ndarray, radii: np.ndarray, width: int, height: int):
    """Tile ranges [x0, x1) x [y0, y1) per Gaussian, as Inria's getRect (its pixel grid is ours - 0.5)."""
    gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    r = radii.astype(np.float64)
    px, py = means2d[:, 0] - 0.5, means2d[:, 1] - 0.5
    x0 = np.clip(np.floor((px - r) / TILE), 0, gx).astype(np.int64)
    x1 = np.clip(np.floor((px + r + TILE - 1) / TILE), 0, gx).astype(np.int64)
    y0 = np.clip(np.floor((py - r) / TILE), 0, gy).astype(np.int64)
    y1 = np.clip(np.floor((py + r + TILE - 1) / TILE), 0, gy).astype(np.int64)
    return x0, x1, y0, y1


def depth_order(depths: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Indices of visible Gaussians front to back (stable: equal depths keep input order)."""
    vis = np.flatnonzero(radii > 0)
    return vis[np.argsort(depths[vis], kind="stable")]


def splat_reference(means, quats, scales, opacities, colors, viewmat, K, width, height,
                    background=None, sh_degree=None, return_depth=False):
    """Readable vectorised-numpy splatting (the oracle for ``splat`` and the torch rasteriser).

    Same arguments and result as ``splat``: float32 RGBA (H, W, 4), and depth (H, W) when asked.
    """
    (means, quats, scales, opacities, colors, viewmat, K, width, height, background,
     sh_degree) = check_inputs(means, quats, scales, opacities, colors, viewmat, K, width, height,
                               background, sh_degree)
    f32 = np.float32
    proj = project_gaussians(means, quats, scales, opacities, colors, viewmat, K, width, height, sh_degree)
    order = depth_order(proj.depths, proj.radii)
    x0, x1, y0, y1 = (r[order] for r in tile_rects(proj.means2d, proj.radii, width, height))
    mean2d = proj.means2d[order].astype(f32)
    conic = proj.conics[order].astype(f32)
    opac = opacities[order].astype(f32)
    rgb = proj.colors[order].astype(f32)
    z = proj.depths[order].astype(f32)
    bg = background.astype(f32)

    image = np.zeros((height, width, 4), f32)
    depth = np.zeros((height, width), f32)
    for ty in range((height + TILE - 1) // TILE):
        for tx in range((width + TILE - 1) // TILE):
            i0, j0 = ty * TILE, tx * TILE
            i1, j1 = min(i0 + TILE, height), min(j0 + TILE, width)
            ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
            pix = np.stack([jj.ravel() + f32(0.5), ii.ravel() + f32(0.5)], axis=1).astype(f32)
            ids = np.flatnonzero((x0 <= tx) & (tx < x1) & (y0 <= ty) & (ty < y1))  # keeps depth order
            if ids.size == 0:
                image[i0:i1, j0:j1, :3] = bg
                continue
            d = mean2d[ids][None] - pix[:, None]  # (P, L, 2)
            a, b, c = conic[ids, 0], conic[ids, 1], conic[ids, 2]
            power = f32(-0.5) * (a * d[..., 0] ** 2 + c * d[..., 1] ** 2) - b * d[..., 0] * d[..., 1]
            alpha = np.minimum(f32(ALPHA_MAX), opac[ids] * np.exp(power))
            alpha[(power > 0) | (alpha < f32(ALPHA_MIN))] = 0  # skipped splats leave T unchanged
            t_after = np.cumprod(f32(1) - alpha, axis=1)
            # T is non-increasing, so "stop before the splat that takes T below 1e-4" keeps a prefix.
            keep = t_after >= f32(T_MIN)
            t_before = np.concatenate([np.ones_like(t_after[:, :1]), t_after[:, :-1]], axis=1)
            w = np.where(keep, alpha * t_before, f32(0))
            t_final = np.where(keep, t_after, f32(1)).min(axis=1)
            out = w @ rgb[ids] + t_final[:, None] * bg
            shape = (i1 - i0, j1 - j0)
            image[i0:i1, j0:j1, :3] = out.reshape(*shape, 3)
            image[i0:i1, j0:j1, 3] = (f32(1) - t_final).reshape(shape)
            depth[i0:i1, j0:j1] = (w @ z[ids]).reshape(shape)
    return (image, depth) if return_depth else image


# ---------------------------------------------------------------------------------------------
# Fast path: numba projection, one depth sort, numba binning and per-tile compositing.
# ---------------------------------------------------------------------------------------------
import numba  # noqa: E402  (kept next to the kernels it serves)
from numba.cpython.unsafe.numbers import trailing_zeros  # noqa: E402
from numba.core import cgutils, types  # noqa: E402
from numba.extending import intrinsic  # noqa: E402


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

_F0_5 = np.float32(0.5)
_F1 = np.float32(1.0)
_FM0_5 = np.float32(-0.5)
_ALPHA_MAX = np.float32(ALPHA_MAX)
_ALPHA_MIN = np.float32(ALPHA_MIN)
_T_MIN = np.float32(T_MIN)
# Columns of the per-splat parameter rows handed to the compositor (front-to-back order).
_U, _V, _CA, _CB, _CC, _OP, _R, _G, _B, _Z, _EX, _EY, _RE = range(13)
_NPARAM = 13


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


@numba.njit(parallel=True, cache=True)
def _project_kernel(means, quats, scales, opacities, rgb, viewmat, K, width, height,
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
    for g in numba.prange(means.shape[0]):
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
    # Shapes here; the values of the per-Gaussian arrays are checked by the parallel kernel.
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
    if _project_kernel(means, quats, scales, opacities, rgb, viewmat, K, width, height,
                       params, rects, radii, depth, drawn):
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


@numba.njit(parallel=True, cache=True)
def _depth_keys(depths, drawn, shift):
    bits = depths.view(np.uint64)
    keys = np.empty(depths.size, np.uint64)
    m = 0
    for g in numba.prange(depths.size):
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


@numba.njit(parallel=True, cache=True)
def _bin_tiles(rects, order, grid_x, n_tiles, n_threads):
    """Per-tile lists of splat rows, concatenated; each list keeps the ``order`` (depth) order.

    Each thread counts, then fills, the pairs of one contiguous slice of ``order``; a slice's
    entries go after those of the slices before it in every tile, so the lists are the serial
    ones whatever the thread count.
    """
    n = order.size
    # Tile ranges gathered once in depth order, so both passes below read them in sequence.
    r = np.empty((n, 4), np.int32)
    for q in numba.prange(n):
        k = order[q]
        r[q, 0], r[q, 1], r[q, 2], r[q, 3] = rects[0, k], rects[1, k], rects[2, k], rects[3, k]
    counts = np.zeros((n_threads, n_tiles), np.int64)
    for th in numba.prange(n_threads):
        for q in range(n * th // n_threads, n * (th + 1) // n_threads):
            for ty in range(r[q, 2], r[q, 3]):
                for tx in range(r[q, 0], r[q, 1]):
                    counts[th, ty * grid_x + tx] += 1
    offsets = np.zeros(n_tiles + 1, np.int64)
    cursor = np.empty((n_threads, n_tiles), np.int64)
    for t in range(n_tiles):
        c = offsets[t]
        for th in range(n_threads):
            cursor[th, t] = c
            c += counts[th, t]
        offsets[t + 1] = c
    ids = np.empty(offsets[n_tiles], np.int32)
    for th in numba.prange(n_threads):
        for q in range(n * th // n_threads, n * (th + 1) // n_threads):
            k = order[q]
            for ty in range(r[q, 2], r[q, 3]):
                for tx in range(r[q, 0], r[q, 1]):
                    t = ty * grid_x + tx
                    ids[cursor[th, t]] = k
                    cursor[th, t] += 1
    return offsets, ids


def bin_splats(prep: Prepared):
    """Stage 2 of ``splat``: (offsets (T+1,), ids (P,)) tile lists in front-to-back order."""
    gx = (prep.width + TILE - 1) // TILE
    gy = (prep.height + TILE - 1) // TILE
    return _bin_tiles(prep.rects, prep.order, gx, gx * gy, numba.get_num_threads())




@numba.njit(cache=True)
def _composite_tile(t, offsets, ids, params, grid_x, width, height, background, image, depth):
    """Composite one 16x16 tile front to back (a plain function: the parallel loop only calls it)."""
    full = (1 << TILE) - 1
    i0 = (t // grid_x) * TILE
    j0 = (t % grid_x) * TILE
    i1 = min(i0 + TILE, height)
    j1 = min(j0 + TILE, width)
    trans = np.ones(TILE * TILE, np.float32)
    acc = np.zeros((TILE * TILE, 4), np.float32)  # r, g, b, depth
    # One bit per pixel still compositing, per tile row: finished pixels cost nothing later.
    rows = np.zeros(TILE, np.int64)
    for i in range(i1 - i0):
        rows[i] = (1 << (j1 - j0)) - 1
    active = (i1 - i0) * (j1 - j0)
    # Bounding bits of what is still live: rows holding a live pixel and the union of live
    # columns; a splat whose box misses them costs one test (a body's inner tiles fill up early).
    live_rows = (1 << (i1 - i0)) - 1
    live_cols = rows[0]
    for s in range(offsets[t], offsets[t + 1]):
        k = ids[s]
        # Scalars in locals: the stores into acc/trans could alias params for the compiler.
        u, v, op = params[k, _U], params[k, _V], params[k, _OP]
        qa, qb, qc = params[k, _CA], params[k, _CB], params[k, _CC]
        cr, cg, cb_, cz = params[k, _R], params[k, _G], params[k, _B], params[k, _Z]
        ex, ey = params[k, _EX], params[k, _EY]
        # power below this gives alpha < 1/255 (with a margin): skip the exp for those pixels.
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
        stopped = False
        while rspan != 0:
            r = trailing_zeros(rspan)
            rspan &= rspan - 1
            i = i0 + r
            m = rows[r] & span
            if m == 0:
                continue
            dy = v - (np.float32(i) + _F0_5)
            while m != 0:
                c = trailing_zeros(m)
                m &= m - 1
                dx = u - (np.float32(j0 + c) + _F0_5)
                power = _FM0_5 * (qa * dx * dx + qc * dy * dy) - qb * dx * dy
                if power < low:
                    continue
                alpha = min(_ALPHA_MAX, op * np.exp(power))
                # Branch-free skip (mispredictions cost more than the exp): a skipped splat gets
                # alpha 0, which leaves T, the colour and the depth exactly unchanged below.
                alpha = alpha if (power <= 0) & (alpha >= _ALPHA_MIN) else np.float32(0)
                p = r * TILE + c
                t_next = trans[p] * (_F1 - alpha)
                if t_next < _T_MIN:
                    rows[r] &= ~(1 << c)
                    active -= 1
                    stopped = True
                    continue
                w = alpha * trans[p]
                acc[p, 0] += cr * w
                acc[p, 1] += cg * w
                acc[p, 2] += cb_ * w
                acc[p, 3] += cz * w
                trans[p] = t_next
        if stopped:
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
            for c in range(3):
                image[i, j, c] = acc[p, c] + trans[p] * background[c]
            image[i, j, 3] = _F1 - trans[p]
            depth[i, j] = acc[p, 3]


@numba.njit(parallel=True, cache=True)
def _composite_tiles(offsets, ids, params, tiles, grid_x, width, height, background, image, depth,
                     counter, n_threads):
    # One loop body per thread, each taking the next tile from a shared atomic counter: numba's
    # prange splits its range statically into one block per thread, and tile costs differ by
    # orders of magnitude (background vs torso), so a static split leaves one core idle.
    for _ in numba.prange(n_threads):
        while True:
            q = _fetch_add(counter, 0, 1)
            if q >= tiles.size:
                break
            _composite_tile(tiles[q], offsets, ids, params, grid_x, width, height, background,
                            image, depth)


@numba.njit(parallel=True, cache=True)
def _tile_coherent(rects, order, params, ids, grid_x, n_tiles, n_threads):
    """(params2, ids2): the drawn rows regrouped by the tile of their rect's corner, ids remapped.

    The tile lists visit splats spread over the whole input order, so the compositor's reads of
    their rows would miss the cache; regrouped, one tile's splats sit in a few compact blocks.
    Only storage moves: each list keeps its splats and their depth order, so the image is the same.
    """
    m = order.size
    slot = np.empty(params.shape[0], np.int32)
    # A counting sort by corner tile, stable in depth order, per thread slice as in _bin_tiles.
    counts = np.zeros((n_threads, n_tiles), np.int64)
    for th in numba.prange(n_threads):
        for q in range(m * th // n_threads, m * (th + 1) // n_threads):
            k = order[q]
            # A rect can be empty past the screen's edge (no list holds it): any slot will do.
            counts[th, min(n_tiles - 1, rects[2, k] * grid_x + rects[0, k])] += 1
    c = 0
    for t in range(n_tiles):
        for th in range(n_threads):
            c, counts[th, t] = c + counts[th, t], c
    params2 = np.empty((m, params.shape[1]), params.dtype)
    for th in numba.prange(n_threads):
        for q in range(m * th // n_threads, m * (th + 1) // n_threads):
            k = order[q]
            t = min(n_tiles - 1, rects[2, k] * grid_x + rects[0, k])
            j = counts[th, t]
            counts[th, t] = j + 1
            slot[k] = j
            for f in range(params.shape[1]):
                params2[j, f] = params[k, f]
    ids2 = np.empty(ids.size, np.int32)
    for s in numba.prange(ids.size):
        ids2[s] = slot[ids[s]]
    return params2, ids2


def composite_splats(prep: Prepared, offsets, ids):
    """Stage 3 of ``splat``: (rgba (H, W, 4), depth (H, W)) float32."""
    gx = (prep.width + TILE - 1) // TILE
    image = np.empty((prep.height, prep.width, 4), np.float32)
    depth = np.empty((prep.height, prep.width), np.float32)
    # Heaviest tiles first (empty ones last: they only write the background), so the tile a
    # thread takes last is short and both cores finish together.
    tiles = np.argsort(-np.diff(offsets), kind="stable")
    params, ids = _tile_coherent(prep.rects, prep.order, prep.params, ids, gx, offsets.size - 1,
                                 numba.get_num_threads())
    _composite_tiles(offsets, ids, params, tiles, gx, prep.width, prep.height,
                     prep.background, image, depth, np.zeros(1, np.int64), numba.get_num_threads())
    return image, depth


def splat(means, quats, scales, opacities, colors, viewmat, K, width, height,
          background=None, sh_degree=None, return_depth=False):
    """Render 3D Gaussians on the CPU (conventions and constants in the module docstring).

    means (N, 3), quats (N, 4) wxyz, scales (N, 3) linear, opacities (N,), colors (N, 3) RGB or
    (N, K, 3) SH with ``sh_degree`` (default: from K), viewmat (4, 4) world->camera OpenCV,
    K (3, 3), background (3,) (default black). Returns float32 RGBA (H, W, 4), plus the
    alpha-weighted depth (H, W) when ``return_depth``. Raises SplatInputError on bad input.
    """
    prep = prepare_splats(means, quats, scales, opacities, colors, viewmat, K, width, height,
                          background, sh_degree)
    offsets, ids = bin_splats(prep)
    image, depth = composite_splats(prep, offsets, ids)
    return (image, depth) if return_depth else image

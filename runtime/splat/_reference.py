"""The readable vectorised-numpy splatter: the oracle for the fast path and the torch rasteriser.

It follows the conventions of ``dwg.runtime.splat._conventions`` step by step (project, depth-sort,
bin per 16x16 tile, composite front to back) with whole-array numpy operations.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwg.runtime.rotations import quat_to_rotmat
from dwg.runtime.splat._checks import check_inputs
from dwg.runtime.splat._conventions import (ALPHA_MAX, ALPHA_MIN, BLUR, FOV_CLAMP, NEAR, T_MIN, TILE,
                                            eval_sh)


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

"""Differentiable 3D Gaussian rasterisation in pure torch: the trainer's twin of ``dwg.runtime.splat``.

Same conventions and constants as ``dwg.runtime.splat`` (those of the Inria 3DGS rasteriser that the
paper's authors trained with): pixel centres (j + 0.5, i + 0.5), OpenCV ``viewmat`` world->camera, 0.3 blur, EWA Jacobian clamped
at 1.3 tan(fov/2), radius ceil(3 sqrt(lambda_max)), near 0.2, alpha clamp 0.99, 1/255 skip, stop
before T < 1e-4, colour max(0, 0.5 + SH) from the camera centre. Those constants live in the
numpy-only ``dwg.runtime.splat._conventions`` and are imported here, so the twins cannot drift
apart (and importing the trainer does not load numba).

Algorithm (three stages, mirrored by the runtime):

1. ``project``: EWA projection, differentiable. It runs in float64 whatever the input dtype,
   because the binning decisions it feeds (integer radii, tile ranges, the depth order) are
   discontinuous: computing them exactly like the numpy twin keeps the two images equal.
2. ``bin_tiles``: one stable depth sort per frame, then (tile, splat) pairs sorted by tile, so each
   16x16 tile holds its splats front to back. Not differentiable (integers).
3. ``composite``: tiles grouped by list length into chunks of at most ``chunk_elems`` pixel x splat
   entries, padded, evaluated densely (cumprod transmittance) in the input dtype. With grad
   enabled each chunk runs under ``torch.utils.checkpoint``, so the backward pass recomputes it
   and memory stays bounded by one chunk's intermediates instead of growing with the scene.

``backend="gsplat"`` hands the call to gsplat's CUDA ``rasterization`` (see ``_rasterize_gsplat``
for where its constants differ); ``"auto"`` picks gsplat for CUDA tensors when it is installed.
"""
from __future__ import annotations

import importlib.util

import torch
from torch.utils.checkpoint import checkpoint

from dwg.runtime.splat._checks import SplatInputError
from dwg.runtime.splat._conventions import ALPHA_MAX, ALPHA_MIN, BLUR, FOV_CLAMP, NEAR, T_MIN, TILE, eval_sh

__all__ = ["rasterize", "project", "bin_tiles", "composite", "RasterizeError"]


class RasterizeError(SplatInputError):
    """A rasterisation argument is malformed (the message names the argument and the fix)."""


def _finite(name: str, x: torch.Tensor) -> None:
    if not bool(torch.isfinite(x).all()):
        raise RasterizeError(f"rasterize: {name} contains NaN or inf; remove or fix those Gaussians")


def _check(means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree):
    if not isinstance(means, torch.Tensor):
        raise RasterizeError(f"rasterize: means must be a torch.Tensor, got {type(means).__name__}")
    n = means.shape[0] if means.dim() == 2 else -1
    shapes = {"means": (means, (n, 3)), "quats": (quats, (n, 4)), "scales": (scales, (n, 3)),
              "opacities": (opacities, (n,))}
    for name, (x, shape) in shapes.items():
        if not isinstance(x, torch.Tensor) or tuple(x.shape) != shape or n < 0:
            got = tuple(x.shape) if hasattr(x, "shape") else type(x).__name__
            raise RasterizeError(f"rasterize: {name} must be a tensor of shape {shape} (N from means), got {got}")
        _finite(name, x)
    if not isinstance(colors, torch.Tensor) or colors.dim() not in (2, 3) or colors.shape[0] != n \
            or colors.shape[-1] != 3:
        got = tuple(colors.shape) if hasattr(colors, "shape") else type(colors).__name__
        raise RasterizeError(f"rasterize: colors must be ({n}, 3) RGB or ({n}, K, 3) SH, got {got}")
    _finite("colors", colors)
    if colors.dim() == 3:
        k = colors.shape[1]
        if sh_degree is None:
            sh_degree = int(round(k ** 0.5)) - 1
            if (sh_degree + 1) ** 2 != k:
                raise RasterizeError(f"rasterize: colors has K={k} SH coefficients, not a square; pass sh_degree")
        sh_degree = int(sh_degree)
        if not 0 <= sh_degree <= 3 or (sh_degree + 1) ** 2 > k:
            raise RasterizeError(f"rasterize: sh_degree={sh_degree} needs 0..3 and (d+1)^2 <= K={k}")
    elif sh_degree is not None:
        raise RasterizeError("rasterize: sh_degree given but colors is (N, 3) RGB; pass (N, K, 3) SH")
    viewmat = torch.as_tensor(viewmat, dtype=torch.float64, device=means.device)
    K = torch.as_tensor(K, dtype=torch.float64, device=means.device)
    if viewmat.shape != (4, 4):
        raise RasterizeError(f"rasterize: viewmat must be (4, 4) world->camera, got {tuple(viewmat.shape)}")
    if K.shape != (3, 3):
        raise RasterizeError(f"rasterize: K must be (3, 3), got {tuple(K.shape)}")
    _finite("viewmat", viewmat)
    _finite("K", K)
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise RasterizeError(f"rasterize: K focal lengths must be positive, got {K[0, 0].item()}, {K[1, 1].item()}")
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise RasterizeError(f"rasterize: width/height must be positive, got {width}x{height}")
    if background is None:
        background = torch.zeros(3, dtype=means.dtype, device=means.device)
    else:
        background = torch.as_tensor(background, dtype=means.dtype, device=means.device)
        if background.shape != (3,):
            raise RasterizeError(f"rasterize: background must be (3,), got {tuple(background.shape)}")
        _finite("background", background)
    return viewmat, K, width, height, background, sh_degree


def _quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """(N, 4) wxyz, any norm -> (N, 3, 3); a zero quaternion gives the identity (as the twin)."""
    q = quats / quats.norm(dim=1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=1).reshape(-1, 3, 3)


def _tile_rects(means2d: torch.Tensor, radii: torch.Tensor, width: int, height: int):
    """Tile ranges [x0, x1) x [y0, y1) per splat, Inria's getRect (its pixel grid is ours - 0.5)."""
    gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    r = radii.to(means2d.dtype)
    px, py = means2d[:, 0] - 0.5, means2d[:, 1] - 0.5
    x0 = torch.floor((px - r) / TILE).clamp(0, gx).long()
    x1 = torch.floor((px + r + TILE - 1) / TILE).clamp(0, gx).long()
    y0 = torch.floor((py - r) / TILE).clamp(0, gy).long()
    y1 = torch.floor((py + r + TILE - 1) / TILE).clamp(0, gy).long()
    return x0, x1, y0, y1


def project(means, quats, scales, colors, viewmat, K, width, height, sh_degree=None):
    """EWA projection (float64, differentiable).

    Returns means2d (N, 2), conics (N, 3) inverse 2D covariance (a, b, c), depths (N,) camera z,
    radii (N,) int32 (0 = culled: behind the near plane, singular, or off screen), rgb (N, 3).
    """
    f64 = torch.float64
    m, q, s = means.to(f64), quats.to(f64), scales.to(f64)
    R, t = viewmat[:3, :3], viewmat[:3, 3]
    p = m @ R.T + t
    z = p[:, 2]
    in_front = z > NEAR
    zs = torch.where(in_front, z, torch.ones_like(z))
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = fx * p[:, 0] / zs + cx
    v = fy * p[:, 1] / zs + cy
    limx, limy = FOV_CLAMP * width / (2 * fx), FOV_CLAMP * height / (2 * fy)
    tx = torch.clamp(p[:, 0] / zs, -limx, limx)
    ty = torch.clamp(p[:, 1] / zs, -limy, limy)
    # Rows of J W with J = [[fx/z, 0, -fx tx/z], [0, fy/z, -fy ty/z]] (tx = clamped x/z).
    j0 = (fx / zs)[:, None] * (R[0][None] - tx[:, None] * R[2][None])
    j1 = (fy / zs)[:, None] * (R[1][None] - ty[:, None] * R[2][None])
    M = _quat_to_rotmat(q) * s[:, None, :]  # R S, covariance M M^T
    a0 = torch.einsum("ni,nij->nj", j0, M)
    a1 = torch.einsum("ni,nij->nj", j1, M)
    cxx = (a0 * a0).sum(1) + BLUR
    cxy = (a0 * a1).sum(1)
    cyy = (a1 * a1).sum(1) + BLUR
    det = cxx * cyy - cxy * cxy
    ok = in_front & (det > 0)
    dets = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([cyy / dets, -cxy / dets, cxx / dets], dim=1)
    means2d = torch.stack([u, v], dim=1)
    with torch.no_grad():
        mid = 0.5 * (cxx + cyy)
        lam = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
        radii = torch.where(ok, torch.ceil(3.0 * torch.sqrt(lam)), torch.zeros_like(lam)).to(torch.int32)
        x0, x1, y0, y1 = _tile_rects(means2d, radii, width, height)
        radii = torch.where((x1 > x0) & (y1 > y0), radii, torch.zeros_like(radii))
    if colors.dim() == 3:
        centre = -R.T @ t
        d = m - centre
        d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
        rgb = torch.clamp_min(eval_sh(colors.to(f64), d, sh_degree) + 0.5, 0.0)
    else:
        rgb = colors.to(f64)
    return means2d, conics, z, radii, rgb


@torch.no_grad()
def bin_tiles(means2d, depths, radii, width, height, live=None):
    """(tile_ids (P,), splat_ids (P,)) pairs sorted by tile, each tile's splats front to back.

    ``live`` (N,) bool optionally drops more splats (e.g. opacity under 1/255).
    """
    vis = radii > 0
    if live is not None:
        vis = vis & live
    idx = torch.nonzero(vis).squeeze(1)
    idx = idx[torch.sort(depths[idx], stable=True).indices]
    x0, x1, y0, y1 = _tile_rects(means2d[idx], radii[idx], width, height)
    gx = (width + TILE - 1) // TILE
    wx = x1 - x0
    counts = wx * (y1 - y0)
    owner = torch.repeat_interleave(torch.arange(idx.numel(), device=idx.device), counts)
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(owner.numel(), device=idx.device) - start[owner]
    wxo = wx[owner]
    tiles = (y0[owner] + local // wxo) * gx + x0[owner] + local % wxo
    order = torch.sort(tiles, stable=True).indices  # stable: keeps the depth order within a tile
    return tiles[order], idx[owner[order]]


def _composite_chunk(mean2d, conic, opac, feat, pix, sel):
    """Front-to-back compositing of one padded chunk.

    mean2d (M, 2), conic (M, 3), opac (M,), feat (M, C) (rgb and depth) with a null splat in the
    last row; pix (B, P, 2) pixel centres; sel (B, L) rows into those (padding = the null row).
    Returns (B, P, C + 1): accumulated features and the final transmittance.
    """
    mu = mean2d[sel]  # (B, L, 2)
    co = conic[sel]
    dx = mu[:, None, :, 0] - pix[:, :, None, 0]  # (B, P, L)
    dy = mu[:, None, :, 1] - pix[:, :, None, 1]
    a, b, c = co[:, None, :, 0], co[:, None, :, 1], co[:, None, :, 2]
    power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
    alpha = torch.clamp(opac[sel][:, None, :] * torch.exp(power), max=ALPHA_MAX)
    alpha = torch.where((power > 0) | (alpha < ALPHA_MIN), torch.zeros_like(alpha), alpha)
    t_after = torch.cumprod(1 - alpha, dim=-1)
    # T never increases, so "stop before the splat taking T below 1e-4" keeps a prefix.
    keep = t_after >= T_MIN
    t_before = torch.cat([torch.ones_like(t_after[..., :1]), t_after[..., :-1]], dim=-1)
    w = torch.where(keep, alpha * t_before, torch.zeros_like(alpha))
    t_final = torch.where(keep, t_after, torch.ones_like(t_after)).amin(-1)
    acc = torch.einsum("bpl,blc->bpc", w, feat[sel])
    return torch.cat([acc, t_final[..., None]], dim=-1)


def composite(means2d, conics, opacities, rgb, depths, tile_ids, splat_ids, width, height,
              background, chunk_elems: int = 1 << 22):
    """Per-tile front-to-back compositing in the dtype of ``opacities``.

    Returns rgb (H, W, 3), alpha (H, W), depth (H, W). ``chunk_elems`` bounds the pixel x splat
    entries evaluated at once (and, through checkpointing, what the backward pass holds).
    """
    dtype, dev = opacities.dtype, opacities.device
    gx, gy = (width + TILE - 1) // TILE, (height + TILE - 1) // TILE
    n_tiles, npx = gx * gy, TILE * TILE
    null = torch.zeros(1, dtype=dtype, device=dev)
    mean2d = torch.cat([means2d.to(dtype), null.expand(1, 2)])
    conic = torch.cat([conics.to(dtype), null.expand(1, 3)])
    opac = torch.cat([opacities, null])  # opacity 0: the padding row is always skipped
    feat = torch.cat([torch.cat([rgb.to(dtype), depths.to(dtype)[:, None]], 1), null.expand(1, 4)])
    pad = mean2d.shape[0] - 1

    iy, ix = torch.meshgrid(torch.arange(TILE, device=dev), torch.arange(TILE, device=dev), indexing="ij")
    local = torch.stack([ix.reshape(-1), iy.reshape(-1)], 1).to(dtype) + 0.5  # (256, 2) in-tile centres
    # Empty tiles: nothing accumulated, T = 1.
    out = torch.zeros(n_tiles * npx, 5, dtype=dtype, device=dev)
    out[:, 4] = 1

    counts = torch.bincount(tile_ids, minlength=n_tiles)
    starts = torch.cumsum(counts, 0) - counts
    tiles = torch.nonzero(counts).squeeze(1)
    tiles = tiles[torch.sort(counts[tiles], stable=True).indices]  # similar lengths pad little
    counts_l = counts[tiles].tolist()
    need_grad = torch.is_grad_enabled() and any(
        x.requires_grad for x in (means2d, conics, opacities, rgb, depths))
    pieces, rows = [], []
    k = 0
    while k < len(counts_l):
        # Grow the chunk while the padded size fits; a tile too long on its own is cut by pixels.
        b = 1
        while k + b < len(counts_l) and (b + 1) * npx * counts_l[k + b] <= chunk_elems:
            b += 1
        tb = tiles[k:k + b]
        L = counts_l[k + b - 1]
        ar = torch.arange(L, device=dev)
        sel = torch.where(ar[None] < counts[tb][:, None], starts[tb][:, None] + ar[None],
                          torch.full((1, 1), -1, device=dev))
        sel = torch.where(sel >= 0, splat_ids[sel.clamp_min(0)], torch.full_like(sel, pad))
        origin = torch.stack([(tb % gx) * TILE, (tb // gx) * TILE], 1).to(dtype)
        pix_all = origin[:, None, :] + local[None]  # (B, 256, 2)
        step = max(1, min(npx, chunk_elems // max(1, b * L)))
        for p0 in range(0, npx, step):
            pix = pix_all[:, p0:p0 + step]
            args = (mean2d, conic, opac, feat, pix, sel)
            res = checkpoint(_composite_chunk, *args, use_reentrant=False) if need_grad \
                else _composite_chunk(*args)
            pieces.append(res.reshape(-1, 5))
            rows.append((tb[:, None] * npx + p0 + torch.arange(pix.shape[1], device=dev)[None]).reshape(-1))
        k += b
    if pieces:
        out = out.index_copy(0, torch.cat(rows), torch.cat(pieces))
    img = out.reshape(gy, gx, TILE, TILE, 5).permute(0, 2, 1, 3, 4).reshape(gy * TILE, gx * TILE, 5)
    img = img[:height, :width]
    t_final = img[..., 4]
    rgb_img = img[..., :3] + t_final[..., None] * background.to(dtype)
    return rgb_img, 1 - t_final, img[..., 3]


def _gsplat_available() -> bool:
    return importlib.util.find_spec("gsplat") is not None


def _rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height,
                      background, sh_degree):
    """Dispatch to gsplat's CUDA ``rasterization``.

    Where gsplat differs from the Inria constants used by the torch path (so images differ by a
    little, mostly at silhouettes and in nearly saturated pixels):
    - alpha clamp 0.999 instead of 0.99;
    - the screen radius / tile extent depends on opacity (the alpha >= 1/255 ellipse, at most
      3 sigma) rather than a fixed ceil(3 sqrt(lambda_max)), and its Jacobian clamp uses the
      principal point; its default near plane is 0.01 (we pass near_plane=0.2 to match).
    """
    from gsplat import rasterization  # noqa: PLC0415 (optional dependency)

    renders, alphas, meta = rasterization(
        means, quats, scales, opacities, colors, viewmat.to(means.dtype)[None], K.to(means.dtype)[None],
        width, height, near_plane=NEAR, eps2d=BLUR, sh_degree=sh_degree, render_mode="RGB+D",
        rasterize_mode="classic")
    alpha = alphas[0, ..., 0]
    rgb = renders[0, ..., :3] + (1 - alpha)[..., None] * background
    radii = meta["radii"][0]
    if radii.dim() == 2:  # newer gsplat: per-axis radii
        radii = radii.max(-1).values
    return {"rgb": rgb, "alpha": alpha, "depth": renders[0, ..., 3], "radii": radii.to(torch.int32)}


def rasterize(means, quats, scales, opacities, colors, viewmat, K, width, height,
              background=None, sh_degree=None, backend: str = "auto", chunk_elems: int = 1 << 22):
    """Render 3D Gaussians differentiably (conventions in the module docstring).

    means (N, 3), quats (N, 4) wxyz (any norm), scales (N, 3) linear, opacities (N,) in [0, 1],
    colors (N, 3) RGB or (N, K, 3) SH coefficients (degree ``sh_degree``, default from K),
    viewmat (4, 4) world->camera OpenCV, K (3, 3), background (3,) (default black).
    backend: "torch", "gsplat" (CUDA + gsplat) or "auto" (gsplat when usable, else torch).
    Returns dict(rgb (H, W, 3), alpha (H, W), depth (H, W) alpha-weighted camera z, radii (N,) int32).
    Differentiable w.r.t. means, quats, scales, opacities and colors.
    """
    viewmat, K, width, height, background, sh_degree = _check(
        means, quats, scales, opacities, colors, viewmat, K, width, height, background, sh_degree)
    if backend not in ("auto", "torch", "gsplat"):
        raise RasterizeError(f"rasterize: backend must be 'auto', 'torch' or 'gsplat', got {backend!r}")
    if backend == "gsplat":
        if not _gsplat_available():
            raise RasterizeError("rasterize: backend='gsplat' but the gsplat package is not installed; "
                                 "pip install gsplat (needs CUDA) or use backend='torch'")
        if means.device.type != "cuda":
            raise RasterizeError("rasterize: backend='gsplat' needs CUDA tensors; move them with .cuda() "
                                 "or use backend='torch'")
    if backend == "gsplat" or (backend == "auto" and means.device.type == "cuda" and _gsplat_available()):
        return _rasterize_gsplat(means, quats, scales, opacities, colors, viewmat, K, width, height,
                                 background, sh_degree)
    means2d, conics, depths, radii, rgb = project(means, quats, scales, colors, viewmat, K, width, height,
                                                  sh_degree)
    # A splat whose peak alpha (its opacity) is under 1/255 is skipped everywhere: don't bin it.
    live = opacities.detach() >= ALPHA_MIN
    tile_ids, splat_ids = bin_tiles(means2d.detach(), depths.detach(), radii, width, height, live)
    img, alpha, depth = composite(means2d, conics, opacities, rgb, depths, tile_ids, splat_ids,
                                  width, height, background, chunk_elems)
    return {"rgb": img, "alpha": alpha, "depth": depth, "radii": radii}

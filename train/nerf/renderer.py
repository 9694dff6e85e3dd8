"""Occupancy grid, ray marching and volume rendering (Instant-NGP style, CPU and CUDA).

On CUDA marching and compositing are torch ops over a dense (rays, steps) layout; on CPU numba kernels
(``_cpu_kernels``) march each ray through occupied cells only and composite with an analytic backward.
Both give the same samples and values (tests compare them).

Conventions:
- Rays: origins (N, 3) and unit directions (N, 3) in world metres, so t and depth are distances.
- Marching: fixed step dt = 2 sqrt(3) bound / max_steps (the cube's diagonal in max_steps steps); a
  ray is sampled at t_k = t_enter + (k + o) dt inside its slab intersection with [-bound, bound]^3
  and beyond ``near``, with o = 0.5 (deterministic) or o ~ U[0, 1) per ray (jittered training rays).
  Samples in cells the occupancy grid marks empty are dropped before the field is evaluated.
- Volume rendering: tau_i = sigma_i dt, alpha_i = 1 - exp(-tau_i), T_i = exp(-sum_{j<i} tau_j),
  w_i = alpha_i T_i; colour = sum w_i c_i + (1 - opacity) background, opacity = sum w_i,
  depth = sum w_i t_i (expected distance, zero where the ray is empty: not normalised).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
import torch
from torch import nn

FieldFn = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


class OccupancyGrid(nn.Module):
    """Density cache on a res^3 lattice over [-bound, bound]^3 that marks cells worth sampling.

    Cell (i, j, k) along (x, y, z) has flat index (i * res + j) * res + k. All cells count as
    occupied until the first ``update``.
    """

    def __init__(self, resolution: int = 128, bound: float = 2.0):
        super().__init__()
        self.resolution = int(resolution)
        self.bound = float(bound)
        n = self.resolution**3
        self.register_buffer("density", torch.zeros(n))
        self.register_buffer("occupied", torch.ones(n, dtype=torch.bool))
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))

    def cell_index(self, points: torch.Tensor) -> torch.Tensor:
        """(M, 3) world points -> (M,) flat cell index (points outside clamp to the border cells)."""
        r = self.resolution
        ijk = torch.floor((points + self.bound) / (2.0 * self.bound) * r).long().clamp(0, r - 1)
        return (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]

    def lookup(self, points: torch.Tensor) -> torch.Tensor:
        return self.occupied[self.cell_index(points)]

    @torch.no_grad()
    def update(self, density_fn: Callable[[torch.Tensor], torch.Tensor], decay: float = 0.95,
               threshold: float = 10.0, generator: torch.Generator | None = None, chunk: int = 2**18,
               fraction: float = 1.0):
        """Refresh the cache with the density at one jittered point per chosen cell, then re-threshold.

        fraction = 1 visits every cell. fraction < 1 (Instant-NGP after its first 256 steps) visits
        fraction * res^3 cells drawn uniformly plus as many drawn from the occupied ones; the others keep
        their cached value. A visited cell's cache becomes max(cache * decay, fresh density). A cell is
        occupied when its cache exceeds min(mean cache, threshold), as in Instant-NGP: the mean keeps a
        freshly initialised (low-density) field from marking all empty.
        """
        r = self.resolution
        dev = self.density.device
        cell = 2.0 * self.bound / r
        if fraction >= 1.0:
            cells = torch.arange(r**3, device=dev)
        else:
            m = max(1, int(fraction * r**3))
            cells = torch.randint(0, r**3, (m,), generator=generator, device=dev)
            occ = torch.nonzero(self.occupied).squeeze(1)
            if occ.numel():
                cells = torch.cat([cells, occ[torch.randint(0, occ.numel(), (m,), generator=generator, device=dev)]])
            cells = torch.unique(cells)
        fresh = torch.empty(cells.numel(), device=dev)
        for start in range(0, cells.numel(), chunk):
            idx = cells[start:start + chunk]
            ijk = torch.stack([idx // (r * r), (idx // r) % r, idx % r], dim=-1).float()
            jit = torch.rand(ijk.shape, generator=generator, device=dev)
            pts = -self.bound + (ijk + jit) * cell
            fresh[start:start + idx.numel()] = density_fn(pts).float().reshape(-1)
        self.density[cells] = torch.maximum(self.density[cells] * decay, fresh)
        thresh = min(float(self.density.mean()), float(threshold))
        self.occupied.copy_(self.density > thresh)
        self.updates += 1

    def occupancy_fraction(self) -> float:
        return float(self.occupied.float().mean())


def ray_aabb(rays_o: torch.Tensor, rays_d: torch.Tensor, bound: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test against [-bound, bound]^3: (N,) entry and exit distances (exit < entry: a miss)."""
    safe_d = torch.where(rays_d.abs() < 1e-9, torch.full_like(rays_d, 1e-9), rays_d)
    inv = 1.0 / safe_d
    t0 = (-bound - rays_o) * inv
    t1 = (bound - rays_o) * inv
    t_near = torch.minimum(t0, t1).amax(dim=-1)
    t_far = torch.maximum(t0, t1).amin(dim=-1)
    return t_near, t_far


def march_rays(rays_o, rays_d, bound: float = 2.0, near: float = 0.1, max_steps: int = 1024,
               occupancy: OccupancyGrid | None = None, jitter: bool = False,
               generator: torch.Generator | None = None, dense: bool | None = None) -> dict:
    """Sample rays (N, 3)/(N, 3): returns ray (M,) ray index, step (M,) step index, t (M,), points (M, 3),
    dt (float) and num_steps (int, the width of the per-ray step axis). Samples are ordered by ray, then step.

    ``dense``: build the (N, S) step grid in torch and filter it (the CUDA path); default on CPU is the
    numba marcher, which yields the same samples without the grid.
    """
    n = rays_o.shape[0]
    dev = rays_o.device
    dt = 2.0 * math.sqrt(3.0) * bound / max_steps
    t_in, t_out = ray_aabb(rays_o, rays_d, bound)
    t_in = t_in.clamp_min(near)
    hit = t_out > t_in
    span = torch.where(hit, t_out - t_in, torch.zeros_like(t_in))
    num_steps = int(min(max_steps, math.ceil(float(span.max()) / dt) + 1)) if n else 0
    num_steps = max(num_steps, 1)
    if jitter:
        offset = torch.rand(n, generator=generator, device=dev)
    else:
        offset = torch.full((n,), 0.5, device=dev)
    if dense is None:
        dense = dev.type != "cpu"
    if not dense and n:
        return _march_cpu(rays_o, rays_d, t_in, t_out, offset, dt, num_steps, occupancy, bound)
    k = torch.arange(num_steps, device=dev, dtype=rays_o.dtype)
    t = t_in[:, None] + (k[None, :] + offset[:, None]) * dt  # (N, S)
    valid = hit[:, None] & (t < t_out[:, None])
    ray, step = torch.nonzero(valid, as_tuple=True)
    t = t[ray, step]
    points = rays_o[ray] + t[:, None] * rays_d[ray]
    if occupancy is not None and ray.numel():
        keep = occupancy.lookup(points)
        ray, step, t, points = ray[keep], step[keep], t[keep], points[keep]
    return {"ray": ray, "step": step, "t": t, "points": points, "dt": dt, "num_steps": num_steps}


def _march_cpu(rays_o, rays_d, t_in, t_out, offset, dt, num_steps, occupancy, bound) -> dict:
    """The same samples as the dense formulation, from a two-pass numba marcher: each ray steps through
    its span and keeps only steps in occupied cells, so nothing of size rays x steps is allocated."""
    from ._cpu_kernels import march_count, march_fill

    def np32(x):
        return np.ascontiguousarray(x.detach().float().numpy())

    o, d, ti, to, off = np32(rays_o), np32(rays_d), np32(t_in), np32(t_out), np32(offset)
    if occupancy is None:
        occ, res = np.ones(1, np.bool_), 1
    else:
        occ, res = occupancy.occupied.numpy(), occupancy.resolution
    counts = march_count(o, d, ti, to, off, dt, num_steps, occ, res, float(bound))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    m = int(counts.sum())
    ray, step = np.empty(m, np.int64), np.empty(m, np.int64)
    t, points = np.empty(m, np.float32), np.empty((m, 3), np.float32)
    march_fill(o, d, ti, to, off, dt, num_steps, occ, res, float(bound), starts, ray, step, t, points)
    return {"ray": torch.from_numpy(ray), "step": torch.from_numpy(step), "t": torch.from_numpy(t),
            "points": torch.from_numpy(points), "dt": dt, "num_steps": num_steps}


def composite(density, colour, samples: dict, num_rays: int, background=None, fused: bool | None = None) -> dict:
    """Volume-render marched samples: density (M,), colour (M, 3) -> rgb (N, 3), opacity (N,), depth (N,).

    ``background`` is (3,) or (N, 3) in [0, 1], or None for black. Samples must be ordered by ray, then
    step (as ``march_rays`` returns them). On CPU the default is a fused numba kernel with an analytic
    backward (``fused=False`` forces the torch formulation below, which autograd differentiates).
    """
    ray, step, t, dt = samples["ray"], samples["step"], samples["t"], samples["dt"]
    if fused is None:
        fused = density.device.type == "cpu"
    if fused:
        counts = torch.bincount(ray, minlength=num_rays)
        ends = torch.cumsum(counts, 0)
        w, opacity, depth, rgb = _CompositeCPU.apply(density.float(), colour.float(), t, ends - counts, ends, dt)
        if background is not None:
            bg = torch.as_tensor(background, device=rgb.device, dtype=rgb.dtype)
            rgb = rgb + (1.0 - opacity)[:, None] * bg.expand(num_rays, 3)
        return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": w}
    s = samples["num_steps"]
    tau = density * dt
    # Dense (N, S) layout so the exclusive cumulative sum runs per ray; empty slots hold zero optical depth.
    dense = torch.zeros(num_rays, s, device=tau.device, dtype=tau.dtype).index_put((ray, step), tau)
    excl = torch.cumsum(dense, dim=1) - dense
    trans = torch.exp(-excl[ray, step])
    w = (1.0 - torch.exp(-tau)) * trans  # (M,)
    opacity = torch.zeros(num_rays, device=tau.device, dtype=tau.dtype).index_add(0, ray, w)
    depth = torch.zeros(num_rays, device=tau.device, dtype=tau.dtype).index_add(0, ray, w * t)
    rgb = torch.zeros(num_rays, 3, device=tau.device, dtype=colour.dtype).index_add(0, ray, w[:, None] * colour)
    if background is not None:
        bg = torch.as_tensor(background, device=rgb.device, dtype=rgb.dtype)
        rgb = rgb + (1.0 - opacity)[:, None] * bg.expand(num_rays, 3)
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": w}


class _CompositeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigma, colour, t, starts, ends, dt):
        from ._cpu_kernels import composite_forward

        a = [np.ascontiguousarray(x.detach().numpy()) for x in (sigma, colour, t, starts, ends)]
        w, op, depth, rgb = composite_forward(*a, float(dt))
        ctx.arrays, ctx.dt, ctx.w = a, float(dt), w
        return tuple(torch.from_numpy(x) for x in (w, op, depth, rgb))

    @staticmethod
    def backward(ctx, g_w, g_op, g_depth, g_rgb):
        from ._cpu_kernels import composite_backward

        # The weights output is for inspection (its gradient is not propagated).
        n = ctx.arrays[3].shape[0]

        def arr(g, shape):
            return np.zeros(shape, np.float32) if g is None else np.ascontiguousarray(g.float().numpy())

        gs, gc = composite_backward(*ctx.arrays, ctx.dt, ctx.w, arr(g_op, n), arr(g_depth, n), arr(g_rgb, (n, 3)))
        return torch.from_numpy(gs), torch.from_numpy(gc), None, None, None, None


def render_rays(field_fn: FieldFn, rays_o, rays_d, bound: float = 2.0, near: float = 0.1,
                max_steps: int = 1024, occupancy: OccupancyGrid | None = None, jitter: bool = False,
                generator: torch.Generator | None = None, background=None,
                max_samples_per_chunk: int = 2**22) -> dict:
    """March and composite rays (N, 3)/(N, 3) through ``field_fn(points (M, 3)) -> (density (M,), colour (M, 3))``.

    Rays are processed in chunks so a chunk's dense (rays, steps) layout stays under
    ``max_samples_per_chunk`` entries. Returns rgb (N, 3), opacity (N,), depth (N,), samples (int).
    """
    n = rays_o.shape[0]
    chunk = max(1, max_samples_per_chunk // max_steps)
    outs = []
    total = 0
    for start in range(0, n, chunk):
        o, d = rays_o[start:start + chunk], rays_d[start:start + chunk]
        bg = background
        if bg is not None and torch.as_tensor(bg).dim() == 2:
            bg = bg[start:start + chunk]
        smp = march_rays(o, d, bound, near, max_steps, occupancy, jitter, generator)
        total += int(smp["ray"].numel())
        if smp["ray"].numel():
            dens, col = field_fn(smp["points"])
        else:
            dens = torch.zeros(0, device=o.device)
            col = torch.zeros(0, 3, device=o.device)
        outs.append(composite(dens, col, smp, o.shape[0], bg))
    if len(outs) == 1:
        out = {k: outs[0][k] for k in ("rgb", "opacity", "depth")}
    else:
        out = {k: torch.cat([x[k] for x in outs]) for k in ("rgb", "opacity", "depth")}
    out["samples"] = total
    return out


def camera_rays(camera, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """dwg.runtime.cameras.Camera -> float32 origins and unit directions, each (H * W, 3), row-major pixels."""
    o, d = camera.rays()
    o = torch.as_tensor(o.reshape(-1, 3), dtype=torch.float32, device=device)
    d = torch.as_tensor(d.reshape(-1, 3), dtype=torch.float32, device=device)
    return o, d


def render_camera(field_fn: FieldFn, camera, device=None, **kwargs) -> dict:
    """Render a whole image: rgb (H, W, 3), opacity (H, W), depth (H, W) (kwargs go to render_rays)."""
    o, d = camera_rays(camera, device)
    out = render_rays(field_fn, o, d, **kwargs)
    h, w = camera.height, camera.width
    return {"rgb": out["rgb"].reshape(h, w, 3), "opacity": out["opacity"].reshape(h, w),
            "depth": out["depth"].reshape(h, w), "samples": out["samples"]}

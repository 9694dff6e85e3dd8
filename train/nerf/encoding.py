"""Multiresolution hash grid encoding (Instant-NGP): a torch formulation vectorised over levels, and on CPU
fused numba kernels (``_cpu_kernels``) for points that need no gradient, which is what ray samples are.

Conventions (Instant-NGP's, as tiny-cuda-nn implements them):
- Input points live in the scene cube [-bound, bound]^3; they are mapped to u = (x + bound) / (2 bound)
  in [0, 1]^3 (points outside are clamped to the cube's faces).
- Level l has resolution R_l = ceil(base * s^l) with s = 2^(log2(finest / base) / (L - 1)); its
  lattice has R_l + 1 vertices per axis and a point sits at p = u * R_l in lattice units.
- A level whose lattice fits the table, (R_l + 1)^3 <= T, is indexed densely
  (i + j (R_l + 1) + k (R_l + 1)^2); otherwise it is hashed,
  (i * 1 xor j * 2654435761 xor k * 805459861) mod T. For a power-of-two T only the low bits of the
  products count, and they equal those of tiny-cuda-nn's uint32 wrap-around hash (and of an int32 one).
- Features are trilinearly interpolated from the 8 surrounding vertices and the levels concatenated,
  level 0 first: output (N, L * F).

The torch formulation uses only ops with ONNX equivalents at opset 18 (floor, mul, BitwiseXor, BitwiseAnd,
gather as GatherElements, Concat), so the module exports with torch.onnx.export(dynamo=True); export tracing
always takes it.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import torch
from torch import nn

from dwg.usd.errors import DwgError

HASH_PRIMES = (1, 2654435761, 805459861)


def level_resolutions(num_levels: int, base_resolution: int, finest_resolution: float) -> list[int]:
    """Per-level lattice resolution ceil(base * s^l), s the per-level growth factor."""
    if num_levels == 1:
        return [int(base_resolution)]
    s = 2.0 ** (math.log2(finest_resolution / base_resolution) / (num_levels - 1))
    # Rounding guard: base * s^l can land a hair above an integer through float error.
    return [int(math.ceil(base_resolution * s**l - 1e-9)) for l in range(num_levels)]


class HashGridEncoding(nn.Module):
    """Instant-NGP hash grid: points (N, 3) in [-bound, bound]^3 -> features (N, num_levels * features).

    All levels' tables are stored in one parameter ``embeddings`` (sum of table sizes, F); ``index_offsets[l]``
    is where level l's rows start. Level table size is min(T, (R_l + 1)^3).
    """

    def __init__(
        self,
        num_levels: int = 16,
        features_per_level: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        finest_resolution: float = 4096.0,
        bound: float = 2.0,
        init_scale: float = 1e-4,
    ):
        super().__init__()
        self.num_levels = int(num_levels)
        self.features_per_level = int(features_per_level)
        self.log2_table_size = int(log2_table_size)
        self.base_resolution = int(base_resolution)
        self.finest_resolution = float(finest_resolution)
        self.bound = float(bound)
        table = 2**self.log2_table_size
        res = level_resolutions(self.num_levels, self.base_resolution, self.finest_resolution)
        sizes = [min(table, (r + 1) ** 3) for r in res]
        hashed = [(r + 1) ** 3 > table for r in res]
        offsets = [0]
        for size in sizes[:-1]:
            offsets.append(offsets[-1] + size)
        self.register_buffer("resolutions", torch.tensor(res, dtype=torch.int64), persistent=False)
        self.register_buffer("hashed", torch.tensor(hashed, dtype=torch.bool), persistent=False)
        # Level runs of one kind, fixed here as plain ints so a trace computes each level's own index only:
        # levels are sorted by resolution, so the dense ones are a prefix.
        self.runs = _runs(hashed)
        # int32 index arithmetic where it is exact: every row index is below the total row count, and a hashed
        # level keeps only the low log2_table_size bits of its products, which a wrapping int32 product shares
        # with the int64 one (the primes above 2^31 become their two's-complement int32 values).
        wide = sum(sizes) >= 2**31 or self.log2_table_size > 31
        self.index_dtype = torch.int64 if wide else torch.int32
        primes = [p if wide else (p + 2**31) % 2**32 - 2**31 for p in HASH_PRIMES]
        mult = [primes if h else [1, r + 1, (r + 1) ** 2] for r, h in zip(res, hashed)]
        self.register_buffer("corner_mult", torch.tensor(mult, dtype=self.index_dtype).t().contiguous(),
                             persistent=False)
        self.register_buffer("index_offsets", torch.tensor(offsets, dtype=self.index_dtype), persistent=False)
        self.embeddings = nn.Parameter(
            torch.empty(sum(sizes), self.features_per_level).uniform_(-init_scale, init_scale))
        self.cpu_kernel = True  # False forces the torch formulation (tests compare the two)
        self._np = (np.asarray(res, np.int64), np.asarray(hashed, np.bool_), np.asarray(sizes, np.int64),
                    np.asarray(offsets, np.int64))

    @property
    def output_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, 3) world points -> (N, L * F) features, in the embeddings' dtype.

        On CPU, for float32 tables and points that need no gradient (ray samples), this runs the fused
        numba kernels of ``_cpu_kernels``; otherwise (CUDA, gradients w.r.t. x, export tracing) the
        torch formulation below. Both compute the same formula.
        """
        if self.cpu_kernel and _use_cpu_kernel(x, self.embeddings):
            return _HashGridCPU.apply(x, self.embeddings, self)
        return self.forward_torch(x)

    def forward_torch(self, x: torch.Tensor, planes=None) -> torch.Tensor:
        """The pure-torch formulation (any device, differentiable in x, exports to ONNX).

        Level-major: every per-point array is (L, N), one per axis, so each elementwise op (and each
        ONNX node it exports to) runs over contiguous rows, and the 8 corners are unrolled rather
        than broadcast into (N, L, 2, 2, 2) blocks: onnxruntime ran this 2x faster than the
        point-major layout (a trained avatar's field graph runs over every Gaussian at load).
        Each run of dense or hashed levels (split at construction, not at run time) computes only its
        own index, in int32 where exact, and no Where picks between the two. Each feature is gathered
        from its own plane of the table into (L, N) rows: a gather of single floats from a flat table
        is onnxruntime's GatherElements, 5x faster per lookup than its Gather of (rows, F) records
        (1.1M lookups in a 46 MB table, one thread: 11 vs 55 ms), and the weights multiply rows of
        their own shape. ``planes``: F tensors (rows,), default the columns of the embeddings; an
        exporter passes them as tensors of their own, so no slicing of the table is left for
        onnxruntime to fold when it opens the graph."""
        n = x.shape[0]
        planes = self.embeddings.t().unbind(0) if planes is None else tuple(planes)
        u = ((x.float() + self.bound) / (2.0 * self.bound)).clamp(0.0, 1.0).t()  # (3, N)
        parts = [self._interpolate(u, planes, start, stop, hashed) for start, stop, hashed in self.runs]
        out = parts[0] if len(parts) == 1 else torch.cat(parts, 1)  # (F, L, N)
        return out.permute(2, 1, 0).reshape(n, self.output_dim)

    def _interpolate(self, u: torch.Tensor, planes: tuple, start: int, stop: int, hashed: bool) -> torch.Tensor:
        """Features (F, stop - start, N) of levels start..stop-1, all dense or all hashed."""
        res = self.resolutions[start:stop].to(u.dtype)[:, None]  # (Lr, 1)
        mask = 2**self.log2_table_size - 1
        near, far, frac = [], [], []
        for axis, ua in enumerate(u.unbind(0)):  # per axis, so no (3, Lr, N) block is split into copies
            pos = ua * res  # (Lr, N)
            # Clamp the lower corner so u = 1 uses the last cell with weight 1 on its far vertices.
            base = torch.minimum(torch.floor(pos), res - 1.0)
            frac.append(pos - base)
            # The index terms of the near and far vertex: lo * m and lo * m + m, m the hash prime or the
            # dense stride 1, R+1, (R+1)^2.
            mult = self.corner_mult[axis, start:stop, None]  # (Lr, 1)
            lo = base.to(mult.dtype) * mult
            if axis == 0 and not hashed:  # a dense level's x term carries its row offset; a hashed one adds it last
                lo = lo + self.index_offsets[start:stop, None]
            hi = lo + mult
            if hashed:
                # A hashed level's table holds exactly T = 2^log2 rows, so "mod T" is a mask of the low bits,
                # and it can be taken per axis before the xor.
                lo, hi = torch.bitwise_and(lo, mask), torch.bitwise_and(hi, mask)
            near.append(lo)
            far.append(hi)
        # A dense index is below its table size by construction.
        combine = torch.bitwise_xor if hashed else torch.add
        (nx, ny, nz), (fx, fy, fz), (ux, uy, uz) = near, far, frac
        offsets = self.index_offsets[start:stop, None]
        out = [None] * self.features_per_level  # (Lr, N) per feature
        for cy, wy in ((ny, 1.0 - uy), (fy, uy)):
            for cz, wz in ((nz, 1.0 - uz), (fz, uz)):
                cyz, wyz = combine(cy, cz), wy * wz
                for cx, wx in ((nx, 1.0 - ux), (fx, ux)):
                    index = combine(cx, cyz)
                    if hashed:
                        index = index + offsets
                    weight = (wx * wyz).to(planes[0].dtype)
                    flat = index.reshape(-1).long()  # torch.gather takes int64 indices
                    for f, plane in enumerate(planes):
                        term = torch.gather(plane, 0, flat).reshape(index.shape) * weight
                        out[f] = term if out[f] is None else out[f] + term
        return torch.stack(out)


def _use_cpu_kernel(x: torch.Tensor, emb: torch.Tensor) -> bool:
    return (x.device.type == "cpu" and emb.dtype == torch.float32 and not x.requires_grad
            and not torch.compiler.is_compiling() and not torch.jit.is_tracing())


class _HashGridCPU(torch.autograd.Function):
    """Numba forward/backward of the encoding; the gradient flows to the tables only (x is data)."""

    @staticmethod
    def forward(ctx, x, emb, enc):
        from . import _cpu_kernels as k

        xs = np.ascontiguousarray(x.detach().float().numpy())
        out = k.hashgrid_forward(xs, emb.detach().numpy(), *enc._np, enc.bound)
        ctx.x, ctx.enc, ctx.rows = xs, enc, emb.shape[0]
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx, grad):
        from . import _cpu_kernels as k

        enc = ctx.enc
        g = k.hashgrid_backward(ctx.x, np.ascontiguousarray(grad.float().numpy()), ctx.rows, *enc._np, enc.bound)
        return None, torch.from_numpy(g), None


def _runs(flags: list[bool]) -> list[tuple[int, int, bool]]:
    """(start, stop, flag) of each run of equal consecutive flags."""
    runs, start = [], 0
    for flag, group in itertools.groupby(flags):
        stop = start + len(list(group))
        runs.append((start, stop, bool(flag)))
        start = stop
    return runs


class TcnnHashGridEncoding(nn.Module):
    """The same encoding through tiny-cuda-nn (CUDA only): same constructor, same input and output.

    tiny-cuda-nn places a level's lattice with a half-cell offset and its own resolution rule, so a
    checkpoint is not interchangeable with the torch backend; the maths and the sizes are the same.
    """

    def __init__(self, num_levels=16, features_per_level=2, log2_table_size=19, base_resolution=16,
                 finest_resolution=4096.0, bound=2.0, init_scale=1e-4):
        super().__init__()
        import tinycudann as tcnn  # noqa: PLC0415 (optional dependency)

        self.num_levels = int(num_levels)
        self.features_per_level = int(features_per_level)
        self.bound = float(bound)
        s = 2.0 ** (math.log2(finest_resolution / base_resolution) / max(num_levels - 1, 1))
        self.encoding = tcnn.Encoding(3, {
            "otype": "HashGrid", "n_levels": num_levels, "n_features_per_level": features_per_level,
            "log2_hashmap_size": log2_table_size, "base_resolution": base_resolution,
            "per_level_scale": s,
        }, dtype=torch.float32)

    @property
    def output_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        u = ((x.float() + self.bound) / (2.0 * self.bound)).clamp(0.0, 1.0)
        return self.encoding(u).float()


def make_hash_grid(backend: str = "torch", **kwargs) -> nn.Module:
    """backend: "torch" (default, everywhere), "tcnn" (tiny-cuda-nn, CUDA) or "auto" (tcnn when importable
    and CUDA is available, else torch)."""
    if backend not in ("torch", "tcnn", "auto"):
        raise DwgError(f"grid backend {backend!r}: use 'torch', 'tcnn' or 'auto'")
    if backend in ("tcnn", "auto") and torch.cuda.is_available():
        try:
            return TcnnHashGridEncoding(**kwargs)
        except ImportError as exc:
            if backend == "tcnn":
                raise DwgError("grid backend 'tcnn': tinycudann is not installed; install tiny-cuda-nn's "
                                 "torch bindings or set nerf.grid_backend=torch") from exc
    elif backend == "tcnn":
        raise DwgError("grid backend 'tcnn' needs CUDA; set nerf.grid_backend=torch")
    return HashGridEncoding(**kwargs)

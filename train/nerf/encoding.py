"""Multiresolution hash grid encoding (Instant-NGP): a torch formulation vectorised over levels, and on CPU
fused numba kernels (``_cpu_kernels``) for points that need no gradient, which is what ray samples are.

Conventions (Instant-NGP's, as tiny-cuda-nn implements them):
- Input points live in the scene cube [-bound, bound]^3; they are mapped to u = (x + bound) / (2 bound)
  in [0, 1]^3 (points outside are clamped to the cube's faces).
- Level l has resolution R_l = ceil(base * s^l) with s = 2^(log2(finest / base) / (L - 1)); its
  lattice has R_l + 1 vertices per axis and a point sits at p = u * R_l in lattice units.
- A level whose lattice fits the table, (R_l + 1)^3 <= T, is indexed densely
  (i + j (R_l + 1) + k (R_l + 1)^2); otherwise it is hashed,
  (i * 1 xor j * 2654435761 xor k * 805459861) mod T. The products are exact in int64, and for a
  power-of-two T the low bits equal those of tiny-cuda-nn's uint32 wrap-around hash.
- Features are trilinearly interpolated from the 8 surrounding vertices and the levels concatenated,
  level 0 first: output (N, L * F).

The torch formulation uses only ops with ONNX equivalents at opset 18 (floor, mul, BitwiseXor, BitwiseAnd,
Where, Gather), so the module exports with torch.onnx.export(dynamo=True); export tracing always takes it.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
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

    All levels' tables are stored in one parameter ``embeddings`` (sum of table sizes, F); ``offsets[l]``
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
        self.register_buffer("table_sizes", torch.tensor(sizes, dtype=torch.int64), persistent=False)
        self.register_buffer("hashed", torch.tensor(hashed, dtype=torch.bool), persistent=False)
        self.register_buffer("offsets", torch.tensor(offsets, dtype=torch.int64), persistent=False)
        self.register_buffer("primes", torch.tensor(HASH_PRIMES, dtype=torch.int64), persistent=False)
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

    def forward_torch(self, x: torch.Tensor) -> torch.Tensor:
        """The pure-torch formulation (any device, differentiable in x, exports to ONNX).

        Level-major: every per-point array is (L, N) or (L, 3, N), so each elementwise op (and each
        ONNX node it exports to) runs over contiguous rows, and the 8 corners are unrolled rather
        than broadcast into (N, L, 2, 2, 2) blocks: onnxruntime ran this 2x faster than the
        point-major layout (a trained avatar's field graph runs over every Gaussian at load)."""
        n = x.shape[0]
        u = ((x.float() + self.bound) / (2.0 * self.bound)).clamp(0.0, 1.0).t()  # (3, N)
        res = self.resolutions.to(u.dtype)[:, None, None]  # (L, 1, 1)
        pos = u[None] * res  # (L, 3, N)
        # Clamp the lower corner so u = 1 uses the last cell with weight 1 on its far vertices.
        base = torch.minimum(torch.floor(pos), res - 1.0)
        frac = pos - base
        lo = base.to(torch.int64)
        # Per level and axis the index multiplier: the hash primes, or the dense strides 1, R+1, (R+1)^2.
        stride = self.resolutions + 1
        dense_mult = torch.stack([torch.ones_like(stride), stride, stride * stride], dim=-1)  # (L, 3)
        mult = torch.where(self.hashed[:, None], self.primes[None, :], dense_mult)[:, :, None]
        near, far = (lo * mult).unbind(1), ((lo + 1) * mult).unbind(1)  # per axis (L, N)
        f = frac.unbind(1)
        hashed = self.hashed[:, None]
        # Hashed levels' tables hold exactly T = 2^log2 rows, so "mod T" is a mask of the low bits; a dense
        # index is below its table size by construction.
        mask = 2**self.log2_table_size - 1
        offsets = self.offsets[:, None]
        out = None
        for cx, wx in ((near[0], 1.0 - f[0]), (far[0], f[0])):
            for cy, wy in ((near[1], 1.0 - f[1]), (far[1], f[1])):
                wxy = wx * wy
                for cz, wz in ((near[2], 1.0 - f[2]), (far[2], f[2])):
                    index = torch.where(hashed, torch.bitwise_and(torch.bitwise_xor(torch.bitwise_xor(cx, cy), cz), mask),
                                        cx + cy + cz) + offsets  # (L, N)
                    term = F.embedding(index, self.embeddings) * (wxy * wz)[..., None].to(self.embeddings.dtype)
                    out = term if out is None else out + term  # (L, N, F)
        return out.transpose(0, 1).reshape(n, self.output_dim)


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

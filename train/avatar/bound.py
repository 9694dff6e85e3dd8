"""Mesh-bound Gaussians (paper 3.3, after SuGaR and GaMeS; layout from the authors' code).

Six Gaussians per part triangle, at barycentrics (2/3, 1/6, 1/6) x 3 permutations and
(1/6, 5/12, 5/12) x 3. Barycentrics are learnable: stored as logits and mapped through a softmax, so
every Gaussian stays inside its triangle whatever the optimiser does. Each Gaussian is flat (scale 0
along the triangle normal), turns with its triangle's frame (``posing.triangle_gaussians``), and
has an in-plane scale of (triangle extent / 6) x a learnable factor in [0.5, 2] per axis
(extent = longest edge of the canonical triangle, factor = 0.5 + 1.5 sigmoid(logit), starting at 1).

The part vertices come from the body model (shape, expression, pose correctives, LBS): this module
only places Gaussians on whatever vertices it is given. Shapes: T triangles, M = 6 T Gaussians,
F frames, Vp part vertices.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .posing import triangle_gaussians

BOUND_BARYCENTRICS = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3],
                               [1 / 6, 5 / 12, 5 / 12], [5 / 12, 1 / 6, 5 / 12], [5 / 12, 5 / 12, 1 / 6]])
PER_TRIANGLE = len(BOUND_BARYCENTRICS)
MIN_FACTOR, MAX_FACTOR = 0.5, 2.0


class BoundGaussians(nn.Module):
    """Gaussians on the triangles ``triangles`` (T, 3) of a part vertex array (ids into its Vp vertices)."""

    def __init__(self, triangles):
        super().__init__()
        tri = torch.as_tensor(np.asarray(triangles, np.int64))
        T = tri.shape[0]
        self.register_buffer("triangles", tri)
        self.register_buffer("triangle_index", torch.arange(T).repeat_interleave(PER_TRIANGLE))
        bary = torch.as_tensor(np.tile(BOUND_BARYCENTRICS, (T, 1)), dtype=torch.float32)
        self.barycentric_logits = nn.Parameter(bary.log())
        # sigmoid(x) = 1/3 gives the factor 1.
        self.scale_logits = nn.Parameter(torch.full((T * PER_TRIANGLE, 2), math.log(0.5)))
        self.register_buffer("local_rotations", torch.tensor([[1.0, 0.0, 0.0, 0.0]]).repeat(T * PER_TRIANGLE, 1))

    @property
    def num_gaussians(self) -> int:
        return int(self.triangle_index.shape[0])

    def barycentrics(self) -> torch.Tensor:
        return torch.softmax(self.barycentric_logits, -1)

    def scale_factors(self) -> torch.Tensor:
        return MIN_FACTOR + (MAX_FACTOR - MIN_FACTOR) * torch.sigmoid(self.scale_logits)

    def canonical_positions(self, verts: torch.Tensor) -> torch.Tensor:
        """(Vp, 3) canonical part vertices -> (M, 3) Gaussian positions (where the field is queried)."""
        c = verts[self.triangles[self.triangle_index]]  # (M, 3, 3)
        return (self.barycentrics()[..., None] * c).sum(1)

    def scales(self, verts: torch.Tensor) -> torch.Tensor:
        """(Vp, 3) canonical part vertices -> (M, 3) linear scales (in-plane, in-plane, 0)."""
        c = verts[self.triangles]
        extent = (c - c.roll(1, dims=1)).norm(dim=-1).max(1).values / 6.0  # (T,)
        inplane = extent[self.triangle_index, None] * self.scale_factors()
        return torch.cat([inplane, torch.zeros_like(inplane[:, :1])], 1)

    def forward(self, verts: torch.Tensor, transl: torch.Tensor):
        """Posed part vertices (F, Vp, 3), transl (F, 1, 3) -> positions (F, M, 3), rotations (F, M, 4)."""
        return triangle_gaussians(verts.to(torch.float64), self.triangles, self.triangle_index, self.barycentrics(),
                                  self.local_rotations, transl)

"""The canonical NeRF field: hash grid -> MLP -> raw density and raw albedo (Instant-NGP, at the authors' settings).

``NGPField`` is the separable colour head: position (N, 3) -> raw outputs, with no custom autograd
Function in its forward, so Stage II can query it and the exporter can freeze it to ONNX.
Activations are applied by ``activate`` / ``NGPField.query``:
- density = trunc_exp(raw density): exp forward, gradient clamped (exp of raw clamped to [-15, 15]);
- albedo = sigmoid(raw colour).
"""
from __future__ import annotations

import torch
from torch import nn

from .encoding import make_hash_grid


class _TruncExp(torch.autograd.Function):
    """exp(x) forward; backward grad * exp(clamp(x, -15, 15)) so huge raw densities cannot blow up Adam."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(-15.0, 15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


def activate(raw_density: torch.Tensor, raw_colour: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(N,), (N, 3) raw outputs -> density (N,) >= 0 and albedo (N, 3) in (0, 1)."""
    return trunc_exp(raw_density.float()), torch.sigmoid(raw_colour.float())


class NGPField(nn.Module):
    """Hash grid (L * F features) -> MLP (hidden x layers, ReLU) -> 4 raw outputs (density, rgb).

    forward(x (N, 3)) -> (raw_density (N,), raw_colour (N, 3)); points are world coordinates in the
    scene cube [-bound, bound]^3.
    """

    def __init__(self, num_levels=16, features_per_level=2, log2_table_size=19, base_resolution=16,
                 finest_resolution=4096.0, bound=2.0, init_scale=1e-4, hidden_dim=64, num_hidden_layers=2,
                 grid_backend="torch", density_bias_init=-2.0):
        super().__init__()
        self.bound = float(bound)
        self.encoding = make_hash_grid(
            grid_backend, num_levels=num_levels, features_per_level=features_per_level,
            log2_table_size=log2_table_size, base_resolution=base_resolution,
            finest_resolution=finest_resolution, bound=bound, init_scale=init_scale)
        layers: list[nn.Module] = []
        width = self.encoding.output_dim
        for _ in range(num_hidden_layers):
            layers += [nn.Linear(width, hidden_dim), nn.ReLU(inplace=True)]
            width = hidden_dim
        layers.append(nn.Linear(width, 4))
        # Start nearly empty (density ~ e^-2 per metre): with a zero bias the random field has density ~1
        # everywhere, every 4 m ray through the cube is ~98% opaque and the mask loss starts saturated.
        nn.init.constant_(layers[-1].bias[:1], density_bias_init)
        self.mlp = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.mlp(self.encoding(x))
        return h[:, 0], h[:, 1:4]

    def query(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Activated density (N,) and albedo (N, 3), as the renderer consumes them."""
        return activate(*self.forward(x))

    def param_groups(self, lr_grid: float, lr_mlp: float) -> list[dict]:
        """Adam groups: the tables at the grid rate, the MLP at its own (as in the authors' code)."""
        return [
            {"params": list(self.encoding.parameters()), "lr": lr_grid, "name": "grid"},
            {"params": list(self.mlp.parameters()), "lr": lr_mlp, "name": "mlp"},
        ]

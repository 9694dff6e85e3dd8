"""NRDeform: pose-dependent offsets of the free Gaussians (paper 3.3, "Non-rigid deformation").

Input: a hash-grid encoding (``dwg.train.nerf``'s, 16 levels x 2 features = 32 numbers) of the
canonical position, concatenated with the 63-number body pose (axis-angle); 4 hidden layers of
width 64 with leaky ReLU; three linear heads: position offset (x 0.01), linear-scale offset
(x 0.001) and a quaternion offset (added to the canonical wxyz quaternion, then normalised). The
offsets are applied in canonical space, before skinning.

The first layer is one linear map of [encoding, pose], i.e. W_e enc + W_p pose + b: ``static_features``
(per Gaussian, pose-free: computed once per avatar) plus ``pose_features`` (per frame) give the same
pre-activation as the concatenated layer, so the exporter can ship the two parts separately and
a player pays only for the pose part and the hidden layers per frame.

The heads start at zero, so Stage II starts from exactly the extracted avatar.
Shapes: N Gaussians, F frames, H hidden width.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dwg.train.nerf.encoding import make_hash_grid

POSE_DIM = 63


@dataclass
class NRDeformConfig:
    """NRDeform's encoding and MLP (defaults: the authors' network)."""

    num_levels: int = 16  # x features_per_level = the 32-number position encoding
    features_per_level: int = 2
    log2_table_size: int = 19
    base_resolution: int = 16
    finest_resolution: float = 2048.0
    bound: float = 1.0  # the encoded cube is centre +- bound (points outside are clamped)
    hidden_dim: int = 64
    num_hidden_layers: int = 4
    negative_slope: float = 0.01  # leaky ReLU
    position_scale: float = 0.01
    scale_scale: float = 0.001
    rotation_scale: float = 1.0
    grid_backend: str = "torch"  # torch | tcnn | auto


class NRDeform(nn.Module):
    """forward(positions (N, 3) canonical, body_pose (F, 63)) -> offsets of position (F, N, 3),
    linear scale (F, N, 3) and quaternion (F, N, 4)."""

    def __init__(self, cfg: NRDeformConfig | None = None, centre=(0.0, 0.0, 0.0)):
        super().__init__()
        self.cfg = cfg = cfg or NRDeformConfig()
        self.register_buffer("centre", torch.as_tensor(centre, dtype=torch.float32).reshape(3))
        self.encoding = make_hash_grid(cfg.grid_backend, num_levels=cfg.num_levels,
                                       features_per_level=cfg.features_per_level,
                                       log2_table_size=cfg.log2_table_size, base_resolution=cfg.base_resolution,
                                       finest_resolution=cfg.finest_resolution, bound=cfg.bound)
        enc = self.encoding.output_dim
        H = cfg.hidden_dim
        self.first = nn.Linear(enc + POSE_DIM, H)
        self.hidden = nn.ModuleList(nn.Linear(H, H) for _ in range(cfg.num_hidden_layers - 1))
        self.heads = nn.Linear(H, 10)  # position 3, scale 3, rotation 4
        nn.init.zeros_(self.heads.weight)
        nn.init.zeros_(self.heads.bias)

    @property
    def encoding_dim(self) -> int:
        return int(self.encoding.output_dim)

    def encode(self, positions: torch.Tensor) -> torch.Tensor:
        """(N, 3) canonical positions -> (N, 32) encoding."""
        return self.encoding(positions - self.centre).float()

    def static_features(self, positions: torch.Tensor) -> torch.Tensor:
        """(N, 3) -> (N, H): the encoding's share of the first layer, bias included."""
        w = self.first.weight[:, :self.encoding_dim]
        return F.linear(self.encode(positions), w, self.first.bias)

    def pose_features(self, body_pose: torch.Tensor) -> torch.Tensor:
        """(F, 63) -> (F, H): the pose's share of the first layer."""
        return F.linear(body_pose, self.first.weight[:, self.encoding_dim:])

    def from_features(self, static: torch.Tensor, pose: torch.Tensor):
        """First-layer parts (N, H) and (F, H) -> the three offsets (see the class docstring)."""
        h = F.leaky_relu(static[None] + pose[:, None], self.cfg.negative_slope)
        for layer in self.hidden:
            h = F.leaky_relu(layer(h), self.cfg.negative_slope)
        out = self.heads(h)
        c = self.cfg
        return out[..., :3] * c.position_scale, out[..., 3:6] * c.scale_scale, out[..., 6:] * c.rotation_scale

    def forward(self, positions: torch.Tensor, body_pose: torch.Tensor):
        return self.from_features(self.static_features(positions), self.pose_features(body_pose))

    def param_groups(self, lr_grid: float, lr_mlp: float) -> list[dict]:
        mlp = [p for n, p in self.named_parameters() if not n.startswith("encoding.")]
        return [{"params": list(self.encoding.parameters()), "lr": lr_grid, "name": "nrdeform_grid"},
                {"params": mlp, "lr": lr_mlp, "name": "nrdeform_mlp"}]

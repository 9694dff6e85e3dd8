"""The two graph modules of a trained avatar, as the exporter freezes them (interfaces in
``dwg.runtime.graphs``): both are thin views of the trained H3GA's own submodules, so the graphs
compute what Stage II trained.

``FieldGraph``: canonical positions (N, 3) -> NRDeform's static features (N, H) (its encoding times the
first layer's encoding columns, plus the bias: ``NRDeform.static_features``), colour (N, 3) and
opacity (N,) (``H3GA.appearance``: sigmoid of the field's raw colour and density).

``NRDeformGraph``: static features (N, H), body pose (F, 63) -> NRDeform's three offsets
(``NRDeform.from_features`` after adding ``NRDeform.pose_features``): the same numbers as
``NRDeform.forward(positions, body_pose)``, with the per-Gaussian part paid once per avatar.
Its forward is written for onnxruntime, with the same arithmetic (tests hold it to
``from_features``): the hidden layers and the heads are 1x1 convolutions over the Gaussians cut
into blocks of ``ROW`` (zero-padded to whole blocks, the padding cut off at the end), one block
per batch item. onnxruntime runs such a chain in its blocked channel layout (NCHWc) with the bias
added inside the convolution kernel and the leaky ReLU applied per block while it is in cache,
where a MatMul is followed by an Add and a LeakyRelu that each stream the whole (F, N, H)
activation through memory; the blocks are also what its threads share out (one long image row
ran on one thread). The three heads are one 10-channel convolution with the offsets' scales
folded into its weights and bias. benchmarks/nrdeform.py, 100k Gaussians, one thread: 59 -> 42 ms
per frame at 1 frame per call, 67 -> 42 at 8 (against the MatMul graph, one run).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

# Gaussians per block of NRDeformGraph's convolutions (a multiple of the 16-float SIMD width; at
# most ROW - 1 padding Gaussians per call).
ROW = 256


class FieldGraph(nn.Module):
    def __init__(self, model):
        super().__init__()
        self.field = model.field
        self.nrdeform = model.nrdeform

    def forward(self, positions: torch.Tensor):
        raw_density, raw_colour = self.field(positions)
        features = self.nrdeform.static_features(positions)
        return features, torch.sigmoid(raw_colour.float()), torch.sigmoid(raw_density.float())


class NRDeformGraph(nn.Module):
    def __init__(self, nrdeform):
        super().__init__()
        self.nrdeform = nrdeform

    def forward(self, deform_features: torch.Tensor, body_pose: torch.Tensor):
        nrd, c = self.nrdeform, self.nrdeform.cfg
        n, width = deform_features.shape
        frames = body_pose.shape[0]
        static = F.pad(deform_features, (0, 0, 0, (-n) % ROW))  # padded once for all frames
        h = F.leaky_relu(static[None] + nrd.pose_features(body_pose)[:, None], c.negative_slope)
        x = h.reshape(-1, ROW, 1, width).permute(0, 3, 1, 2)  # (F blocks, H, ROW, 1)
        for layer in nrd.hidden:
            x = F.leaky_relu(F.conv2d(x, layer.weight[:, :, None, None], layer.bias), c.negative_slope)
        scale = torch.tensor([c.position_scale] * 3 + [c.scale_scale] * 3 + [c.rotation_scale] * 4)
        out = F.conv2d(x, (nrd.heads.weight * scale[:, None])[:, :, None, None], nrd.heads.bias * scale)
        out = out.permute(0, 2, 3, 1).reshape(frames, -1, 10)[:, :n]
        return out[..., :3], out[..., 3:6], out[..., 6:]

"""The two graph modules of a trained avatar, as the exporter freezes them (interfaces in
``dwg.runtime.graphs``): both are thin views of the trained H3GA's own submodules, so the graphs
compute what Stage II trained.

``FieldGraph``: canonical positions (N, 3) -> NRDeform's static features (N, H) (its encoding times the
first layer's encoding columns, plus the bias: ``NRDeform.static_features``), colour (N, 3) and
opacity (N,) (``H3GA.appearance``: sigmoid of the field's raw colour and density).

``NRDeformGraph``: static features (N, H), body pose (F, 63) -> NRDeform's three offsets
(``NRDeform.from_features`` after adding ``NRDeform.pose_features``): the same numbers as
``NRDeform.forward(positions, body_pose)``, with the per-Gaussian part paid once per avatar.
"""
from __future__ import annotations

import torch
from torch import nn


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
        return self.nrdeform.from_features(deform_features, self.nrdeform.pose_features(body_pose))

"""ONNX export of a trained avatar's ``field`` and ``nrdeform`` graphs (``dwg.train.avatar.graph_modules``).

Both carry the trained networks (hash tables and MLP weights) as graph constants: they are the code
of the graph, the same for every Gaussian; every per-Gaussian array (positions, features) is an input.
The ``field`` graph's hash tables (Stage I's and NRDeform's) can be stored in float16 (``half=True``: half the size; the graph
casts them back to float32 before use).
"""
from __future__ import annotations

import copy

import torch

from dwg.runtime.graphs import FIELD_INPUTS, FIELD_OUTPUTS, NRDEFORM_INPUTS, NRDEFORM_OUTPUTS
from dwg.train.avatar.graph_modules import FieldGraph, NRDeformGraph

from .skinning import _export


class _HalfTables(torch.nn.Module):
    """A hash grid whose tables are stored in float16 and used in float32."""

    def __init__(self, encoding):
        super().__init__()
        self.inner = encoding
        self.output_dim = int(encoding.output_dim)
        self.register_buffer("half_table", encoding.embeddings.detach().half())
        del encoding.embeddings

    def forward(self, x):
        self.inner.embeddings = self.half_table.float()
        return self.inner(x)


def halve_field_tables(model) -> "torch.nn.Module":
    """A copy of ``model`` (an H3GA) whose field graph stores its hash tables (Stage I's field and
    NRDeform's encoding) in float16."""
    m = copy.deepcopy(model)
    m.field.encoding = _HalfTables(m.field.encoding)
    m.nrdeform.encoding = _HalfTables(m.nrdeform.encoding)
    return m


def export_field(model, half: bool = False) -> bytes:
    """ONNX bytes of ``FieldGraph(model)`` (dynamic in the number of points)."""
    from torch.export import Dim

    module = FieldGraph(halve_field_tables(model) if half else model).eval()
    x = model.free_positions.detach()[:8].clone()
    with torch.no_grad():
        return _export(module, (x,), FIELD_INPUTS, FIELD_OUTPUTS, ({0: Dim("points", min=2)},))


def export_nrdeform(nrdeform) -> bytes:
    """ONNX bytes of ``NRDeformGraph(nrdeform)`` (dynamic in Gaussians and frames)."""
    from torch.export import Dim

    H = nrdeform.first.out_features
    args = (torch.randn(6, H, generator=torch.Generator().manual_seed(0)), torch.zeros(2, 63))
    with torch.no_grad():
        return _export(NRDeformGraph(nrdeform).eval(), args, NRDEFORM_INPUTS, NRDEFORM_OUTPUTS,
                       ({0: Dim("free", min=2)}, {0: Dim("frames", min=1)}))

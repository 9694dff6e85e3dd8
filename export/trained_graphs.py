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


class _StoredTables(torch.nn.Module):
    """A hash grid whose table is stored as its feature planes (``HashGridEncoding.forward_torch``),
    one graph constant each, in float32 or float16 (``half``: half the size; used in float32)."""

    def __init__(self, encoding, half: bool):
        super().__init__()
        self.inner = encoding
        self.output_dim = int(encoding.output_dim)
        planes = encoding.embeddings.detach().t()
        self.num_planes = int(planes.shape[0])
        for f in range(self.num_planes):
            self.register_buffer(f"plane_{f}", planes[f].contiguous().to(torch.float16 if half else torch.float32))
        del encoding.embeddings

    def forward(self, x):
        return self.inner.forward_torch(x, [getattr(self, f"plane_{f}").float() for f in range(self.num_planes)])


def stored_field_tables(model, half: bool = False) -> "torch.nn.Module":
    """A copy of ``model`` (an H3GA) whose hash tables (Stage I's field and NRDeform's encoding) are
    stored as the field graph keeps them: feature planes, in float16 with ``half``."""
    m = copy.deepcopy(model)
    m.field.encoding = _StoredTables(m.field.encoding, half)
    m.nrdeform.encoding = _StoredTables(m.nrdeform.encoding, half)
    return m


def export_field(model, half: bool = False) -> bytes:
    """ONNX bytes of ``FieldGraph(model)`` (dynamic in the number of points)."""
    from torch.export import Dim

    module = FieldGraph(stored_field_tables(model, half)).eval()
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

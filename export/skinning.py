"""ONNX export of the avatar's posing modules (the graphs packed in the .usdz).

The modules themselves live in ``dwg.train.avatar.posing``, where Stage II trains through them.

Four graphs, all pure functions of their inputs (every per-Gaussian array is a graph *input*: its
one home is the USD stage, see ``dwg.usd.schema``):

``skinning`` (inputs ``dwg.runtime.graphs.SKINNING_INPUTS``, outputs ``SKINNING_OUTPUTS``)
    F frames of SMPL-X parameters and shape coefficients -> the frames of the triangles Gaussians
    are bound to, 144 joints, posed template body vertices, the joints' skinning transforms. What it
    computes, and in which precision, is documented with the module it freezes,
    ``dwg.train.avatar.posing.Skinning``.

``free_skinning`` (inputs ``FREE_SKINNING_INPUTS``, outputs ``FREE_SKINNING_OUTPUTS``)
    Those transforms (of any subset of joints) and a block of deformed free Gaussians with their
    weights on that subset -> the block's posed free Gaussians (``posing.FreeSkinning``).

``bound_skinning`` (inputs ``BOUND_SKINNING_INPUTS``, outputs ``BOUND_SKINNING_OUTPUTS``)
    Those triangle frames (of any run of triangles) and a block of mesh-bound Gaussians bound in
    that run -> the block's posed mesh-bound Gaussians (``posing.BoundSkinning``).

``nrdeform`` (inputs ``NRDEFORM_INPUTS``, outputs ``NRDEFORM_OUTPUTS``)
    Per-Gaussian static features ``deform_features`` (N, D; a template avatar's runtime feeds its
    canonical free positions, D = 3) and body pose (F, 63) -> offsets added in canonical space before skinning: position (F, N, 3), linear scale (F, N, 3), quaternion (F, N, 4) (added,
    then normalised). Until Stage II trains one it is the identity (all offsets zero); a trained one
    is ``dwg.export.trained_graphs.export_nrdeform``, with its ``field`` graph.

Each is stored with its interface version (``dwg.runtime.graphs.GRAPH_INTERFACES``):
``default_graphs`` gives the records of a template avatar.
"""
from __future__ import annotations

import functools
import io
import logging
import warnings

import numpy as np
import torch

from dwg.runtime.graphs import (
    BOUND_SKINNING_INPUTS, BOUND_SKINNING_OUTPUTS, BOUND_STATIC_INPUTS, FREE_SKINNING_INPUTS, FREE_SKINNING_OUTPUTS,
    GRAPH_INTERFACES, NRDEFORM_INPUTS, NRDEFORM_OUTPUTS, PARAM_SIZES, SKINNING_INPUTS, SKINNING_OUTPUTS,
)
from dwg.runtime.smplx_tables import SMPLX_PARENTS
from dwg.train.avatar.posing import BoundSkinning, FreeSkinning, IdentityDeform, Skinning
from dwg.usd import GraphRecord

OPSET = 18


def skinning_inputs(asset, params: dict | None = None, frames: int = 2, betas=None) -> dict:
    """Torch tensors for every skinning input: the asset's static feeds (as the runtime builds them),
    ``params`` (zeros if None) and ``betas`` ((F, B) or (B,), zeros if None)."""
    from dwg.runtime.avatar import static_feeds
    feeds = static_feeds(asset)
    E, S = feeds["part_exprdirs"].shape[0], feeds["part_shapedirs"].shape[0]
    if params is not None:
        frames = int(np.asarray(params["global_orient"]).shape[0])
    b = np.zeros((frames, S), np.float32)
    if betas is not None:
        given = np.broadcast_to(np.asarray(betas, np.float32), (frames, np.shape(betas)[-1]))
        b[:, :given.shape[1]] = given
    sizes = dict(PARAM_SIZES, expression=E, transl=3)
    x = {}
    for n, w in sizes.items():
        v = np.zeros((frames, w), np.float32) if params is None or n not in params else np.asarray(params[n], np.float32)
        if n == "expression":
            v = np.concatenate([v, np.zeros((frames, E), np.float32)], 1)[:, :E]
        x[n] = torch.as_tensor(np.ascontiguousarray(v))
    x["betas"] = torch.as_tensor(b)
    x.update({k: torch.as_tensor(v) for k, v in feeds.items()})
    return {n: x[n] for n in SKINNING_INPUTS}


def pose_torch(asset, params: dict | None = None, frames: int = 2, betas=None) -> tuple:
    """The torch modules' pose of ``asset`` (identity deformation): ``Skinning`` on
    :func:`skinning_inputs`, then ``BoundSkinning`` on all mesh-bound Gaussians and ``FreeSkinning`` on
    all free Gaussians with their dense weights -> posed free positions, rotations, bound positions,
    rotations, joints, body vertices, the reference the runtime's graphs are held to."""
    from dwg.runtime.avatar import dense_weights, free_shapedirs, static_feeds
    x = skinning_inputs(asset, params, frames, betas)
    table, joints, body, transforms = Skinning()(*x.values())
    bound = static_feeds(asset)
    bp, bq = BoundSkinning()(table, x["transl"], *(torch.as_tensor(bound[k]) for k in BOUND_STATIC_INPUTS))
    F = transforms.shape[0]
    free = asset.free
    fp, fq = FreeSkinning()(transforms, x["transl"], x["betas"],
                            torch.as_tensor(free.positions.astype(np.float32))[None].repeat(F, 1, 1),
                            torch.as_tensor(free.orientations.astype(np.float32))[None].repeat(F, 1, 1),
                            torch.as_tensor(dense_weights(free.joint_indices, free.joint_weights, transforms.shape[1])),
                            torch.as_tensor(free_shapedirs(asset, x["betas"].shape[1])))
    return fp, fq, bp, bq, joints, body


def _export(module, args, input_names, output_names, dynamic_shapes) -> bytes:
    buf = io.BytesIO()
    # The exporter logs a "torchvision is not installed" line per torchvision op it would register:
    # noise on dwg-export's stderr, where bad input is meant to be the one line.
    registration = logging.getLogger("torch.onnx._internal.exporter._registration")
    level = registration.level
    registration.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prog = torch.onnx.export(module, tuple(args), dynamo=True, opset_version=OPSET,
                                     input_names=list(input_names), output_names=list(output_names),
                                     dynamic_shapes=dynamic_shapes, external_data=False, verbose=False, optimize=True)
    finally:
        registration.setLevel(level)
    prog.save(buf, external_data=False)
    return buf.getvalue()


def _example_inputs(frames=2, m=5, v=11, e=6, sh=4, p=13, vb=9, J=55, names=SKINNING_INPUTS, n=7):
    """Small random tensors for the inputs ``names``: the skinning graph's, the bound_skinning graph's
    (m Gaussians on 8 triangles; skinning graphs before interface 4 took them), and the free
    Gaussians' (``free_positions`` ... ``free_shapedirs``, n of them) that graphs before interface 3
    also took."""
    g = torch.Generator().manual_seed(0)
    C = 9 * (J - 1)
    shapes = dict(PARAM_SIZES, expression=e, transl=3, betas=sh)
    x = {k: 0.1 * torch.randn(frames, w, generator=g) for k, w in shapes.items()}
    q = torch.randn(frames, n, 4, generator=g)
    w = torch.rand(n, J, generator=g)
    x.update(free_positions=torch.randn(frames, n, 3, generator=g), free_rotations=q / q.norm(dim=-1, keepdim=True),
             free_weights=w / w.sum(1, keepdim=True), free_shapedirs=torch.randn(sh, n, 3, generator=g))
    x.update(bound_triangle_frames=torch.randn(frames, 8, 13, generator=g))
    x.update(rest_joints=torch.randn(J, 3, generator=g),
             joint_shapedirs=torch.randn(J, 3, sh, generator=g), bind_inverse=torch.eye(4).repeat(J, 1, 1),
             keypoints=torch.randn(p, 3, generator=g), keypoint_weights=torch.full((p, J), 1.0 / J),
             bound_triangles=torch.randint(0, v, (8, 3), generator=g),
             bound_triangle_index=torch.randint(0, 8, (m,), generator=g), bound_barycentrics=torch.full((m, 3), 1 / 3),
             bound_local_rotations=torch.tensor([[1.0, 0, 0, 0]]).repeat(m, 1))
    for prefix, nv, nc in (("part", v, 3), ("body", vb, 4)):
        x.update({f"{prefix}_points": torch.randn(nv, 3, generator=g), f"{prefix}_weights": torch.full((nv, J), 1.0 / J),
                  f"{prefix}_exprdirs": torch.randn(e, nv, 3, generator=g),
                  f"{prefix}_shapedirs": torch.randn(sh, nv, 3, generator=g),
                  f"{prefix}_posedirs": torch.randn(C, 3 * nc, generator=g),
                  f"{prefix}_posedir_index": torch.randint(0, nc, (nv,), generator=g)})
    return [x[k] for k in names]


@functools.lru_cache(maxsize=None)
def export_skinning(parents: tuple = tuple(int(p) for p in SMPLX_PARENTS)) -> bytes:
    """ONNX bytes of :class:`Skinning`, dynamic in frames and in every count (N, M, Vp, Vb, E, S, P).

    The graph holds no per-avatar data, so one export serves every avatar with this skeleton."""
    return skinning_graph(Skinning(parents), len(parents))


def skinning_graph(module: torch.nn.Module, num_joints: int = len(SMPLX_PARENTS)) -> bytes:
    """ONNX bytes of any module with the skinning interface (``export_skinning``'s module, or another
    revision's for a benchmark to compare, whose inputs are read from its forward), exported as
    ``export_skinning`` does. Another interface's outputs are named output_0, output_1, ..."""
    import inspect

    from torch.export import Dim
    names = tuple(inspect.signature(module.forward).parameters)
    args = _example_inputs(J=num_joints, names=names)
    f, n, m, e, sh, p = (Dim("frames", min=1), Dim("free", min=2), Dim("bound", min=2), Dim("expressions", min=1),
                         Dim("shapes", min=1), Dim("keypoints", min=1))
    frame_only = {0: f}
    dyn = {name: frame_only for name in SKINNING_INPUTS[:8]}
    dyn.update(expression={0: f, 1: e}, transl=frame_only, betas={0: f, 1: sh}, rest_joints=None,
               joint_shapedirs={2: sh}, bind_inverse=None, free_positions={0: f, 1: n}, free_rotations={0: f, 1: n},
               free_weights={0: n}, free_shapedirs={0: sh, 1: n},
               keypoints={0: p}, keypoint_weights={0: p}, bound_triangles={0: Dim("triangles", min=2)},
               bound_triangle_index={0: m}, bound_barycentrics={0: m}, bound_local_rotations={0: m})
    for prefix in ("part", "body"):
        v, c = Dim(f"{prefix}_vertices", min=3), Dim(f"{prefix}_correctives", min=2)
        dyn.update({f"{prefix}_points": {0: v}, f"{prefix}_weights": {0: v}, f"{prefix}_exprdirs": {0: e, 1: v},
                    f"{prefix}_shapedirs": {0: sh, 1: v}, f"{prefix}_posedirs": {1: 3 * c},
                    f"{prefix}_posedir_index": {0: v}})
    if names == SKINNING_INPUTS:
        outputs = SKINNING_OUTPUTS
    else:
        with torch.no_grad():
            outputs = tuple(f"output_{i}" for i in range(len(module(*args))))
    return _export(module, args, names, outputs, tuple(dyn[name] for name in names))


@functools.lru_cache(maxsize=None)
def export_free_skinning() -> bytes:
    """ONNX bytes of :class:`FreeSkinning`, dynamic in frames, Gaussians, joints and shape coefficients."""
    from torch.export import Dim
    g = torch.Generator().manual_seed(0)
    q = torch.randn(2, 7, 4, generator=g)
    w = torch.rand(7, 5, generator=g)
    args = (torch.randn(2, 5, 12, generator=g), torch.randn(2, 3, generator=g), torch.randn(2, 4, generator=g),
            torch.randn(2, 7, 3, generator=g), q / q.norm(dim=-1, keepdim=True), w / w.sum(1, keepdim=True),
            torch.randn(4, 7, 3, generator=g))
    f, n, j, sh = Dim("frames", min=1), Dim("free", min=2), Dim("joints", min=2), Dim("shapes", min=1)
    dyn = ({0: f, 1: j}, {0: f}, {0: f, 1: sh}, {0: f, 1: n}, {0: f, 1: n}, {0: n, 1: j}, {0: sh, 1: n})
    return _export(FreeSkinning(), args, FREE_SKINNING_INPUTS, FREE_SKINNING_OUTPUTS, dyn)


@functools.lru_cache(maxsize=None)
def export_bound_skinning() -> bytes:
    """ONNX bytes of :class:`BoundSkinning`, dynamic in frames, triangles and Gaussians."""
    from torch.export import Dim
    args = _example_inputs(names=BOUND_SKINNING_INPUTS)
    f, t, m = Dim("frames", min=1), Dim("triangles", min=2), Dim("bound", min=2)
    dyn = ({0: f, 1: t}, {0: f}, {0: m}, {0: m}, {0: m})
    return _export(BoundSkinning(), args, BOUND_SKINNING_INPUTS, BOUND_SKINNING_OUTPUTS, dyn)


@functools.lru_cache(maxsize=None)
def export_identity_deform() -> bytes:
    from torch.export import Dim
    args = (torch.zeros(5, 3), torch.zeros(2, 63))
    dyn = ({0: Dim("free", min=2)}, {0: Dim("frames", min=1)})
    return _export(IdentityDeform(), args, NRDEFORM_INPUTS, NRDEFORM_OUTPUTS, dyn)


def default_graphs() -> dict:
    """The graph records of an avatar Stage II has not trained: skinning and the identity NRDeform."""
    return {"skinning": GraphRecord(export_skinning(), GRAPH_INTERFACES["skinning"]),
            "free_skinning": GraphRecord(export_free_skinning(), GRAPH_INTERFACES["free_skinning"]),
            "bound_skinning": GraphRecord(export_bound_skinning(), GRAPH_INTERFACES["bound_skinning"]),
            "nrdeform": GraphRecord(export_identity_deform(), GRAPH_INTERFACES["nrdeform"])}

"""ONNX export of the avatar's posing modules (the graphs packed in the .usdz).

The modules themselves live in ``dwg.train.avatar.posing``, where Stage II trains through them.

Two graphs, both pure functions of their inputs (every per-Gaussian array is a graph *input*: its
one home is the USD stage, see ``dwg.usd.schema``):

``skinning`` (inputs ``dwg.runtime.graphs.SKINNING_INPUTS``, outputs ``SKINNING_OUTPUTS``)
    F frames of SMPL-X parameters -> posed free Gaussians, posed mesh-bound Gaussians, 144 joints.

    - Forward kinematics from the zero-pose joints (SMPL-X axis-angle, parents baked in the graph);
      the skinning transform of joint j is S_j = G_j B_j^-1 with G_j the posed joint-to-world
      transform and B_j the bind (canonical) one, so canonical points map straight to posed space.
      ``transl`` is added last.
    - Free Gaussians: linear blend skinning with dense weights W (N, 55) (the top-K weights of the
      asset scattered by the runtime). The orientation is rotated by the blended linear part L,
      turned into the nearest-rotation quaternion by Shepperd's construction on L (the branch with
      the largest diagonal term) and normalised; exact when L is a rotation, a close and continuous
      stand-in for the polar factor where weights mix joints.
    - Mesh-bound Gaussians: part vertices = canonical + expression blend shapes, skinned with their
      exact weights; a Gaussian sits at its barycentrics on its triangle and turns with the
      triangle's frame (e1 along edge v0->v1, e3 the normal, e2 = e3 x e1) times its local rotation.
    - Joints: the 55 posed joints, then the P extra keypoints skinned like free Gaussians.

``nrdeform`` (inputs ``NRDEFORM_INPUTS``, outputs ``NRDEFORM_OUTPUTS``)
    Canonical free Gaussian positions (N, 3) and body pose (F, 63) -> offsets added in canonical
    space before skinning: position (F, N, 3), linear scale (F, N, 3), quaternion (F, N, 4) (added,
    then normalised). Until Stage II trains one it is the identity (all offsets zero).

Precision: the frames of millimetre triangles (fingers, lips) are computed from differences of
vertices a metre from the origin, which float32 resolves to ~1e-4 in rotation. Forward
kinematics, the part meshes and the triangle frames therefore run in float64 inside the graph
(cheap: 55 joints, a few thousand vertices); the free Gaussians, the bulk of the work, in float32.

Shapes: F frames, N free Gaussians, M bound Gaussians, Vp part vertices, E expressions, P keypoints.
"""
from __future__ import annotations

import functools
import io
import logging
import warnings

import numpy as np
import torch

from dwg.runtime.graphs import NRDEFORM_INPUTS, NRDEFORM_OUTPUTS, PARAM_SIZES, SKINNING_INPUTS, SKINNING_OUTPUTS
from dwg.runtime.smplx_tables import SMPLX_PARENTS
from dwg.train.avatar.posing import IdentityDeform, Skinning

OPSET = 18


def skinning_inputs(asset, params: dict | None = None, frames: int = 2) -> dict:
    """Torch tensors for every skinning input: the asset's static feeds (as the runtime builds them),
    its canonical free Gaussians repeated per frame (identity deformation), and ``params`` (zeros if None)."""
    from dwg.runtime.avatar import static_feeds
    feeds = static_feeds(asset)
    E = feeds["part_exprdirs"].shape[0]
    if params is not None:
        frames = int(np.asarray(params["global_orient"]).shape[0])
    sizes = dict(PARAM_SIZES, expression=E, transl=3)
    x = {}
    for n, w in sizes.items():
        v = np.zeros((frames, w), np.float32) if params is None or n not in params else np.asarray(params[n], np.float32)
        if n == "expression":
            v = np.concatenate([v, np.zeros((frames, E), np.float32)], 1)[:, :E]
        x[n] = torch.as_tensor(np.ascontiguousarray(v))
    x["free_positions"] = torch.as_tensor(asset.free.positions.astype(np.float32))[None].repeat(frames, 1, 1)
    x["free_rotations"] = torch.as_tensor(asset.free.orientations.astype(np.float32))[None].repeat(frames, 1, 1)
    x.update({k: torch.as_tensor(v) for k, v in feeds.items()})
    return {n: x[n] for n in SKINNING_INPUTS}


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


def _example_inputs(frames=2, n=7, m=5, v=11, e=6, p=13, J=55):
    g = torch.Generator().manual_seed(0)
    shapes = dict(PARAM_SIZES, expression=e, transl=3)
    x = {k: 0.1 * torch.randn(frames, w, generator=g) for k, w in shapes.items()}
    q = torch.randn(frames, n, 4, generator=g)
    w = torch.rand(n, J, generator=g)
    x.update(free_positions=torch.randn(frames, n, 3, generator=g), free_rotations=q / q.norm(dim=-1, keepdim=True),
             free_weights=w / w.sum(1, keepdim=True), rest_joints=torch.randn(J, 3, generator=g),
             bind_inverse=torch.eye(4).repeat(J, 1, 1), keypoints=torch.randn(p, 3, generator=g),
             keypoint_weights=torch.full((p, J), 1.0 / J), part_points=torch.randn(v, 3, generator=g),
             part_weights=torch.full((v, J), 1.0 / J), part_exprdirs=torch.randn(e, v, 3, generator=g),
             bound_triangles=torch.randint(0, v, (8, 3), generator=g),
             bound_triangle_index=torch.randint(0, 8, (m,), generator=g), bound_barycentrics=torch.full((m, 3), 1 / 3),
             bound_local_rotations=torch.tensor([[1.0, 0, 0, 0]]).repeat(m, 1))
    return [x[k] for k in SKINNING_INPUTS]


@functools.lru_cache(maxsize=None)
def export_skinning(parents: tuple = tuple(int(p) for p in SMPLX_PARENTS)) -> bytes:
    """ONNX bytes of :class:`Skinning`, dynamic in frames and in every count (N, M, Vp, E, P).

    The graph holds no per-avatar data, so one export serves every avatar with this skeleton."""
    from torch.export import Dim
    args = _example_inputs(J=len(parents))
    f, n, m, v, e, p = (Dim("frames", min=1), Dim("free", min=2), Dim("bound", min=2), Dim("part_vertices", min=3),
                        Dim("expressions", min=1), Dim("keypoints", min=1))
    frame_only = {0: f}
    dyn = {name: frame_only for name in SKINNING_INPUTS[:8]}
    dyn.update(expression={0: f, 1: e}, transl=frame_only, free_positions={0: f, 1: n}, free_rotations={0: f, 1: n},
               free_weights={0: n}, rest_joints=None, bind_inverse=None, keypoints={0: p}, keypoint_weights={0: p},
               part_points={0: v}, part_weights={0: v}, part_exprdirs={0: e, 1: v},
               bound_triangles={0: Dim("triangles", min=2)}, bound_triangle_index={0: m}, bound_barycentrics={0: m}, bound_local_rotations={0: m})
    dyn = tuple(dyn[name] for name in SKINNING_INPUTS)
    return _export(Skinning(parents), args, SKINNING_INPUTS, SKINNING_OUTPUTS, dyn)


@functools.lru_cache(maxsize=None)
def export_identity_deform() -> bytes:
    from torch.export import Dim
    args = (torch.zeros(5, 3), torch.zeros(2, 63))
    dyn = ({0: Dim("free", min=2)}, {0: Dim("frames", min=1)})
    return _export(IdentityDeform(), args, NRDEFORM_INPUTS, NRDEFORM_OUTPUTS, dyn)

"""The avatar's posing as torch modules, and their ONNX export (the graphs packed in the .usdz).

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
from torch import nn

from dwg.runtime.graphs import NRDEFORM_INPUTS, NRDEFORM_OUTPUTS, PARAM_SIZES, SKINNING_INPUTS, SKINNING_OUTPUTS
from dwg.runtime.smplx_tables import SMPLX_PARENTS

OPSET = 18


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz,
                        aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx,
                        aw * bz + ax * by - ay * bx + az * bw], -1)


def quat_from_matrix(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> unit wxyz quaternions (..., 4), Shepperd's branch on the largest diagonal term."""
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # Each candidate is the quaternion times 4 q_i for its own i: only the scale differs.
    t = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cands = torch.stack([
        torch.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
        torch.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], -1),
        torch.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], -1),
    ], -2)  # (..., 4 candidates, 4)
    pick = (torch.argmax(t, dim=-1, keepdim=True) == torch.arange(4, device=m.device)).to(m.dtype)
    q = (cands * pick[..., None]).sum(-2)
    return q / torch.sqrt((q * q).sum(-1, keepdim=True)).clamp(min=1e-20)


def rodrigues(v: torch.Tensor) -> torch.Tensor:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3), exactly I at the zero vector.

    The body layer's ``batch_rodrigues`` guards the zero vector with sqrt(|v|^2 + 1e-12); the ONNX
    optimiser folds that epsilon away (float32), so here the guard is a clamp, which survives export."""
    angle = torch.sqrt((v * v).sum(-1, keepdim=True)).clamp(min=1e-12)
    axis = v / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(v.shape[:-1] + (3, 3))
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    return torch.eye(3, dtype=v.dtype) + s * K + (1.0 - c) * (K @ K)


def triangle_frames(v: torch.Tensor) -> torch.Tensor:
    """Triangle corners (..., 3, 3) (corner, xyz) -> frames (..., 3, 3) with columns e1, e2, normal."""
    a, b = v[..., 1, :] - v[..., 0, :], v[..., 2, :] - v[..., 0, :]
    e1 = a / torch.sqrt((a * a).sum(-1, keepdim=True)).clamp(min=1e-20)
    n = torch.linalg.cross(a, b)
    n = n / torch.sqrt((n * n).sum(-1, keepdim=True)).clamp(min=1e-20)
    e2 = torch.linalg.cross(n, e1)
    return torch.stack([e1, e2, n], -1)


def kinematic_levels(parents) -> list:
    """Joints grouped by depth in the tree: [(joint ids, parent ids), ...] from depth 1 down."""
    parents = [int(p) for p in parents]
    depth = [0] * len(parents)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return [([j for j in range(len(parents)) if depth[j] == d], [parents[j] for j in range(len(parents)) if depth[j] == d])
            for d in range(1, max(depth) + 1)]


def forward_kinematics(rot: torch.Tensor, rest_joints: torch.Tensor, parents) -> torch.Tensor:
    """Posed joint-to-world transforms G (F, J, 4, 4) from local rotations (F, J, 3, 3) and zero-pose
    joints (J, 3): G_j = G_parent [R_j | J_j - J_parent]. One batched product per tree depth (about
    a dozen for SMPL-X) instead of one per joint, which keeps the ONNX graph small."""
    F, J = rot.shape[:2]
    par = torch.as_tensor([max(int(p), 0) for p in parents])
    offset = rest_joints - rest_joints[par] * (torch.arange(J) > 0).to(rest_joints.dtype)[:, None]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rot.dtype).expand(F, J, 1, 4)
    local = torch.cat([torch.cat([rot, offset[None, :, :, None].expand(F, J, 3, 1)], 3), bottom], 2)
    done, order = local[:, :1], [0]  # world transforms so far, in the order of `order`
    for ids, pids in kinematic_levels(parents):
        where = torch.as_tensor([order.index(p) for p in pids])
        done = torch.cat([done, done[:, where] @ local[:, torch.as_tensor(ids)]], 1)
        order += ids
    inverse = torch.as_tensor([order.index(j) for j in range(J)])
    return done[:, inverse]


class Skinning(nn.Module):
    """The skinning graph (see the module docstring); forward takes SKINNING_INPUTS in order."""

    def __init__(self, parents=SMPLX_PARENTS):
        super().__init__()
        self.parents = [int(p) for p in parents]

    def forward(self, global_orient, body_pose, jaw_pose, leye_pose, reye_pose, left_hand_pose, right_hand_pose,
                expression, transl, free_positions, free_rotations, free_weights, rest_joints, bind_inverse,
                keypoints, keypoint_weights, part_points, part_weights, part_exprdirs, bound_triangles,
                bound_triangle_index, bound_barycentrics, bound_local_rotations):
        F = global_orient.shape[0]
        d = torch.float64  # kinematics and the part meshes in double: see the module docstring
        pose = torch.cat([global_orient, body_pose, jaw_pose, leye_pose, reye_pose, left_hand_pose,
                          right_hand_pose], 1).reshape(F, -1, 3).to(d)
        G = forward_kinematics(rodrigues(pose), rest_joints.to(d), self.parents)
        S64 = (G @ bind_inverse.to(d)[None])[:, :, :3, :]  # (F, J, 3, 4) canonical -> posed, before transl
        S = S64.to(torch.float32)
        t = transl[:, None, :]

        L = torch.einsum("nj,fjrc->fnrc", free_weights, S)  # (F, N, 3, 4)
        free_pos = (L[..., :3] @ free_positions[..., None])[..., 0] + L[..., 3] + t
        free_rot = quat_mul(quat_from_matrix(L[..., :3]), free_rotations)

        Lk = torch.einsum("pj,fjrc->fprc", keypoint_weights, S)
        kp = (Lk[..., :3] @ keypoints[:, :, None])[..., 0] + Lk[..., 3] + t
        joints = torch.cat([G[:, :, :3, 3].to(torch.float32) + t, kp], 1)

        verts = part_points.to(d) + torch.einsum("fe,evc->fvc", expression.to(d), part_exprdirs.to(d))
        Lp = torch.einsum("vj,fjrc->fvrc", part_weights.to(d), S64)
        verts = (Lp[..., :3] @ verts[..., None])[..., 0] + Lp[..., 3]  # (F, Vp, 3), transl added last
        # One frame per triangle (6 Gaussians share it), then gathered per Gaussian.
        tri = torch.index_select(verts, 1, bound_triangles.reshape(-1)).reshape(F, -1, 3, 3)
        q_tri = quat_from_matrix(triangle_frames(tri)).to(torch.float32)  # (F, T, 4)
        bound_rot = quat_mul(torch.index_select(q_tri, 1, bound_triangle_index), bound_local_rotations)
        ids = bound_triangles[bound_triangle_index]  # (M, 3) corner vertex ids
        v32 = verts.to(torch.float32)
        # Three gathers and multiply-adds: onnxruntime's ReduceSum over a middle axis is slow.
        bound_pos = t + sum(bound_barycentrics[:, k:k + 1] * torch.index_select(v32, 1, ids[:, k]) for k in range(3))
        return free_pos, free_rot, bound_pos, bound_rot, joints


class IdentityDeform(nn.Module):
    """NRDeform until Stage II: zero offsets with the shapes a trained deformer returns."""

    def forward(self, positions, body_pose):
        zero = positions[None, :, :1] * 0.0 + body_pose[:, None, :1] * 0.0  # (F, N, 1), keeps both inputs live
        return zero.expand(-1, -1, 3), zero.expand(-1, -1, 3), zero.expand(-1, -1, 4)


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

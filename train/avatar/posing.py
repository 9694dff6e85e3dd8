"""The avatar's posing as torch modules: forward kinematics, linear blend skinning of free Gaussians,
Gaussians bound to triangles, and the two graph modules the exporter freezes (``Skinning``,
``IdentityDeform``). Stage II trains through the very same functions, so what is exported is what was
trained.

``Skinning`` (inputs ``dwg.runtime.graphs.SKINNING_INPUTS``, outputs ``SKINNING_OUTPUTS``, interface
version ``GRAPH_INTERFACES["skinning"]``): F frames of SMPL-X parameters and shape coefficients -> posed free
Gaussians, posed mesh-bound Gaussians, 144 joints, posed template body vertices.

- Shape (``betas``, S coefficients added to the avatar's own shape): the rest joints move by
  J_regressor @ shapedirs (``joint_shapedirs`` (J, 3, S)), the bind transforms with them; part and
  body vertices get their shape blend shapes; a free Gaussian gets the shape displacement of its
  binding point on the body mesh (``free_shapedirs`` (S, N, 3): the barycentric blend of the
  body's shapedirs at that point, made at load time), so clothing follows a wider or taller body.
- Pose correctives (SMPL-X posedirs) on the part and body vertices: offset = posedirs @ (R_j - I)
  of joints 1.., before skinning; stored sparsely (only vertices that have any, gathered).

- Forward kinematics from the zero-pose joints (SMPL-X axis-angle, parents baked in the graph);
  the skinning transform of joint j is S_j = G_j B_j^-1 with G_j the posed joint-to-world
  transform and B_j the bind (canonical) one, so canonical points map straight to posed space.
  ``transl`` is added last.
- Free Gaussians: linear blend skinning with weights W (N, 55), one matrix product with the
  flattened skinning transforms (measured faster in onnxruntime than gathering the top-K: see
  benchmarks/skinning.py), positions and quaternions from elementwise products (onnxruntime runs
  (N, 3, 3) batched products one tiny matrix at a time). The orientation is rotated by
  the blended linear part L, turned into the nearest-rotation quaternion by Shepperd's construction
  on L (the branch with the largest diagonal term) and normalised; exact when L is a rotation, a
  close and continuous stand-in for the polar factor where weights mix joints.
- Mesh-bound Gaussians: a Gaussian sits at its barycentrics on its triangle and turns with the
  triangle's frame (e1 along edge v0->v1, e3 the normal, e2 = e3 x e1) times its local rotation.
- Joints: the 55 posed joints (on the reshaped skeleton), then the P extra keypoints skinned like
  free Gaussians from their canonical positions (they do not take the shape displacement).

``IdentityDeform`` (inputs ``NRDEFORM_INPUTS``, outputs ``NRDEFORM_OUTPUTS``): zero offsets, the
NRDeform of an avatar that Stage II has not trained.

Precision: the frames of millimetre triangles (fingers, lips) are computed from differences of
vertices a metre from the origin, which float32 resolves to ~1e-4 in rotation. Forward
kinematics, the part meshes and the triangle frames therefore run in float64
(cheap: 55 joints, a few thousand vertices); the free Gaussians and the body mesh (no frames are
taken from it), the bulk of the work, in float32.

Shapes: F frames, N free Gaussians, M bound Gaussians, Vp part vertices, Vb body vertices,
E expressions, S shape coefficients, P keypoints, C = 9 (J - 1) pose-corrective features.
"""
from __future__ import annotations

import torch
from torch import nn

from dwg.runtime.smplx_tables import SMPLX_PARENTS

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
    # Each candidate is the quaternion times 4 q_i for its own i: only the scale differs. Built one
    # by one (not stacked, then split) and chosen by comparisons as argmax would (the first
    # largest t): the same values in fewer graph ops over all Gaussians.
    t0, t1, t2, t3 = 1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m10 + m01, m02 + m20, m21 + m12
    use0 = ((t0 >= t1) & (t0 >= t2) & (t0 >= t3))[..., None]
    use1 = ((t1 >= t2) & (t1 >= t3))[..., None]
    use2 = (t2 >= t3)[..., None]
    q = torch.where(use0, torch.stack([t0, a, b, c], -1), torch.where(
        use1, torch.stack([a, t1, d, e], -1), torch.where(
            use2, torch.stack([b, d, t2, f], -1), torch.stack([c, e, f, t3], -1))))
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
    joints (J, 3) or per frame (F, J, 3): G_j = G_parent [R_j | J_j - J_parent]. One batched product
    per tree depth (about a dozen for SMPL-X) instead of one per joint, which keeps the ONNX graph small."""
    F, J = rot.shape[:2]
    dev = rot.device
    par = torch.as_tensor([max(int(p), 0) for p in parents], device=dev)
    offset = rest_joints - rest_joints[..., par, :] * (torch.arange(J, device=dev) > 0).to(rest_joints.dtype)[:, None]
    if offset.dim() == 2:
        offset = offset[None]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rot.dtype, device=dev).expand(F, J, 1, 4)
    local = torch.cat([torch.cat([rot, offset[..., None].expand(F, J, 3, 1)], 3), bottom], 2)
    done, order = local[:, :1], [0]  # world transforms so far, in the order of `order`
    for ids, pids in kinematic_levels(parents):
        where = torch.as_tensor([order.index(p) for p in pids], device=dev)
        done = torch.cat([done, done[:, where] @ local[:, torch.as_tensor(ids, device=dev)]], 1)
        order += ids
    inverse = torch.as_tensor([order.index(j) for j in range(J)], device=dev)
    return done[:, inverse]


def skinning_transforms(pose: torch.Tensor, rest_joints: torch.Tensor, bind_inverse: torch.Tensor,
                        parents) -> tuple[torch.Tensor, torch.Tensor]:
    """Axis-angle pose (F, J, 3), zero-pose joints (J, 3), bind inverses (J, 4, 4) -> posed joint-to-world
    transforms G (F, J, 4, 4) and canonical -> posed skinning transforms S (F, J, 3, 4), both float64."""
    d = torch.float64  # see the module docstring
    G = forward_kinematics(rodrigues(pose.to(d)), rest_joints.to(d), parents)
    return G, (G @ bind_inverse.to(d)[None])[:, :, :3, :]


def skin_gaussians(weights: torch.Tensor, S: torch.Tensor, positions: torch.Tensor, rotations: torch.Tensor,
                   transl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of canonical Gaussians: weights (N, J), S (F, J, 3, 4) float32, positions (F, N, 3),
    rotations (F, N, 4) wxyz, transl (F, 1, 3) -> posed positions (F, N, 3) and rotations (F, N, 4)."""
    L = torch.einsum("nj,fjrc->fnrc", weights, S)  # (F, N, 3, 4)
    pos = (L[..., :3] @ positions[..., None])[..., 0] + L[..., 3] + transl
    return pos, quat_mul(quat_from_matrix(L[..., :3]), rotations)


def pose_feature(rot: torch.Tensor) -> torch.Tensor:
    """Local rotations (F, J, 3, 3) -> the pose-corrective feature (F, 9 (J - 1)): (R_j - I) of
    joints 1.., flattened row-major, as SMPL-X's posedirs take it."""
    eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
    return (rot[:, 1:] - eye).reshape(rot.shape[0], -1)


def shaped_skeleton(rest_joints: torch.Tensor, joint_shapedirs: torch.Tensor, bind_inverse: torch.Tensor,
                    betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rest joints (J, 3), joint shape directions (J, 3, S), bind inverses (J, 4, 4), shape coefficients
    (F, S) -> per-frame rest joints (F, J, 3) and bind inverses (F, J, 4, 4) of the reshaped body (the
    bind transforms move with their joints: B' = [R | t + dJ], so B'^-1 = [R^T | -R^T t - R^T dJ])."""
    dJ = torch.einsum("jcs,fs->fjc", joint_shapedirs, betas)
    rest = rest_joints[None] + dJ
    Rt = bind_inverse[None, :, :3, :3]
    t = bind_inverse[None, :, :3, 3:] - Rt @ dJ[..., None]  # (F, J, 3, 1)
    F = betas.shape[0]
    top = torch.cat([Rt.expand(F, -1, -1, -1), t], 3)
    return rest, torch.cat([top, bind_inverse[None, :, 3:].expand(F, -1, -1, -1)], 2)


def blend_offsets(coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Blend-shape coefficients (F, E) and offsets per unit (E, V, 3) -> vertex offsets (F, V, 3).
    A plain matrix product: onnxruntime's Einsum is several times slower here."""
    return (coeffs @ dirs.reshape(dirs.shape[0], -1)).reshape(coeffs.shape[0], -1, 3)


def pose_correctives(feature: torch.Tensor, posedirs: torch.Tensor, posedir_index: torch.Tensor) -> torch.Tensor:
    """Pose-corrective offsets (F, V, 3): feature (F, C) x posedirs (C, 3 (n + 1)) for the n vertices that
    have any (block 0 is zero), gathered per vertex by posedir_index (V,) into 0..n."""
    corr = (feature @ posedirs).reshape(feature.shape[0], -1, 3)
    return torch.index_select(corr, 1, posedir_index)


def blended_transforms(weights: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """Skin weights (N, J) and transforms S (F, J, 3, 4) -> blended transforms (F, N, 3, 4): one matrix
    product of (N, J) with (F, J, 12)."""
    F, J = S.shape[:2]
    return torch.matmul(weights, S.reshape(F, J, 12)).reshape(F, -1, 3, 4)


def transform_points(L: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Transforms (F, N, 3, 4) applied to points (F, N, 3) or (N, 3), elementwise (no tiny matrix products;
    the columns split off in one op, not gathered one by one)."""
    c0, c1, c2, c3 = L.unbind(-1)
    x, y, z = points.unbind(-1)
    return c0 * x[..., None] + c1 * y[..., None] + c2 * z[..., None] + c3


def triangle_gaussians(verts: torch.Tensor, triangles: torch.Tensor, triangle_index: torch.Tensor,
                       barycentrics: torch.Tensor, local_rotations: torch.Tensor,
                       transl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians bound to triangles: part vertices (F, Vp, 3) (float64 for exact frames), triangles (T, 3),
    per-Gaussian triangle ids (M,), barycentrics (M, 3), local rotations (M, 4), transl (F, 1, 3) ->
    positions (F, M, 3) and rotations (F, M, 4), float32."""
    F = verts.shape[0]
    # One frame per triangle (6 Gaussians share it), then gathered per Gaussian.
    tri = torch.index_select(verts, 1, triangles.reshape(-1)).reshape(F, -1, 3, 3)
    q_tri = quat_from_matrix(triangle_frames(tri)).to(torch.float32)  # (F, T, 4)
    rot = quat_mul(torch.index_select(q_tri, 1, triangle_index), local_rotations)
    ids = triangles[triangle_index]  # (M, 3) corner vertex ids
    v32 = verts.to(torch.float32)
    # Three gathers and multiply-adds: onnxruntime's ReduceSum over a middle axis is slow.
    pos = transl + sum(barycentrics[:, k:k + 1] * torch.index_select(v32, 1, ids[:, k]) for k in range(3))
    return pos, rot


class Skinning(nn.Module):
    """The skinning graph (see the module docstring); forward takes SKINNING_INPUTS in order."""

    def __init__(self, parents=SMPLX_PARENTS):
        super().__init__()
        self.parents = [int(p) for p in parents]

    def forward(self, global_orient, body_pose, jaw_pose, leye_pose, reye_pose, left_hand_pose, right_hand_pose,
                expression, transl, betas, free_positions, free_rotations, free_weights, free_shapedirs, rest_joints, joint_shapedirs, bind_inverse, keypoints, keypoint_weights,
                part_points, part_weights, part_exprdirs, part_shapedirs, part_posedirs, part_posedir_index,
                bound_triangles, bound_triangle_index, bound_barycentrics, bound_local_rotations, body_points,
                body_weights, body_exprdirs, body_shapedirs, body_posedirs, body_posedir_index):
        F = global_orient.shape[0]
        d = torch.float64  # kinematics and the part meshes in double: see the module docstring
        pose = torch.cat([global_orient, body_pose, jaw_pose, leye_pose, reye_pose, left_hand_pose,
                          right_hand_pose], 1).reshape(F, -1, 3)
        rot = rodrigues(pose.to(d))
        rest, bind_inv = shaped_skeleton(rest_joints.to(d), joint_shapedirs.to(d), bind_inverse.to(d), betas.to(d))
        G = forward_kinematics(rot, rest, self.parents)
        S64 = (G @ bind_inv)[:, :, :3, :]
        S = S64.to(torch.float32)
        t = transl[:, None, :]
        feature = pose_feature(rot).to(torch.float32)

        # The body mesh in float32 (no frames are taken from it).
        body = (body_points + blend_offsets(betas, body_shapedirs) + blend_offsets(expression, body_exprdirs)
                + pose_correctives(feature, body_posedirs, body_posedir_index))
        body = transform_points(blended_transforms(body_weights, S), body) + t

        # free_shapedirs: the body's shapedirs blended at each Gaussian's binding point (one product
        # here instead of three gathers per Gaussian per frame).
        free = free_positions + blend_offsets(betas, free_shapedirs)
        L = blended_transforms(free_weights, S)
        free_pos = transform_points(L, free) + t
        free_rot = quat_mul(quat_from_matrix(L[..., :3]), free_rotations)

        Lk = blended_transforms(keypoint_weights, S)
        joints = torch.cat([G[:, :, :3, 3].to(torch.float32) + t, transform_points(Lk, keypoints) + t], 1)

        offsets = (blend_offsets(expression, part_exprdirs) + blend_offsets(betas, part_shapedirs)
                   + pose_correctives(feature, part_posedirs, part_posedir_index))
        verts = part_points.to(d) + offsets.to(d)
        verts = transform_points(blended_transforms(part_weights.to(d), S64), verts)  # (F, Vp, 3), transl last
        bound_pos, bound_rot = triangle_gaussians(verts, bound_triangles, bound_triangle_index, bound_barycentrics,
                                                  bound_local_rotations, t)
        return free_pos, free_rot, bound_pos, bound_rot, joints, body


class IdentityDeform(nn.Module):
    """NRDeform until Stage II: zero offsets with the shapes a trained deformer returns."""

    def forward(self, deform_features, body_pose):
        zero = deform_features[None, :, :1] * 0.0 + body_pose[:, None, :1] * 0.0  # (F, N, 1), keeps both inputs live
        return zero.expand(-1, -1, 3), zero.expand(-1, -1, 3), zero.expand(-1, -1, 4)

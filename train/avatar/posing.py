"""The avatar's posing as torch modules: forward kinematics, linear blend skinning of free Gaussians,
Gaussians bound to triangles, and the graph modules the exporter freezes (``Skinning``,
``FreeSkinning``, ``BoundSkinning``, ``IdentityDeform``). Stage II trains through the very same
functions, so what is exported is what was trained.

``Skinning`` (inputs ``dwg.runtime.graphs.SKINNING_INPUTS``, outputs ``SKINNING_OUTPUTS``, interface
version ``GRAPH_INTERFACES["skinning"]``): F frames of SMPL-X parameters and shape coefficients -> the
frames of the part-mesh triangles that Gaussians are bound to, 144 joints, posed template body
vertices, and the skinning transforms that ``FreeSkinning`` (``FREE_SKINNING_INPUTS`` ->
``FREE_SKINNING_OUTPUTS``) applies to the free Gaussians. ``BoundSkinning`` (``BOUND_SKINNING_INPUTS``
-> ``BOUND_SKINNING_OUTPUTS``) places the mesh-bound Gaussians on those triangle frames. Both kinds of
Gaussians are graphs of their own so that a player can pose them in blocks that stay in cache, a
free block reading only the weight columns of the joints it uses (see ``FreeSkinning``), a bound
block only the frames of its triangles.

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
- Free Gaussians: linear blend skinning with weights W (N, J'), one matrix product (12 F, J') x (J', N)
  of the flattened skinning transforms with the transposed weights for all F frames (measured faster
  in onnxruntime than gathering the top-K: see benchmarks/skinning.py); J' is all 55 joints or any
  subset with their weight columns (the same sum without the zero terms). The orientation is rotated by
  the blended linear part L, turned into the nearest-rotation quaternion by Shepperd's construction
  on L (the branch with the largest diagonal term) and normalised; exact when L is a rotation, a
  close and continuous stand-in for the polar factor where weights mix joints.
- Layout: every per-Gaussian quantity is computed per component, as (F, N) rows (structure of
  arrays): the product above yields one contiguous row per transform entry, (F, N, C) inputs are
  split into C rows once, and each output is interleaved once at the end. onnxruntime runs an
  elementwise op on contiguous same-shape rows at memory speed; on the (F, N, 3, 4) layout, slicing
  an entry, broadcasting an (N, 1) factor, or selecting with Where took 10 to 40 times longer per
  element (for 100k free + 61k bound Gaussians on one onnxruntime thread the whole graph measured
  44 ms per frame in that layout, 16 ms in this one: benchmarks/skinning.py ``--baseline``; of the
  16, the weight product read 22 MB of dense weights, ~4 ms, which the free graph's blocks of used
  joints no longer read). Shepperd's branch is therefore chosen by 0/1 factors, not Where.
- Mesh-bound Gaussians: a Gaussian sits at its barycentrics on its triangle and turns with the
  triangle's frame (e1 along edge v0->v1, e3 the normal, e2 = e3 x e1) times its local rotation.
  The frame's quaternion is taken once per triangle, then the triangle's quaternion and corners are
  gathered per Gaussian as one 13-float record.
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

def components(x: torch.Tensor) -> tuple:
    """The last axis of ``x`` (..., C) as C contiguous tensors (...): moved to the front, then split
    (onnxruntime splits or slices along a last axis of 3 or 4 element by element, several times slower).
    The flattening in between keeps onnxruntime's layout optimiser from moving the transpose past the
    split, which would bring back the slow split."""
    return tuple(c.reshape(x.shape[:-1]) for c in x.movedim(-1, 0).reshape(x.shape[-1], 1, -1).unbind(0))


def interleave(rows) -> torch.Tensor:
    """Inverse of ``components``: C same-shape tensors (...) -> (..., C), stacked in front, then moved last
    (onnxruntime concatenates along a new last axis element by element)."""
    return torch.stack(tuple(rows), 0).movedim(0, -1)


def quat_mul_rows(a, b) -> tuple:
    """Hamilton product of wxyz quaternions given as their four components (same-shape tensors each)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of wxyz quaternions (..., 4)."""
    return interleave(quat_mul_rows(components(a), components(b)))


def quat_rows_from_matrix(m) -> tuple[tuple, torch.Tensor]:
    """Rotation-like matrices given as their nine entries m00, m01, .., m22 (row-major, same-shape tensors)
    -> (the wxyz quaternion's four components, not yet of unit length; 1 / their norm), by Shepperd's
    branch on the largest diagonal term.

    Each branch's candidate is the quaternion times 4 q_i for its own i (row i of the symmetric matrix
    K = 4 q q^T): only the scale differs. The branch is chosen as argmax would (the first largest t),
    as one-hot 0/1 factors rather than selects: onnxruntime's Where is tens of times slower than a
    product on the same rows, and multiplying by exactly 1 and 0 and adding zeros changes no value."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    s, d = m00 + m11, m00 - m11
    t0, t1, t2, t3 = 1 + s + m22, 1 + d - m22, 1 - d - m22, 1 - s + m22
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m10 + m01, m02 + m20, m21 + m12
    max23 = torch.maximum(t2, t3)
    use0 = (t0 >= torch.maximum(t1, max23)).to(t0.dtype)
    use1, use2 = (t1 >= max23).to(t0.dtype), (t2 >= t3).to(t0.dtype)
    not0 = 1 - use0
    c1 = not0 * use1
    not01 = not0 - c1
    c2 = not01 * use2
    c3 = not01 - c2
    q = (use0 * t0 + c1 * a + c2 * b + c3 * c,
         use0 * a + c1 * t1 + c2 * d + c3 * e,
         use0 * b + c1 * d + c2 * t2 + c3 * f,
         use0 * c + c1 * e + c2 * f + c3 * t3)
    return q, 1 / torch.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).clamp(min=1e-20)


def quat_from_matrix(m: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> unit wxyz quaternions (..., 4), Shepperd's branch on the largest diagonal term."""
    q, inv = quat_rows_from_matrix(components(m.flatten(-2)))
    return interleave(c * inv for c in q)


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


def _cross_rows(a, b) -> tuple:
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _unit_rows(a) -> tuple:
    inv = 1 / torch.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).clamp(min=1e-20)
    return tuple(x * inv for x in a)


def triangle_frame_rows(v0, v1, v2) -> tuple:
    """Triangle corners as xyz components (three tensors each) -> the frame's nine entries, row-major,
    of the matrix with columns e1, e2, normal."""
    a = tuple(p - o for p, o in zip(v1, v0))
    b = tuple(p - o for p, o in zip(v2, v0))
    e1, n = _unit_rows(a), _unit_rows(_cross_rows(a, b))
    e2 = _cross_rows(n, e1)
    return tuple(col[r] for r in range(3) for col in (e1, e2, n))


def triangle_frames(v: torch.Tensor) -> torch.Tensor:
    """Triangle corners (..., 3, 3) (corner, xyz) -> frames (..., 3, 3) with columns e1, e2, normal."""
    c = components(v.flatten(-2))
    return interleave(triangle_frame_rows(c[0:3], c[3:6], c[6:9])).reshape(v.shape)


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


def blended_rows(weights: torch.Tensor, S: torch.Tensor) -> tuple:
    """Skin weights (N, J) and transforms S (F, J, 3, 4) -> the blended transforms' twelve entries,
    row-major, (F, N) each: one matrix product (12 F, J) x (J, N), so that each entry is a contiguous
    block and the weights (the largest array) are read once for all F frames (onnxruntime reads the
    transposed weights in the product's own stride)."""
    F, J = S.shape[:2]
    rows = torch.matmul(S.reshape(F, J, 12).permute(2, 0, 1).reshape(12 * F, J), weights.transpose(0, 1))
    return rows.reshape(12, F, -1).unbind(0)


def transform_rows(m, points, transl=None) -> tuple:
    """Transforms given as their twelve entries (row-major) applied to points given as x, y, z; plus
    ``transl`` (x, y, z) if given. Any shapes that broadcast, e.g. (F, N) entries with (N,) points."""
    out = []
    for r in range(3):
        shift = m[4 * r + 3] if transl is None else m[4 * r + 3] + transl[r]
        out.append(m[4 * r] * points[0] + m[4 * r + 1] * points[1] + m[4 * r + 2] * points[2] + shift)
    return tuple(out)


def skin_gaussians(weights: torch.Tensor, S: torch.Tensor, positions: torch.Tensor, rotations: torch.Tensor,
                   transl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of canonical Gaussians: weights (N, J), S (F, J, 3, 4) float32, positions (F, N, 3),
    rotations (F, N, 4) wxyz, transl (F, 1, 3) -> posed positions (F, N, 3) and rotations (F, N, 4).

    Computed per component on (F, N) rows (see the module docstring), stacked once at the end."""
    m = blended_rows(weights, S)
    pos = transform_rows(m, components(positions), components(transl))
    q, inv = quat_rows_from_matrix(m[0:3] + m[4:7] + m[8:11])
    rot = quat_mul_rows(q, components(rotations))  # |q r| = |q| for unit r: normalised after the product
    return interleave(pos), interleave(c * inv for c in rot)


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


def triangle_frames_table(verts: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Part vertices (F, Vp, 3) (float64 for exact frames), triangles (T, 3) -> per triangle its frame's unit
    quaternion and its corners, (F, T, 13) float32 (``bound_gaussians`` gathers one such record per Gaussian)."""
    F = verts.shape[0]
    rows = components(torch.index_select(verts, 1, triangles.reshape(-1)).reshape(F, -1, 9))
    q, inv = quat_rows_from_matrix(triangle_frame_rows(rows[0:3], rows[3:6], rows[6:9]))
    # Cast row by row before interleaving, not after: the same values, half the bytes to stack and
    # transpose (onnxruntime, 10k triangles, 8 frames, one thread: the skinning graph 17.9 -> 13.4 ms).
    return interleave([(c * inv).to(torch.float32) for c in q] + [r.to(torch.float32) for r in rows])


def bound_gaussians(table: torch.Tensor, triangle_index: torch.Tensor, barycentrics: torch.Tensor,
                    local_rotations: torch.Tensor, transl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians bound to triangles: ``triangle_frames_table`` (F, T, 13), per-Gaussian triangle ids (M,),
    barycentrics (M, 3), local rotations (M, 4), transl (F, 1, 3) -> positions (F, M, 3) and rotations
    (F, M, 4), float32. One gather of a 52-byte record per Gaussian costs about what a gather of 4-byte
    ones does."""
    g = components(torch.index_select(table, 1, triangle_index))
    b, t = components(barycentrics), components(transl)
    pos = tuple(t[c] + b[0] * g[4 + c] + b[1] * g[7 + c] + b[2] * g[10 + c] for c in range(3))
    return interleave(pos), interleave(quat_mul_rows(g[:4], components(local_rotations)))


def triangle_gaussians(verts: torch.Tensor, triangles: torch.Tensor, triangle_index: torch.Tensor,
                       barycentrics: torch.Tensor, local_rotations: torch.Tensor,
                       transl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Gaussians bound to triangles: part vertices (F, Vp, 3) (float64 for exact frames), triangles (T, 3),
    per-Gaussian triangle ids (M,), barycentrics (M, 3), local rotations (M, 4), transl (F, 1, 3) ->
    positions (F, M, 3) and rotations (F, M, 4), float32: the skinning graph's triangle table, then the
    bound_skinning graph's step."""
    return bound_gaussians(triangle_frames_table(verts, triangles), triangle_index, barycentrics, local_rotations,
                           transl)


class Skinning(nn.Module):
    """The skinning graph (see the module docstring); forward takes SKINNING_INPUTS in order."""

    def __init__(self, parents=SMPLX_PARENTS):
        super().__init__()
        self.parents = [int(p) for p in parents]

    def forward(self, global_orient, body_pose, jaw_pose, leye_pose, reye_pose, left_hand_pose, right_hand_pose,
                expression, transl, betas, rest_joints, joint_shapedirs, bind_inverse, keypoints, keypoint_weights,
                part_points, part_weights, part_exprdirs, part_shapedirs, part_posedirs, part_posedir_index,
                bound_triangles, body_points, body_weights, body_exprdirs, body_shapedirs, body_posedirs,
                body_posedir_index):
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
        tr = components(t)
        body = interleave(transform_rows(blended_rows(body_weights, S), components(body), tr))

        keys = interleave(transform_rows(blended_rows(keypoint_weights, S), components(keypoints), tr))
        joints = torch.cat([G[:, :, :3, 3].to(torch.float32) + t, keys], 1)

        offsets = (blend_offsets(expression, part_exprdirs) + blend_offsets(betas, part_shapedirs)
                   + pose_correctives(feature, part_posedirs, part_posedir_index))
        verts = components(part_points.to(d) + offsets.to(d))
        verts = interleave(transform_rows(blended_rows(part_weights.to(d), S64), verts))  # (F, Vp, 3), transl last
        return triangle_frames_table(verts, bound_triangles), joints, body, S.reshape(F, -1, 12)


class BoundSkinning(nn.Module):
    """The mesh-bound Gaussians' graph: ``Skinning``'s triangle frames (F, T, 13), transl (F, 3), and for a
    block of m bound Gaussians their triangle ids into those T (m,), barycentrics (m, 3) and local
    rotations (m, 4) -> their posed positions (F, m, 3) and rotations (F, m, 4).

    Any block may be passed with any run of triangles that holds all of its ids: a player passes
    blocks of a few thousand Gaussians (their rows stay in cache) with the triangles each uses."""

    def forward(self, bound_triangle_frames, transl, bound_triangle_index, bound_barycentrics,
                bound_local_rotations):
        return bound_gaussians(bound_triangle_frames, bound_triangle_index, bound_barycentrics,
                               bound_local_rotations, transl[:, None, :])


class FreeSkinning(nn.Module):
    """The free Gaussians' graph: skinning transforms (F, J', 12) (``Skinning``'s, row-major 3 x 4, of
    J' joints), transl (F, 3), betas (F, S), deformed canonical Gaussians (F, n, 3) / (F, n, 4) wxyz,
    their weights (n, J') on those joints and shape directions (S, n, 3) -> posed positions (F, n, 3)
    and rotations (F, n, 4).

    free_shapedirs: the body's shapedirs blended at each Gaussian's binding point (one product here
    instead of three gathers per Gaussian per frame), so clothing follows a wider or taller body.
    Any block of Gaussians may be passed with any joints that carry all of its weights: a player
    passes blocks of a few thousand (their ~40 intermediate rows stay in cache) with the few joints
    each block uses, instead of all N against 55 dense columns."""

    def forward(self, skinning_transforms, transl, betas, free_positions, free_rotations, free_weights,
                free_shapedirs):
        F, J = skinning_transforms.shape[:2]
        free = free_positions + blend_offsets(betas, free_shapedirs)
        return skin_gaussians(free_weights, skinning_transforms.reshape(F, J, 3, 4), free, free_rotations,
                              transl[:, None, :])


class IdentityDeform(nn.Module):
    """NRDeform until Stage II: zero offsets with the shapes a trained deformer returns."""

    def forward(self, deform_features, body_pose):
        zero = deform_features[None, :, :1] * 0.0 + body_pose[:, None, :1] * 0.0  # (F, N, 1), keeps both inputs live
        return zero.expand(-1, -1, 3), zero.expand(-1, -1, 3), zero.expand(-1, -1, 4)

"""Our own SMPL-X forward pass in torch.

Conventions (the same as the SMPL-X model files and the `smplx` package, which the tests use as an
oracle; none of its code is used here):

- Joint order and parents are SMPL-X's (`dwg.runtime.smplx_tables`): pelvis, 21 body joints, jaw,
  left eye, right eye, 15 left-hand joints, 15 right-hand joints (55 in all).
- Poses are axis-angle, each joint's rotation relative to its parent, identity = the rest pose of
  the model file. Hand poses are the full 45 numbers per hand: no PCA, no hand mean added inside
  the layer (the pose samplers add the mean when they sample in PCA space).
- Shapes: V vertices, F triangles, J = 55 joints, B batch. Units are the model file's (metres).
- Pipeline, as in SMPL-X: v_shaped = template + shape + expression blend shapes; rest joints by
  the joint regressor; pose correctives from (R - I) of the 54 non-root joints; the kinematic
  chain gives one 4x4 per joint mapping rest-pose points to posed points; LBS blends them.
  `transl` is folded into those transforms, so `transforms` maps rest points straight to output.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import nn

from dwg.runtime import smplx_tables
from dwg.runtime.graphs import PARAM_SIZES

from .errors import BodyModelError
from .hand_pca import derive_hand_pca, has_identity_pca

__all__ = [
    "BodyModel", "BodyOutput", "batch_rodrigues", "kinematic_chain", "skin_points",
    "blend_shapes", "vertices_to_landmarks", "dynamic_contour_bins", "neck_chain",
]


@dataclass
class BodyOutput:
    """What one forward pass returns (B = batch).

    vertices (B,V,3); joints (B,144,3) in SMPL-X output order (55 skeleton joints, 21 vertex
    joints, 51 landmarks, 17 dynamic contour points); transforms (B,55,4,4) rest -> posed, translation
    included; v_shaped (B,V,3) template + shape + expression before pose; joints_rest (B,55,3);
    keypoints {"body": (B,18,3), "left_hand": (B,21,3), "right_hand": (B,21,3), "face": (B,68,3)}
    in OpenPose order (body-18, hand-21, face-68, as ControlNet's openpose annotator draws them).
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    transforms: torch.Tensor
    v_shaped: torch.Tensor
    joints_rest: torch.Tensor
    keypoints: Dict[str, torch.Tensor]


# ---------------------------------------------------------------------------------------------
# Kinematics: plain functions, written so an ONNX twin can follow them line by line.
# ---------------------------------------------------------------------------------------------

def batch_rodrigues(rotvecs: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Axis-angle (...,3) -> rotation matrices (...,3,3).

    R = I + sin(t) K + (1 - cos(t)) K^2 with K the cross-product matrix of the unit axis.
    The angle is sqrt(|v|^2 + eps) so the zero vector gives I with the right gradient
    (d R / d v = [.]x at v = 0) instead of a NaN.
    """
    angle = torch.sqrt((rotvecs * rotvecs).sum(-1, keepdim=True) + eps)  # (...,1)
    axis = rotvecs / angle
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(rotvecs.shape[:-1] + (3, 3))
    s = torch.sin(angle)[..., None]
    c = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=rotvecs.dtype, device=rotvecs.device)
    return eye + s * K + (1.0 - c) * (K @ K)


def blend_shapes(coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """coeffs (B,K), dirs (V,3,K) -> offsets (B,V,3)."""
    return torch.einsum("bk,vck->bvc", coeffs, dirs)


def pose_correctives(rot_mats: torch.Tensor, posedirs: torch.Tensor) -> torch.Tensor:
    """rot_mats (B,J,3,3), posedirs (V,3,(J-1)*9) -> offsets (B,V,3).

    The feature is (R_j - I) flattened row-major for the non-root joints j = 1..J-1.
    """
    B = rot_mats.shape[0]
    eye = torch.eye(3, dtype=rot_mats.dtype, device=rot_mats.device)
    feature = (rot_mats[:, 1:] - eye).reshape(B, -1)
    return torch.einsum("bp,vcp->bvc", feature, posedirs)


def kinematic_chain(rot_mats: torch.Tensor, joints_rest: torch.Tensor,
                    parents: Sequence[int]) -> Tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics.

    rot_mats (B,J,3,3) local rotations, joints_rest (B,J,3), parents (J,) with parents[0] = -1
    and parents[j] < j. Returns posed joints (B,J,3) and the skinning transforms (B,J,4,4):
    G_j = G_parent(j) [R_j | J_j - J_parent(j)], then A_j = G_j with its translation moved so
    that A_j maps the rest-pose point J_j to the posed joint (A_j = G_j [I | -J_j]).
    """
    B, J = joints_rest.shape[:2]
    dtype, device = joints_rest.dtype, joints_rest.device
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=device).expand(B, 1, 4)
    world = []
    for j in range(J):
        p = int(parents[j])
        offset = joints_rest[:, j] if p < 0 else joints_rest[:, j] - joints_rest[:, p]
        local = torch.cat([torch.cat([rot_mats[:, j], offset[:, :, None]], dim=2), bottom], dim=1)
        world.append(local if p < 0 else world[p] @ local)
    G = torch.stack(world, dim=1)  # (B,J,4,4)
    posed_joints = G[:, :, :3, 3]
    # Rest-to-posed: subtract the rotated rest joint from the translation.
    t = posed_joints - (G[:, :, :3, :3] @ joints_rest[..., None])[..., 0]
    A = torch.cat([torch.cat([G[:, :, :3, :3], t[..., None]], dim=3), G[:, :, 3:]], dim=2)
    return posed_joints, A


def skin_points(points: torch.Tensor, weights: torch.Tensor,
                transforms: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Linear blend skinning of rest-pose points.

    points (N,3) or (B,N,3); weights (N,J) (rows sum to 1); transforms (B,J,4,4) rest -> posed
    (`BodyOutput.transforms`). Returns posed points (B,N,3) and the blended linear part (B,N,3,3),
    which rotates directions (normals, Gaussian orientations). It is a weighted mean of rotations,
    so not orthonormal where weights mix joints: orthonormalise it before turning it into a
    quaternion.
    """
    B, J = transforms.shape[:2]
    T = torch.einsum("nj,bjrc->bnrc", weights, transforms[:, :, :3, :])  # (B,N,3,4)
    if points.dim() == 2:
        points = points.expand(B, -1, -1)
    posed = (T[..., :3] @ points[..., None])[..., 0] + T[..., 3]
    return posed, T[..., :3]


def translation_matrix(t: torch.Tensor) -> torch.Tensor:
    """t (B,3) -> (B,4,4) pure translations."""
    eye = torch.eye(4, dtype=t.dtype, device=t.device).expand(t.shape[0], 4, 4)
    return torch.cat([torch.cat([eye[:, :3, :3], t[:, :, None]], dim=2), eye[:, 3:]], dim=1)


def vertices_to_landmarks(vertices: torch.Tensor, faces: torch.Tensor, face_idx: torch.Tensor,
                          bary: torch.Tensor) -> torch.Tensor:
    """Barycentric points on triangles.

    vertices (B,V,3), faces (F,3) long, face_idx (B,L) long, bary (B,L,3) -> (B,L,3).
    """
    B = vertices.shape[0]
    tri = faces[face_idx]  # (B,L,3)
    batch = torch.arange(B, device=vertices.device)[:, None, None]
    corners = vertices[batch, tri]  # (B,L,3,3): landmark, corner, xyz
    return (bary[..., None] * corners).sum(dim=2)


def neck_chain(parents: Sequence[int], neck: int = smplx_tables.SMPLX_JOINT_NAMES.index("neck")) -> list:
    """Joints from the neck up to the root, neck first: [12, 9, 6, 3, 0] for SMPL-X."""
    chain = [neck]
    while int(parents[chain[-1]]) >= 0:
        chain.append(int(parents[chain[-1]]))
    return chain


def dynamic_contour_bins(rot_mats: torch.Tensor, chain: Sequence[int]) -> torch.Tensor:
    """Which row of the dynamic contour table to use, from the head's turn (smplx's rule).

    rot_mats (B,J,3,3) local rotations; chain from `neck_chain`. The neck's rotation in the world
    R = R_root ... R_neck gives a = -atan2(-R[2,0], |R[:2,0]|) in degrees (minus the turn about y),
    rounded and clamped to <= 39. The 79 table rows are:
    0..39 for a = 0..39, 40..78 for a = -1..-39, and 78 for anything below -39.
    """
    R = rot_mats[:, chain[-1]]
    for j in reversed(chain[:-1]):
        R = R @ rot_mats[:, j]
    sy = torch.sqrt(R[:, 0, 0] ** 2 + R[:, 1, 0] ** 2)
    deg = torch.round(torch.clamp(-torch.atan2(-R[:, 2, 0], sy) * 180.0 / np.pi, max=39)).long()
    return torch.where(deg >= 0, deg, torch.where(deg < -39, torch.full_like(deg, 78), 39 - deg))


# ---------------------------------------------------------------------------------------------
# The module
# ---------------------------------------------------------------------------------------------

class BodyModel(nn.Module):
    """SMPL-X body layer. Build it with `dwg.train.body.load_body_model`.

    Buffers (float ones follow `.to(dtype)`): v_template (V,3), faces (F,3) long, shapedirs
    (V,3,num_betas), exprdirs (V,3,num_expression), posedirs (V,3,486), J_regressor (J,V),
    lbs_weights (V,J), parents (J,) long. `meta` (name, source, is_smplx, ...), `parts`
    (`BodyParts`; raises if the model was loaded without part files), `hands_components` /
    `hands_mean` ({"left", "right"} numpy, for the pose samplers), `hand_pca` ({"left", "right"}
    `hand_pca.HandPCA` when the file has no hand PCA and one was derived, whose limits the samplers
    keep; else None).
    """

    def __init__(self, arrays: Dict[str, np.ndarray], num_betas: int, num_expression: int,
                 betas_slice: slice, expression_slice: slice, meta: Optional[dict] = None,
                 parts=None, parts_error: str = "", dtype: torch.dtype = torch.float32):
        super().__init__()
        f = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        shapedirs = np.asarray(arrays["shapedirs"])
        self.num_betas = int(num_betas)
        self.num_expression = int(num_expression)
        self.register_buffer("v_template", f(arrays["v_template"]))
        self.register_buffer("faces", torch.as_tensor(np.asarray(arrays["f"], dtype=np.int64)))
        self.register_buffer("shapedirs", f(shapedirs[:, :, betas_slice][:, :, :self.num_betas]))
        self.register_buffer("exprdirs", f(shapedirs[:, :, expression_slice][:, :, :self.num_expression]))
        self.register_buffer("posedirs", f(arrays["posedirs"]))
        self.register_buffer("J_regressor", f(arrays["J_regressor"]))
        self.register_buffer("lbs_weights", f(arrays["weights"]))
        parents = np.asarray(arrays["kintree_table"])[0].astype(np.int64)
        parents[0] = -1
        self.register_buffer("parents", torch.as_tensor(parents))
        self._parents = [int(p) for p in parents]
        self.register_buffer("extra_vertex_ids", torch.as_tensor(smplx_tables.EXTRA_JOINT_VERTEX_IDS))
        self.register_buffer("lmk_faces_idx", torch.as_tensor(np.asarray(arrays["lmk_faces_idx"], dtype=np.int64)))
        self.register_buffer("lmk_bary_coords", f(arrays["lmk_bary_coords"]))
        self.register_buffer("dynamic_lmk_faces_idx",
                             torch.as_tensor(np.asarray(arrays["dynamic_lmk_faces_idx"], dtype=np.int64)))
        self.register_buffer("dynamic_lmk_bary_coords", f(arrays["dynamic_lmk_bary_coords"]))
        self._neck_chain = neck_chain(self._parents)
        self.hands_components = {"left": np.asarray(arrays["hands_componentsl"], dtype=np.float64),
                                 "right": np.asarray(arrays["hands_componentsr"], dtype=np.float64)}
        self.hands_mean = {"left": np.asarray(arrays["hands_meanl"], dtype=np.float64).reshape(45),
                           "right": np.asarray(arrays["hands_meanr"], dtype=np.float64).reshape(45)}
        self.hand_pca = None
        if all(has_identity_pca(self.hands_components[s], self.hands_mean[s]) for s in ("left", "right")):
            rest = np.asarray(arrays["J_regressor"], np.float64) @ np.asarray(arrays["v_template"], np.float64)
            self.hand_pca = {s: derive_hand_pca(rest, s) for s in ("left", "right")}
            self.hands_components = {s: h.components for s, h in self.hand_pca.items()}
            self.hands_mean = {s: h.mean for s, h in self.hand_pca.items()}
        self.meta = dict(meta or {})
        self._parts = parts
        self._parts_error = parts_error
        self._keypoint_names = ("body", "left_hand", "right_hand", "face")
        indices = (smplx_tables.OPENPOSE_BODY18, smplx_tables.OPENPOSE_LEFT_HAND21,
                   smplx_tables.OPENPOSE_RIGHT_HAND21, smplx_tables.OPENPOSE_FACE68)
        for name, index in zip(self._keypoint_names, indices):
            self.register_buffer(f"openpose_{name}", torch.as_tensor(index), persistent=False)

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.J_regressor.shape[0])

    @property
    def parts(self):
        if self._parts is None:
            raise BodyModelError(self._parts_error or "this body model was loaded without part files")
        return self._parts

    @property
    def has_parts(self) -> bool:
        return self._parts is not None

    def extra_repr(self) -> str:
        return (f"name={self.meta.get('name')!r}, vertices={self.num_vertices}, "
                f"betas={self.num_betas}, expression={self.num_expression}")

    def _batch(self, name: str, value: Optional[torch.Tensor], size: int, B: int) -> torch.Tensor:
        ref = self.v_template
        if value is None:
            return ref.new_zeros(B, size)
        value = torch.as_tensor(value, dtype=ref.dtype, device=ref.device)
        if value.dim() == 1:
            value = value[None]
        if value.dim() != 2 or value.shape[0] not in (1, B):
            raise ValueError(f"{name}: expected shape ({B}, {size}) or ({size},), got {tuple(value.shape)}")
        if value.shape[1] != size:
            if name in ("betas", "expression") and value.shape[1] < size:
                value = torch.cat([value, value.new_zeros(value.shape[0], size - value.shape[1])], 1)
            else:
                raise ValueError(f"{name}: expected {size} values per row, got {value.shape[1]}")
        return value.expand(B, -1)

    def forward(self, betas=None, expression=None, global_orient=None, body_pose=None, jaw_pose=None,
                leye_pose=None, reye_pose=None, left_hand_pose=None, right_hand_pose=None,
                transl=None) -> BodyOutput:
        """All inputs optional (zeros), (B,n) or (n,); the batch size is the largest given.

        betas (B,<=num_betas), expression (B,<=num_expression), global_orient (B,3),
        body_pose (B,63), jaw/leye/reye_pose (B,3), left/right_hand_pose (B,45), transl (B,3).
        """
        given = dict(betas=betas, expression=expression, global_orient=global_orient,
                     body_pose=body_pose, jaw_pose=jaw_pose, leye_pose=leye_pose, reye_pose=reye_pose,
                     left_hand_pose=left_hand_pose, right_hand_pose=right_hand_pose, transl=transl)
        B = max([1] + [int(v.shape[0]) for v in given.values()
                       if v is not None and torch.as_tensor(v).dim() > 1])
        betas = self._batch("betas", betas, self.num_betas, B)
        expression = self._batch("expression", expression, self.num_expression, B)
        pose = torch.cat([self._batch(n, given[n], s, B) for n, s in PARAM_SIZES], dim=1)
        rot_mats = batch_rodrigues(pose.reshape(B, -1, 3))  # (B,55,3,3)

        v_shaped = (self.v_template + blend_shapes(betas, self.shapedirs)
                    + blend_shapes(expression, self.exprdirs))
        joints_rest = torch.einsum("jv,bvc->bjc", self.J_regressor, v_shaped)
        v_posed = v_shaped + pose_correctives(rot_mats, self.posedirs)
        posed_joints, transforms = kinematic_chain(rot_mats, joints_rest, self._parents)
        if transl is not None:
            t = self._batch("transl", transl, 3, B)
            posed_joints = posed_joints + t[:, None]
            transforms = translation_matrix(t)[:, None] @ transforms
        vertices, _ = skin_points(v_posed, self.lbs_weights, transforms)

        contour_row = dynamic_contour_bins(rot_mats, self._neck_chain)
        face_idx = torch.cat([self.lmk_faces_idx.expand(B, -1), self.dynamic_lmk_faces_idx[contour_row]], 1)
        bary = torch.cat([self.lmk_bary_coords.expand(B, -1, -1), self.dynamic_lmk_bary_coords[contour_row]], 1)
        landmarks = vertices_to_landmarks(vertices, self.faces, face_idx, bary)
        joints = torch.cat([posed_joints, vertices[:, self.extra_vertex_ids], landmarks], dim=1)
        keypoints = {k: joints[:, getattr(self, f"openpose_{k}")] for k in self._keypoint_names}
        return BodyOutput(vertices=vertices, joints=joints, transforms=transforms, v_shaped=v_shaped,
                          joints_rest=joints_rest, keypoints=keypoints)

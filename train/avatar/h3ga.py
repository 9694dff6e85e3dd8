"""H3GA, the hybrid 3D Gaussian avatar (paper 3.3): free Gaussians + Gaussians bound to the hand (and
face) meshes, colours and opacities predicted by Stage I's field, posed by ``posing``.

Canonical space is the one Stage I's field was trained in: the body posed with ``canonical_pose``
(the A-pose) and moved by ``canonical_transl``. A free Gaussian's skinning transform is
S_j = G_j(pose) B_j^-1 with B_j the canonical joint transform (``bind_inverse``), so canonical points
map straight to posed space; NRDeform's offsets are added in canonical space first. Mesh-bound
Gaussians ride on the part vertices: canonical ones from the body model's forward in the canonical
pose (shape, expression; the hands with the learnable ``hand_betas``, the face with the avatar's fixed
shape), plus their pose correctives, skinned by the same transforms as the free Gaussians with the
body's weights (jaw and eye poses included), as the exported skinning graph does; hand betas reshape
the hands, not the skeleton.

Pose correctives (SMPL-X posedirs P, offsets P f(pose) with f = ``posing.pose_feature``) live in the
zero-pose space; canonical vertices already carry those of the canonical pose. In canonical space a
vertex therefore moves by M_v P_v (f(pose) - f(canonical)), with M_v = sum_j w_vj R(B_j) the blend
of the bind rotations (``canonical_directions``): skinned by S_j = G_j B_j^-1 this is exactly the
body model's own forward wherever a vertex's joints share one bind rotation (every hand and face
vertex: the canonical pose turns only shoulders and hips). The exported asset stores M_v P_v as the
parts' posedirs and canonical points without the canonical pose's correctives, so the skinning
graph (which adds posedirs @ f(pose) in canonical space) computes the same vertices.

Colour = sigmoid(raw colour) and opacity = sigmoid(raw density) of the field at each
Gaussian's canonical position, for both kinds (the field keeps training).

Shapes: F frames, N free, M bound Gaussians (G = N + M, free first), J = 55 joints.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from dwg.runtime.avatar import corrective_feeds, sparse_correctives
from dwg.runtime.graphs import PARAM_SIZES

from .bound import BoundGaussians
from .nrdeform import NRDeform
from .posing import (forward_kinematics, pose_correctives, pose_feature, rodrigues, skin_gaussians,
                     skinning_transforms)

HAND_PARTS = ("left_hand", "right_hand")
POSE_KEYS = tuple(n for n, _ in PARAM_SIZES)


@dataclass
class PosedGaussians:
    """means (F, G, 3), quats (F, G, 4) wxyz unit, scales (F, G, 3) linear, opacities (G,), colours (G, 3)
    in [0, 1]: the inputs of ``dwg.train.render.rasterize`` per frame; num_free = N."""

    means: torch.Tensor
    quats: torch.Tensor
    scales: torch.Tensor
    opacities: torch.Tensor
    colours: torch.Tensor
    num_free: int


def _unit(q: torch.Tensor) -> torch.Tensor:
    return q / q.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def canonical_directions(weights: torch.Tensor, bind_inverse: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Zero-pose blend shapes (V, 3, K) of vertices with skin weights (V, J) -> the same offsets in canonical
    space: M_v @ dirs_v with M_v = sum_j w_vj R(B_j), R(B_j) the bind rotations (from the bind inverses
    (J, 4, 4)). Float64."""
    R = bind_inverse[:, :3, :3].double().transpose(1, 2)  # R(B_j) = R(B_j^-1)^T
    M = torch.einsum("vj,jrc->vrc", weights.double(), R)
    return torch.einsum("vrc,vck->vrk", M, dirs.double())


def sparse_posedirs(posedirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Posedirs (V, 3, C) -> the layout ``posing.pose_correctives`` takes (the runtime's
    ``corrective_feeds``, in the tensors' dtype and device): (C, 3 (n + 1)) for the n vertices that
    have any (block 0 zero) and per vertex (V,) the block holding its correctives (0: none)."""
    dense = posedirs.detach().cpu().numpy()
    feeds, index = corrective_feeds([(len(dense), *sparse_correctives(dense))], dense.shape[2], dense.dtype)
    return torch.as_tensor(feeds, device=posedirs.device), torch.as_tensor(index, device=posedirs.device)


class H3GA(nn.Module):
    """The Stage II model. ``forward(params)`` with params {name: (F, n)} among the SMPL-X pose
    parameters, ``expression`` and ``transl`` (missing ones are zero) -> ``PosedGaussians``.

    body: a ``dwg.train.body.BodyModel`` (kept outside the state dict: it is an input, not trained);
    field: Stage I's ``NGPField``; free_positions (N, 3) and free_weights (N, J) canonical;
    parts: the mesh-bound parts (hands, plus "face" when expressions are trained).
    """

    def __init__(self, body, field, free_positions, free_weights, nrdeform: NRDeform, canonical_pose,
                 canonical_transl=(0.0, 0.0, 0.0), parts=("left_hand", "right_hand", "face"),
                 init_scale: float = 0.001):
        super().__init__()
        self._body = [body]
        self.parents = [int(j) for j in body.parents.cpu()]
        self.field = field
        self.nrdeform = nrdeform
        dev = body.v_template.device
        N = len(free_positions)
        self.free_positions = nn.Parameter(torch.as_tensor(np.asarray(free_positions), dtype=torch.float32, device=dev))
        self.free_log_scales = nn.Parameter(torch.full((N, 3), float(np.log(init_scale)), device=dev))
        self.free_quats = nn.Parameter(torch.tensor([1.0, 0.0, 0.0, 0.0], device=dev).repeat(N, 1))
        self.register_buffer("free_weights", torch.as_tensor(np.asarray(free_weights), dtype=torch.float32, device=dev))
        self.hand_betas = nn.Parameter(torch.zeros(body.num_betas, device=dev))
        self.register_buffer("canonical_pose", torch.as_tensor(np.asarray(canonical_pose), dtype=torch.float32,
                                                               device=dev).reshape(63))
        self.register_buffer("canonical_transl", torch.as_tensor(canonical_transl, dtype=torch.float32,
                                                                 device=dev).reshape(3))
        with torch.no_grad():
            rest = body().joints_rest[0].double()
        self.register_buffer("rest_joints", rest)
        pose = torch.zeros(1, 55, 3, dtype=torch.float64, device=dev)
        pose[0, 1:22] = self.canonical_pose.double().reshape(21, 3)
        bind = forward_kinematics(rodrigues(pose), rest, self.parents)[0]
        bind[:, :3, 3] += self.canonical_transl.double()
        self.register_buffer("bind_inverse", torch.linalg.inv(bind))

        faces = body.faces.cpu().numpy()
        vids, tris, hand = [], [], []
        offset = 0
        for name in parts:
            vid = np.asarray(body.parts.vertex_ids[name], np.int64)
            remap = -np.ones(body.num_vertices, np.int64)
            remap[vid] = np.arange(len(vid)) + offset
            tris.append(remap[faces[np.asarray(body.parts.face_ids[name], np.int64)]])
            vids.append(vid)
            hand.append(np.full(len(vid), name in HAND_PARTS))
            offset += len(vid)
        self.parts = tuple(parts)
        self.register_buffer("part_vertex_ids", torch.as_tensor(np.concatenate(vids), device=dev))
        self.register_buffer("part_is_hand", torch.as_tensor(np.concatenate(hand), device=dev))
        self.register_buffer("part_weights", body.lbs_weights.double()[self.part_vertex_ids])
        self.bound = BoundGaussians(np.concatenate(tris)).to(dev)
        # Derived from the body at every build (not state): pose correctives in canonical space and
        # the canonical pose's own feature (see the module docstring).
        canonical_dirs = canonical_directions(self.part_weights, self.bind_inverse,
                                              body.posedirs.double()[self.part_vertex_ids])
        part_posedirs, part_posedir_index = sparse_posedirs(canonical_dirs)
        self.register_buffer("part_posedirs", part_posedirs, persistent=False)
        self.register_buffer("part_posedir_index", part_posedir_index, persistent=False)
        self.register_buffer("canonical_feature", pose_feature(rodrigues(pose)), persistent=False)

    @property
    def body(self):
        return self._body[0]

    @property
    def num_free(self) -> int:
        return int(self.free_positions.shape[0])

    @property
    def num_bound(self) -> int:
        return self.bound.num_gaussians

    def _params(self, params: dict) -> tuple[dict, int]:
        ref = self.free_positions

        def rows(v):
            v = torch.as_tensor(v, dtype=ref.dtype, device=ref.device)
            return v.reshape(-1, v.shape[-1])

        F = max([rows(v).shape[0] for v in params.values()] or [1])
        sizes = dict(PARAM_SIZES, expression=self.body.num_expression, transl=3)
        out = {}
        for n, w in sizes.items():
            v = params.get(n)
            if v is None:
                out[n] = ref.new_zeros(F, w)
                continue
            v = rows(v)
            if n == "expression" and v.shape[1] != w:
                v = torch.cat([v, v.new_zeros(v.shape[0], max(0, w - v.shape[1]))], 1)[:, :w]
            out[n] = v.expand(F, -1)
        return out, F

    def canonical_part_vertices(self, expression: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical part vertices with each frame's expression (F, Vp, 3) and neutral (Vp, 3): one body
        forward of 2 (F + 1) rows in the canonical pose, hands with the learnable betas (their shape),
        the face with the fixed shape."""
        F = expression.shape[0]
        rows = {"expression": torch.cat([expression, torch.zeros_like(expression[:1])]),
                "body_pose": self.canonical_pose[None].expand(F + 1, -1),
                "transl": self.canonical_transl[None].expand(F + 1, -1)}
        rows = {n: v.repeat(2, 1) for n, v in rows.items()}
        betas = torch.cat([self.hand_betas[None].expand(F + 1, -1), torch.zeros_like(self.hand_betas)[None].expand(F + 1, -1)])
        v = self.body(betas=betas, **rows).vertices[:, self.part_vertex_ids]  # (2 (F + 1), Vp, 3)
        v = torch.where(self.part_is_hand[None, :, None], v[:F + 1], v[F + 1:])
        return v[:F], v[F]

    def part_correctives(self, p: dict, F: int) -> torch.Tensor:
        """Canonical-space pose correctives of the part vertices (F, Vp, 3) float64: M_v P_v (f(pose) -
        f(canonical)) (module docstring), zero at the canonical pose and for a body without posedirs."""
        pose = torch.cat([p[n] for n in POSE_KEYS], 1).reshape(F, -1, 3).double()
        feature = pose_feature(rodrigues(pose)) - self.canonical_feature
        return pose_correctives(feature, self.part_posedirs, self.part_posedir_index)

    def part_vertices(self, p: dict, F: int, S64: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posed part vertices (F, Vp, 3) float64 without ``transl``, and the canonical ones (Vp, 3):
        the canonical vertices (shape, expression) plus their pose correctives, skinned by the skinning
        transforms S64 (F, J, 3, 4) with the body's weights, which is what the exported skinning graph
        computes (exactly the body model's own forward here: every part vertex is weighted to joints
        below the ones the canonical pose turns)."""
        expr, canon = self.canonical_part_vertices(p["expression"])
        verts = expr.double() + self.part_correctives(p, F)
        L = torch.einsum("vj,fjrc->fvrc", self.part_weights, S64)
        posed = (L[..., :3] @ verts[..., None])[..., 0] + L[..., 3]
        return posed, canon

    def appearance(self, canonical_positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Opacity (G,) and colour (G, 3) predicted by the field at canonical positions (G, 3)."""
        raw_density, raw_colour = self.field(canonical_positions)
        return torch.sigmoid(raw_density.float()), torch.sigmoid(raw_colour.float())

    def forward(self, params: dict) -> PosedGaussians:
        p, F = self._params(params)
        pose = torch.cat([p[n] for n in POSE_KEYS], 1).reshape(F, -1, 3)
        _, S64 = skinning_transforms(pose, self.rest_joints, self.bind_inverse, self.parents)
        S = S64.to(torch.float32)
        t = p["transl"][:, None, :]

        dp, ds, dq = self.nrdeform(self.free_positions, p["body_pose"])
        pos_c = self.free_positions[None] + dp
        rot_c = _unit(_unit(self.free_quats)[None] + dq)
        free_scales = (self.free_log_scales.exp()[None] + ds).clamp(min=1e-8)
        free_pos, free_rot = skin_gaussians(self.free_weights, S, pos_c, rot_c, t)

        verts, canon = self.part_vertices(p, F, S64)
        bound_pos, bound_rot = self.bound(verts, t)
        bound_scales = self.bound.scales(canon)[None].expand(F, -1, -1)

        opacity, colour = self.appearance(torch.cat([self.free_positions, self.bound.canonical_positions(canon)]))
        return PosedGaussians(means=torch.cat([free_pos, bound_pos], 1), quats=torch.cat([free_rot, bound_rot], 1),
                              scales=torch.cat([free_scales, bound_scales], 1), opacities=opacity, colours=colour,
                              num_free=self.num_free)

    def param_groups(self, lr: dict) -> list[dict]:
        """Adam groups named as the keys of ``lr``: position, scale, rotation, barycentric, bound_scale,
        hand_betas, field_grid, field_mlp, nrdeform_grid, nrdeform_mlp."""
        groups = [
            {"params": [self.free_positions], "lr": lr["position"], "name": "position"},
            {"params": [self.free_log_scales], "lr": lr["scale"], "name": "scale"},
            {"params": [self.free_quats], "lr": lr["rotation"], "name": "rotation"},
            {"params": [self.bound.barycentric_logits], "lr": lr["barycentric"], "name": "barycentric"},
            {"params": [self.bound.scale_logits], "lr": lr["bound_scale"], "name": "bound_scale"},
            {"params": [self.hand_betas], "lr": lr["hand_betas"], "name": "hand_betas"},
        ]
        for g in self.field.param_groups(lr["field_grid"], lr["field_mlp"]):
            g["name"] = "field_" + g["name"]
            groups.append(g)
        return groups + self.nrdeform.param_groups(lr["nrdeform_grid"], lr["nrdeform_mlp"])

"""A template avatar straight from a body model: the asset every later stage fills in.

- Canonical space is the body's zero pose (SMPL-X T-pose) with the avatar's own shape, so the
  skeleton's bind transforms are pure translations to the rest joints (rest == bind).
- Free Gaussians: area-weighted samples on the body's triangles outside the hands and face, each
  a disc in its triangle's plane (in-plane std = half the mean sample spacing, 1/5 of that along
  the normal), opacity 0.9; LBS weights by barycentric blend of the triangle's vertex weights,
  cut to the top ``FREE_INFLUENCES`` and renormalised.
- Mesh-bound Gaussians (the paper's H3GA, placed as in the authors' code): on every triangle of the
  hand and face parts, 6 per triangle at barycentrics (2/3, 1/6, 1/6) x 3 and (1/6, 5/12, 5/12) x 3,
  opacity 1, oriented with the triangle's frame, flat (scale 0 along the normal), in-plane scale =
  triangle extent / 6 (extent = longest edge).
- The part meshes keep their exact LBS weights, the model's expression and shape blend shapes
  (shapedirs: all the model's shape coefficients) and its pose correctives (posedirs, only on
  vertices that have any: the free body has none).
- The whole template body rides along as one more part (``Body``, for silhouettes and shape
  editing); each free Gaussian records its sample triangle and barycentrics on it, and the
  skeleton the joint regressor's shape part (J_regressor @ shapedirs), so new betas move the
  joints, the parts, and the free Gaussians with the surface they were sampled on.
- Colour by body part (from each point's strongest joint), baked as degree-0 SH.
- The 89 non-kinematic outputs of the 144 SMPL-X joints ride along as keypoints, each skinned
  with the weights of its nearest template vertex (their expression motion is not followed).
"""
from __future__ import annotations

import numpy as np
import torch

from dwg.runtime.avatar import skinning_order, sparse_correctives
from dwg.runtime.rotations import quat_from_rotmat, triangle_frames
from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from dwg.runtime.splat import SH_C0
from dwg.train.avatar.bound import BOUND_BARYCENTRICS
from dwg.usd import BODY_PART, FREE_INFLUENCES, AvatarAsset, BoundGaussians, FreeGaussians, PartMesh, Skeleton

PART_PRIMS = {"left_hand": "LeftHand", "right_hand": "RightHand", "face": "Face"}

# Colour by the strongest joint's group: reads well in motion (limbs contrast with the torso).
_GROUPS = {
    "torso": ((0.20, 0.35, 0.75), ("pelvis", "spine1", "spine2", "spine3")),
    "neck": ((0.85, 0.70, 0.60), ("neck", "head", "jaw", "left_eye", "right_eye")),
    "left_arm": ((0.90, 0.45, 0.15), ("left_collar", "left_shoulder", "left_elbow")),
    "right_arm": ((0.15, 0.70, 0.35), ("right_collar", "right_shoulder", "right_elbow")),
    "left_leg": ((0.70, 0.20, 0.25), ("left_hip", "left_knee", "left_ankle", "left_foot")),
    "right_leg": ((0.55, 0.25, 0.65), ("right_hip", "right_knee", "right_ankle", "right_foot")),
}
SKIN = (0.90, 0.72, 0.60)
FACE_SKIN = (0.95, 0.80, 0.68)


def joint_colours() -> np.ndarray:
    """(55, 3) RGB per joint; hands and anything unlisted get skin colour."""
    c = np.tile(np.array(SKIN), (len(SMPLX_JOINT_NAMES), 1))
    for rgb, names in _GROUPS.values():
        for n in names:
            c[SMPLX_JOINT_NAMES.index(n)] = rgb
    return c


def rgb_to_sh0(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) RGB -> (N, 1, 3) degree-0 SH (colour = 0.5 + C0 f_dc)."""
    return ((np.asarray(rgb) - 0.5) / SH_C0)[:, None, :].astype(np.float32)


def top_k(weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, J) weights -> the k strongest (indices (N, k) int32, renormalised weights (N, k))."""
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, idx, 1).clip(min=0)
    s = w.sum(1, keepdims=True)
    w = np.where(s > 0, w / np.where(s > 0, s, 1), np.eye(1, k)[0])
    return idx.astype(np.int32), w.astype(np.float32)


def exact_weights(weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, J) -> all non-zero influences (width = the most any vertex has), renormalised."""
    k = max(1, int((weights > 0).sum(1).max()))
    return top_k(weights, k)


def sample_surface(verts: np.ndarray, faces: np.ndarray, n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted uniform samples: triangle ids (n,) and barycentrics (n, 3)."""
    tri = verts[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    ids = rng.choice(len(faces), size=n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
    bary = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
    return ids, bary


def _expression_names(meta: dict, E: int) -> tuple:
    """The body's own names for its E expression blend shapes (the free body's ARKit facial actions),
    or expression000.. for a body that names none (SMPL-X's are FLAME's unnamed components)."""
    names = meta.get("expression_names")
    if isinstance(names, (list, tuple)) and len(names) >= E and len(set(names[:E])) == E:
        return tuple(str(n) for n in names[:E])
    return tuple(f"expression{e:03d}" for e in range(E))


def joint_shapedirs(body) -> np.ndarray:
    """How the zero-pose joints move per shape coefficient, (J, 3, S) float64: J_regressor @ shapedirs."""
    return np.einsum("jv,vcs->jcs", body.J_regressor.double().numpy(), body.shapedirs.double().numpy())


def part_mesh(name, verts, faces, W, exprdirs, shapedirs, posedirs, vertex_ids, face_ids) -> PartMesh:
    """The PartMesh of the body model's vertices ``vertex_ids`` and triangles ``face_ids``."""
    remap = -np.ones(len(verts), np.int64)
    remap[vertex_ids] = np.arange(len(vertex_ids))
    pidx, pw = exact_weights(W[vertex_ids])
    per_unit = lambda dirs: np.ascontiguousarray(dirs[vertex_ids].transpose(2, 0, 1), np.float32)  # noqa: E731
    corrective_vertices, correctives = sparse_correctives(posedirs[vertex_ids])
    return PartMesh(name, verts[vertex_ids].astype(np.float32), remap[faces[face_ids]].astype(np.int32), pidx, pw,
                    per_unit(exprdirs), per_unit(shapedirs), corrective_vertices, correctives.astype(np.float32))


def template_avatar(model, num_free: int = 20000, seed: int = 0, prompt: str = "", betas=None,
                    graphs: dict | None = None) -> AvatarAsset:
    """Build the template AvatarAsset from a loaded ``BodyModel`` (graphs exported unless given)."""
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        b = None if betas is None else torch.as_tensor(np.asarray(betas, np.float32))[None]
        out = model(betas=b)
    verts = out.v_shaped[0].double().numpy()
    rest = out.joints_rest[0].double().numpy()
    joints144 = out.joints[0].double().numpy()
    faces = model.faces.numpy().astype(np.int64)
    W = model.lbs_weights.double().numpy()
    exprdirs = model.exprdirs.double().numpy()  # (V, 3, E)
    shapedirs = model.shapedirs.double().numpy()  # (V, 3, S)
    posedirs = model.posedirs.double().numpy()  # (V, 3, 9 (J - 1))
    E, S = exprdirs.shape[2], shapedirs.shape[2]
    parts = model.parts
    colours = joint_colours()

    # Free Gaussians on everything but the mesh-bound parts.
    part_faces = np.zeros(len(faces), bool)
    for name in PART_PRIMS:
        part_faces[parts.face_ids[name]] = True
    free_faces = faces[~part_faces]
    tid, bary = sample_surface(verts, free_faces, num_free, rng)
    order = skinning_order(np.einsum("nk,nkj->nj", bary, W[free_faces[tid]]))  # the player's blocks
    tid, bary = tid[order], bary[order]
    corners = verts[free_faces[tid]]  # (N, 3, 3)
    pos = np.einsum("nk,nkc->nc", bary, corners)
    w = np.einsum("nk,nkj->nj", bary, W[free_faces[tid]])
    fidx, fw = top_k(w, FREE_INFLUENCES)
    tri_area = 0.5 * np.linalg.norm(np.cross(verts[free_faces[:, 1]] - verts[free_faces[:, 0]],
                                             verts[free_faces[:, 2]] - verts[free_faces[:, 0]]), axis=1)
    spacing = np.sqrt(tri_area.sum() / num_free)
    free_scales = np.tile([0.5 * spacing, 0.5 * spacing, 0.1 * spacing], (num_free, 1))
    free_q = quat_from_rotmat(triangle_frames(corners))
    free_rgb = colours[np.argmax(w, 1)]

    # Part meshes and the Gaussians bound to them.
    part_meshes, bound = [], []
    tri_offset = 0
    for name, prim in PART_PRIMS.items():
        vid = parts.vertex_ids[name]
        part_meshes.append(part_mesh(prim, verts, faces, W, exprdirs, shapedirs, posedirs, vid, parts.face_ids[name]))
        pf = part_meshes[-1].faces
        T = len(pf)
        c = verts[vid][pf]  # (T, 3, 3)
        extent = np.linalg.norm(c - np.roll(c, 1, axis=1), axis=2).max(1)
        frames = triangle_frames(c)
        rgb = FACE_SKIN if name == "face" else SKIN
        bound.append(dict(
            tri=np.repeat(np.arange(T) + tri_offset, 6),
            bary=np.tile(BOUND_BARYCENTRICS, (T, 1)),
            pos=np.einsum("sk,tkc->tsc", BOUND_BARYCENTRICS, c).reshape(-1, 3),
            q=np.repeat(quat_from_rotmat(frames), 6, axis=0),
            scale=np.repeat(np.stack([extent / 6, extent / 6, np.zeros(T)], 1), 6, axis=0),
            rgb=np.tile(rgb, (6 * T, 1)),
        ))
        tri_offset += T
    cat = {k: np.concatenate([b_[k] for b_ in bound]) for k in bound[0]}
    part_meshes.append(part_mesh(BODY_PART, verts, faces, W, exprdirs, shapedirs, posedirs, np.arange(len(verts)),
                                 np.arange(len(faces))))

    # The 89 vertex/landmark joints, skinned like their nearest vertex.
    kp = joints144[len(SMPLX_JOINT_NAMES):]
    near = np.argmin(((kp[:, None, :] - verts[None]) ** 2).sum(-1), axis=1)
    kidx, kw = top_k(W[near], FREE_INFLUENCES)

    bind = np.tile(np.eye(4), (len(rest), 1, 1))
    bind[:, :3, 3] = rest
    meta = dict(model.meta)
    asset = AvatarAsset(
        skeleton=Skeleton(
            joint_names=SMPLX_JOINT_NAMES, parents=SMPLX_PARENTS.astype(np.int32), rest_joints=rest.astype(np.float32),
            bind_transforms=bind, keypoints=kp.astype(np.float32), keypoint_joint_indices=kidx,
            keypoint_joint_weights=kw,
            joint_shapedirs=joint_shapedirs(model).astype(np.float32)),
        free=FreeGaussians(
            positions=pos.astype(np.float32), orientations=free_q.astype(np.float32),
            scales=free_scales.astype(np.float32), opacities=np.full(num_free, 0.9, np.float32),
            sh=rgb_to_sh0(free_rgb), joint_indices=fidx, joint_weights=fw,
            body_triangles=np.flatnonzero(~part_faces)[tid].astype(np.int32), body_barycentrics=bary.astype(np.float32)),
        bound=BoundGaussians(
            positions=cat["pos"].astype(np.float32), orientations=cat["q"].astype(np.float32),
            scales=cat["scale"].astype(np.float32), opacities=np.ones(len(cat["pos"]), np.float32),
            sh=rgb_to_sh0(cat["rgb"]), triangles=cat["tri"].astype(np.int32),
            barycentrics=cat["bary"].astype(np.float32)),
        parts=tuple(part_meshes),
        expression_names=_expression_names(meta, E), graphs=graphs or {},
        sh_degree=0, prompt=prompt, body_model=str(meta.get("name", "")),
        body_model_is_free=not bool(meta.get("is_smplx", False)), body_source=str(meta.get("source", "")),
        betas=np.zeros(0, np.float32) if betas is None else np.asarray(betas, np.float32).reshape(-1),
        shape_names=tuple(f"shape{s:03d}" for s in range(S)),
    )
    if not graphs:
        from dwg.export.skinning import default_graphs
        asset.graphs = default_graphs()
    return asset

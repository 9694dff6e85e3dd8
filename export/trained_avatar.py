"""A trained avatar (Stage II's H3GA) as an ``AvatarAsset``: ``dwg-export --run RUN`` writes it.

- Canonical space is Stage I's (A-pose, pelvis at the origin): the skeleton's bind transforms are the
  canonical joint transforms (the inverses of H3GA's ``bind_inverse``), rest joints the zero-pose ones.
- Free Gaussians: the trained canonical positions, unit orientations and scales, the smoothed LBS
  weights (the model keeps FREE_INFLUENCES per Gaussian, so the top-K cut changes nothing).
- Mesh-bound Gaussians: on the part meshes' canonical vertices (the hands with the learnt hand betas),
  at their learnt barycentrics, flat, with their learnt in-plane scales; the part meshes keep their
  exact LBS weights and the body model's expression, shape and pose-corrective blend shapes turned
  into canonical space (``dwg.train.avatar.h3ga.canonical_directions``; the shape ones also make up
  for how the graph moves turned bind frames, ``canonical_shapedirs``); their points are the
  canonical vertices less the canonical pose's own correctives, so the skinning graph, which adds
  posedirs @ f(pose), poses them as H3GA does (``H3GA.part_correctives``). The whole canonical body
  mesh rides along as the ``Body`` part (same treatment), and each free Gaussian is bound to its
  nearest Body triangle, so shape editing moves it with the surface.
- Colours and opacities of both kinds are baked: the field's colour head (sigmoid) at each Gaussian's
  canonical position, computed by the torch module (``H3GA.appearance``), stored as degree-0 SH; any USD
  or PLY viewer shows the trained appearance. Bound Gaussians are stored on the part meshes' points:
  on a body with pose correctives these sit the canonical pose's correctives away from where
  H3GA queried their colours; posed, the graph puts them back.
- Graphs: ``skinning``, ``free_skinning``, ``bound_skinning`` (``dwg.export.skinning``), ``nrdeform`` and
  ``field`` (``dwg.export.trained_graphs``).
- The 89 non-kinematic SMPL-X outputs ride along as keypoints skinned like their nearest canonical vertex.
"""
from __future__ import annotations

import numpy as np
import torch

from dwg.runtime.rotations import quat_from_rotmat, triangle_frames
from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from dwg.train.avatar.h3ga import canonical_directions
from dwg.train.avatar.nearest import nearest_triangles
from dwg.usd import BODY_PART, FREE_INFLUENCES, AvatarAsset, BoundGaussians, FreeGaussians, Skeleton

from .template_avatar import PART_PRIMS, _expression_names, joint_shapedirs, part_mesh, rgb_to_sh0, top_k


def canonical_shapedirs(body, bind_inverse: torch.Tensor) -> np.ndarray:
    """The body's shape blend shapes (V, 3, S) as canonical-space offsets for the skinning graph.

    The graph reshapes the skeleton by moving each bind translation by its zero-pose joint shift dJ_j
    (``posing.shaped_skeleton``), which in a turned bind frame B_j = [R_j | t_j] shifts a vertex's
    joint-local coordinates by R_j^T dJ_j instead of dJ_j. A vertex offset o_v = M_v S_v + sum_j w_vj
    (I - R_j) dJ_j per unit (M_v = ``canonical_directions``) makes that up, so a reshaped canonical
    vertex lands where the body model's own forward puts it (exactly where a vertex's joints share one
    bind rotation, which is the case on the hands); on a zero-pose canonical space (R = I) it is S_v."""
    W = body.lbs_weights.double()
    R = bind_inverse[:, :3, :3].double().transpose(1, 2)
    dJ = torch.as_tensor(joint_shapedirs(body))  # (J, 3, S)
    lag = torch.einsum("vj,jrc,jcs->vrs", W, torch.eye(3, dtype=torch.float64) - R, dJ)
    return (canonical_directions(W, bind_inverse, body.shapedirs) + lag).numpy()


@torch.no_grad()
def baked_appearance(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(canonical positions (G, 3), colours (G, 3), opacities (G,)) of free then bound Gaussians."""
    _, canon = model.canonical_part_vertices(torch.zeros(1, model.body.num_expression))
    pos = torch.cat([model.free_positions, model.bound.canonical_positions(canon)])
    opacity, colour = model.appearance(pos)
    return pos.numpy().astype(np.float32), colour.numpy().astype(np.float32), opacity.numpy().astype(np.float32)


@torch.no_grad()
def trained_avatar(model, prompt: str = "", half_field: bool = False, graphs: dict | None = None) -> AvatarAsset:
    """The AvatarAsset of a trained H3GA ``model`` (eval mode, on the CPU; its body attached)."""
    body = model.body
    N = model.num_free
    _, canon_parts = model.canonical_part_vertices(torch.zeros(1, model.body.num_expression))
    canon_parts = canon_parts.double().numpy()
    pos, colour, opacity = baked_appearance(model)

    W = model.free_weights.double().numpy()
    fidx, fw = top_k(W, FREE_INFLUENCES)
    q = model.free_quats / model.free_quats.norm(dim=-1, keepdim=True)

    # Skeleton pose of the canonical space and the canonical body mesh (the Body part, the free
    # Gaussians' binding points); keypoints at their canonical places.
    out = body(body_pose=model.canonical_pose[None], transl=model.canonical_transl[None])
    verts = out.vertices[0].double().numpy()

    # Part meshes, in H3GA's part order (its bound triangles index their concatenation), then the Body.
    # Blend shapes in canonical space; points without the canonical pose's correctives (module docstring).
    faces = body.faces.numpy().astype(np.int64)
    Wb = body.lbs_weights.double().numpy()
    to_canonical = lambda dirs: canonical_directions(body.lbs_weights, model.bind_inverse, dirs).numpy()  # noqa: E731
    exprdirs, shapedirs = to_canonical(body.exprdirs), canonical_shapedirs(body, model.bind_inverse)  # (V, 3, E|S)
    posedirs = to_canonical(body.posedirs)  # (V, 3, 9 (J - 1))
    canonical_correctives = np.einsum("vrc,c->vr", posedirs, model.canonical_feature[0].double().numpy())
    surface = verts.copy()  # the canonical surface, with the hands' learnt betas
    offset = 0
    for name in model.parts:
        vid = np.asarray(body.parts.vertex_ids[name], np.int64)
        surface[vid] = canon_parts[offset:offset + len(vid)]
        offset += len(vid)
    body_points = surface - canonical_correctives
    parts = [part_mesh(PART_PRIMS[name], body_points, faces, Wb, exprdirs, shapedirs, posedirs,
                       np.asarray(body.parts.vertex_ids[name], np.int64), np.asarray(body.parts.face_ids[name], np.int64))
             for name in model.parts]
    parts.append(part_mesh(BODY_PART, body_points, faces, Wb, exprdirs, shapedirs, posedirs,
                           np.arange(len(verts)), np.arange(len(faces))))
    near_free = nearest_triangles(surface, faces, pos[:N])
    b = model.bound
    # On the part meshes' points (less the canonical correctives, which the skinning graph adds back
    # at the canonical pose): the positions, and the triangle frames the graph turns them with.
    part_points = body_points[model.part_vertex_ids.numpy()]
    tris = part_points[b.triangles.numpy()]  # (T, 3, 3)
    bound_q = quat_from_rotmat(triangle_frames(tris))[b.triangle_index.numpy()]
    bound_pos = np.einsum("mk,mkc->mc", b.barycentrics().double().numpy(), tris[b.triangle_index.numpy()])
    bound_scales = b.scales(torch.as_tensor(canon_parts)).numpy()

    # Skeleton: canonical bind transforms; keypoints at their canonical places.
    bind = np.linalg.inv(model.bind_inverse.double().numpy())
    kp = out.joints[0, len(SMPLX_JOINT_NAMES):].double().numpy()
    near = np.argmin(((kp[:, None, :] - verts[None]) ** 2).sum(-1), axis=1)
    kidx, kw = top_k(Wb[near], FREE_INFLUENCES)
    E = exprdirs.shape[2]
    meta = dict(body.meta)
    M = model.num_bound
    asset = AvatarAsset(
        skeleton=Skeleton(joint_names=SMPLX_JOINT_NAMES, parents=SMPLX_PARENTS.astype(np.int32),
                          rest_joints=model.rest_joints.numpy().astype(np.float32), bind_transforms=bind,
                          keypoints=kp.astype(np.float32), keypoint_joint_indices=kidx, keypoint_joint_weights=kw,
                          joint_shapedirs=joint_shapedirs(body).astype(np.float32)),
        free=FreeGaussians(positions=pos[:N], orientations=q.numpy().astype(np.float32),
                           scales=model.free_log_scales.exp().numpy().astype(np.float32), opacities=opacity[:N],
                           sh=rgb_to_sh0(colour[:N]), joint_indices=fidx, joint_weights=fw,
                           body_triangles=near_free.triangle.astype(np.int32),
                           body_barycentrics=near_free.barycentrics.astype(np.float32)),
        bound=BoundGaussians(positions=bound_pos.astype(np.float32), orientations=bound_q.astype(np.float32),
                             scales=bound_scales.astype(np.float32), opacities=opacity[N:], sh=rgb_to_sh0(colour[N:]),
                             triangles=b.triangle_index.numpy().astype(np.int32),
                             barycentrics=b.barycentrics().numpy().astype(np.float32)),
        parts=tuple(parts), expression_names=_expression_names(meta, E), graphs=graphs or {},
        sh_degree=0, prompt=prompt, body_model=str(meta.get("name", "")),
        body_model_is_free=not bool(meta.get("is_smplx", False)), body_source=str(meta.get("source", "")),
        betas=np.zeros(0, np.float32), shape_names=tuple(f"shape{s:03d}" for s in range(shapedirs.shape[2])))
    assert M == len(asset.bound)
    if not graphs:
        from dwg.export.skinning import export_bound_skinning, export_free_skinning, export_skinning
        from dwg.export.trained_graphs import export_field, export_nrdeform
        from dwg.runtime.graphs import GRAPH_INTERFACES
        from dwg.usd import GraphRecord

        onnx = {"skinning": export_skinning(), "free_skinning": export_free_skinning(),
                "bound_skinning": export_bound_skinning(), "nrdeform": export_nrdeform(model.nrdeform),
                "field": export_field(model, half=half_field)}
        asset.graphs = {name: GraphRecord(b, GRAPH_INTERFACES[name]) for name, b in onnx.items()}
    return asset


def export_run(run, body=None, half_field: bool = False) -> AvatarAsset:
    """The asset of a Stage II run directory (``body``: default the model field.pt records)."""
    from dwg.train.avatar.io import load_avatar, read_avatar_file

    if body is None:
        from dwg.train.body import load_body_model

        body = load_body_model(read_avatar_file(run)["body"].get("path") or None)
    model, data = load_avatar(run, body)
    return trained_avatar(model, str(data["config"].get("prompt", "")), half_field)

"""The free body's build, step by step (see the package docstring for the steps)."""
from __future__ import annotations

import json
import time

import numpy as np

from dwg.runtime.smplx_tables import NUM_JOINTS, SMPLX_EXTRA_JOINTS, SMPLX_JOINT_NAMES, SMPLX_PARENTS

from .anny_model import AnnyModel, FreeBodyBuildError
from .landmarks import contour_vertices, extra_vertex_targets, face_landmarks
from .mesh_queries import connected_components, vertex_adjacency_faces, visible_vertices
from .recipe import (ANNY_VERSION, JOINT_BONES, JOINT_PART, NUM_EXPR, NUM_SHAPE, PELVIS_AT, PHENOTYPES, SHAPE_ORDER,
                     SHAPE_STEP)
from .regressor import joint_regressor
from .rig import bone_fk, joint_positions, native_agreement, skin_vertices, to_smplx, tpose_rotations


def build(log=print, anny_cache_dir=None):
    """Build the free body; returns (npz arrays dict, segmentation dict, FLAME-style face ids).

    anny_cache_dir: Anny's model-data cache (default: $ANNY_CACHE_DIR, else Anny's own default).
    """
    t0 = time.time()
    anny = AnnyModel(anny_cache_dir)
    ix = {b: i for i, b in enumerate(anny.bones)}
    V0, H0 = anny.rest(PHENOTYPES)
    local = tpose_rotations(anny, H0)

    def posed(V, H):
        G, t = bone_fk(anny.parents, H, local)
        verts = skin_vertices(anny.weights, G, t, V)
        heads = np.einsum("bij,bj->bi", G, H) + t
        return to_smplx(verts), to_smplx(joint_positions(heads, ix))

    v, J = posed(V0, H0)
    # Our kinematics must be Anny's: its own forward pass with the same rotations ("local-ref"
    # deltas; the root's delta is its world pose, hence its head as translation).
    native = to_smplx(anny.posed_vertices(local, H0[0]))
    err = np.abs(native - v).max()
    if err > 1e-8:
        raise FreeBodyBuildError(f"T-pose differs from Anny's own skinning by {err:.1e} m: "
                                 f"use anny=={ANNY_VERSION}")
    offset = PELVIS_AT - J[0]
    v, J = v + offset, J + offset
    nV = len(v)
    log(f"anny rest and T-pose: {time.time() - t0:.1f} s, V={nV}, F={len(anny.faces)}, "
        f"agrees with Anny's own skinning to {err:.1e} m")

    shape_v, shape_j = [], []
    for name in SHAPE_ORDER:
        p0 = PHENOTYPES[name]
        h = min(SHAPE_STEP, p0, 1.0 - p0)
        res = []
        for s in (+1, -1):
            ph = dict(PHENOTYPES)
            ph[name] = p0 + s * h
            res.append(posed(*anny.rest(ph)))
        shape_v.append((res[0][0] - res[1][0]) / (2 * h) * SHAPE_STEP)
        shape_j.append((res[0][1] - res[1][1]) / (2 * h) * SHAPE_STEP)
    expr_v = []
    for name in anny.actions:
        va, ja = posed(*anny.rest(PHENOTYPES, {name: 1.0}))
        expr_v.append(va + offset - v)
        if np.abs(ja + offset - J).max() > 1e-6:
            log(f"  facial action {name} moves joints by {np.abs(ja + offset - J).max():.2e} m")
    log(f"blend shapes: {time.time() - t0:.1f} s")

    Wj = np.zeros((nV, NUM_JOINTS))
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        for b in JOINT_BONES[name]:
            Wj[:, j] += anny.weights[:, ix[b]]
    assert np.allclose(Wj.sum(1), 1.0), "every Anny bone must map onto a SMPL-X joint"

    G_t, t_t = bone_fk(anny.parents, H0, local)
    e = native_agreement(anny, V0, G_t, t_t, offset, v, Wj, J, ix)
    log(f"SMPL-X LBS vs native Anny, random poses (0.3 rad): mean {e.mean() * 1e3:.1f} mm, "
        f"99% {np.percentile(e, 99) * 1e3:.1f} mm, max {e.max() * 1e3:.1f} mm")

    moved_by_expr = np.max([np.linalg.norm(e, axis=1) for e in expr_v], 0) > 1e-7
    Jreg = joint_regressor(v, J, shape_j, shape_v, moved_by_expr)
    errs = np.stack([np.linalg.norm(Jreg @ sv - sj, axis=1) for sv, sj in zip(shape_v, shape_j)])
    shape_err = errs.max()
    d_w, j_w = np.unravel_index(np.argmax(errs), errs.shape)
    log(f"  worst shape-following joint: {SMPLX_JOINT_NAMES[j_w]} under {SHAPE_ORDER[d_w]} "
        f"(joint moves {np.linalg.norm(shape_j[d_w][j_w]) * 1e3:.1f} mm per unit); per joint max "
        + " ".join(f"{e * 1e3:.0f}" for e in errs.max(0)))
    log(f"J_regressor: max error {np.abs(Jreg @ v - J).max():.1e} m at rest, {shape_err * 1e3:.1f} mm per "
        f"shape unit, weights in [{Jreg.min():.3f}, {Jreg.max():.3f}]; {time.time() - t0:.1f} s")

    comp = connected_components(anny.faces, nV)
    sizes = np.bincount(comp)
    body_comp = int(np.argmax(sizes))
    part = np.argmax(Wj, 1)
    names = np.array(SMPLX_JOINT_NAMES)
    eye_l = (names[part] == "left_eye") & (comp != body_comp)
    eye_r = (names[part] == "right_eye") & (comp != body_comp)
    skin = comp == body_comp
    head_skin = skin & np.isin(names[part], ["head", "jaw"])
    targets = extra_vertex_targets(v, anny.weights, anny.bones, Wj, head_skin, (eye_l, eye_r))

    eyes_c = np.stack([v[eye_l].mean(0), v[eye_r].mean(0)])
    eye_r_m = float(np.linalg.norm(v[eye_l] - eyes_c[0], axis=1).max())
    lmk_f, lmk_b, _ = face_landmarks(v, anny.faces, skin, eyes_c, eye_r_m, np.nonzero(head_skin)[0])
    ear_z = v[targets["left_ear"], 2]
    # The jaw line runs in front of the ears: what sticks out (|x| > 6.6 cm) within 5.5 cm of the
    # ear vertices is left out.
    ear_dist = np.minimum(np.linalg.norm(v - v[targets["left_ear"]], axis=1),
                          np.linalg.norm(v - v[targets["right_ear"]], axis=1))
    head_front = head_skin & (v[:, 2] > ear_z + 0.02) & ((ear_dist > 0.055) | (np.abs(v[:, 0]) < 0.066))
    nose_tip = v[targets["nose"]]
    contour_centre = np.array([0.0, 0.5 * (eyes_c[0, 1] + nose_tip[1]), J[SMPLX_JOINT_NAMES.index("head"), 2]])
    face_of, corner = vertex_adjacency_faces(anny.faces, nV)
    dyn_f = np.zeros((79, 17), np.int64)
    dyn_b = np.zeros((79, 17, 3))
    for k in range(79):
        # smplx's bins: k in 0..39 is angle k, 40..78 is angle 39 - k (degrees, minus the neck's yaw).
        angle = k if k <= 39 else 39 - k
        ids = contour_vertices(v, head_front, contour_centre, -angle)
        dyn_f[k] = face_of[ids]
        dyn_b[k, np.arange(17), corner[ids]] = 1.0
    log(f"landmarks: {time.time() - t0:.1f} s")

    # Vertex order: swap each hard-coded SMPL-X id into place (perm[new] = old).
    perm = np.arange(nV)
    where = np.arange(nV)  # where[old] = new
    for (name, slot), old in zip(SMPLX_EXTRA_JOINTS, [targets[n] for n, _ in SMPLX_EXTRA_JOINTS]):
        pos = where[old]
        moved = perm[slot]
        perm[slot], perm[pos] = old, moved
        where[old], where[moved] = slot, pos
    faces = where[anny.faces]

    shapedirs = np.zeros((nV, 3, NUM_SHAPE + NUM_EXPR))
    for k, d in enumerate(shape_v):
        shapedirs[:, :, k] = d[perm]
    for k, d in enumerate(expr_v):
        shapedirs[:, :, NUM_SHAPE + k] = d[perm]
    f32 = np.float32
    arrays = {
        "v_template": v[perm].astype(f32),
        "f": faces.astype(np.int64),
        "shapedirs": shapedirs.astype(f32),
        "posedirs": np.zeros((nV, 3, 486), f32),
        "J_regressor": Jreg[:, perm].astype(f32),
        "weights": Wj[perm].astype(f32),
        "kintree_table": np.stack([SMPLX_PARENTS, np.arange(NUM_JOINTS)]).astype(np.int64),
        "hands_componentsl": np.eye(45, dtype=f32),
        "hands_componentsr": np.eye(45, dtype=f32),
        "hands_meanl": np.zeros(45, f32),
        "hands_meanr": np.zeros(45, f32),
        "lmk_faces_idx": lmk_f.astype(np.int64),
        "lmk_bary_coords": lmk_b.astype(f32),
        "dynamic_lmk_faces_idx": dyn_f,
        "dynamic_lmk_bary_coords": dyn_b.astype(f32),
        "dwg_meta": np.array(json.dumps({
            "name": "freebody", "source": "free body, from Anny/MakeHuman CC0", "is_smplx": False,
            "builder": "dwg.train.body.freebody", "anny_version": anny.version,
            "phenotypes": PHENOTYPES, "shape_order": list(SHAPE_ORDER), "shape_step": SHAPE_STEP,
            "expression_names": anny.actions, "pelvis_at": PELVIS_AT.tolist(),
            "posedirs": "zero (no pose correctives)", "hand_pca": "identity, zero mean",
        }, sort_keys=True)),
    }

    new_part = part[perm]
    seg = {}
    for j, name in enumerate(SMPLX_JOINT_NAMES):
        seg.setdefault(JOINT_PART[name], [])
        seg[JOINT_PART[name]] += np.nonzero(new_part == j)[0].tolist()
    seg["eyeballs"] = np.nonzero(np.isin(new_part, [SMPLX_JOINT_NAMES.index("left_eye"),
                                                    SMPLX_JOINT_NAMES.index("right_eye")]))[0].tolist()
    seg = {k: sorted(seg[k]) for k in sorted(seg)}
    # Face region (like SMPL-X__FLAME_vertex_ids.npy with FLAME's face mask applied).
    # Seen from the front or turned up to 60 degrees either way: the mouth cavity and the eye
    # sockets behind the lids are left out.
    head_c = J[SMPLX_JOINT_NAMES.index("head")]
    seen = np.zeros(nV, bool)
    for yaw in (-60, -30, 0, 30, 60):
        a = np.radians(yaw)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        seen |= visible_vertices((v - head_c) @ R.T, anny.faces, np.array([0.0, 0.04, 0.0]), 0.13)
    # Chin to hairline (~7 cm above the eyes), in front of the ears, the ears left out.
    ears = (ear_dist < 0.055) & (np.abs(v[:, 0]) > 0.066)
    face = (head_skin & seen & ~ears & (v[:, 2] > ear_z + 0.005) & (v[:, 1] > nose_tip[1] - 0.09)
            & (v[:, 1] < eyes_c[0, 1] + 0.07))
    flame_ids = np.sort(where[np.nonzero(face)[0]]).astype(np.int64)
    log(f"built in {time.time() - t0:.1f} s")
    return arrays, seg, flame_ids

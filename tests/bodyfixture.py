"""Random synthetic body models in the SMPL-X npz format, for tests.

Nothing here looks like a person: the point is that every array is random and nonzero (shape,
expression and pose blend shapes, skinning weights, joint regressor, landmarks, dynamic contour) so a
forward pass compared with the smplx package exercises every term. The kinematic tree is SMPL-X's
and there are >= 9930 vertices because smplx hard-codes vertex ids up to 9929.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from dwg.runtime import smplx_tables

J = smplx_tables.NUM_JOINTS
SYNTHETIC_META = {"name": "synthetic", "source": "tests/bodyfixture.py (random)", "is_smplx": False}

# Contiguous vertex ranges used as parts, so some local triangles fall fully inside them.
PART_RANGES = {"leftHand": (1000, 1400), "leftHandIndex1": (1400, 1500),
               "rightHand": (2000, 2400), "rightHandIndex1": (2400, 2500),
               "head": (3000, 4000), "spine": (4000, 4100)}
FLAME_RANGE = (3000, 3800)


def synthetic_arrays(seed: int = 0, num_vertices: int = 10000, shape_columns: int = 400,
                     num_faces: Optional[int] = None) -> dict:
    rng = np.random.default_rng(seed)
    V = num_vertices
    F = num_faces or 2 * V
    v_template = rng.uniform(-0.5, 0.5, (V, 3)) * np.array([0.6, 1.7, 0.3])
    # Half the triangles join neighbouring ids (so parts built from id ranges own triangles).
    start = rng.integers(0, V - 2, F // 2)
    local = np.stack([start, start + 1, start + 2], 1)
    rand = np.stack([rng.choice(V, 3, replace=False) for _ in range(F - F // 2)])
    faces = np.concatenate([local, rand]).astype(np.uint32)

    # Joint regressor: each joint a convex mix of 30 random vertices, like SMPL-X's sparse rows.
    J_regressor = np.zeros((J, V))
    for j in range(J):
        ids = rng.choice(V, 30, replace=False)
        J_regressor[j, ids] = rng.dirichlet(np.ones(30))
    # Skinning: each vertex mixes 4 random joints.
    weights = np.zeros((V, J))
    np.add.at(weights, (np.arange(V)[:, None], rng.integers(0, J, (V, 4))), rng.dirichlet(np.ones(4), V))
    kintree = np.stack([smplx_tables.SMPLX_PARENTS, np.arange(J)]).astype(np.int64)
    kintree[0, 0] = 2 ** 32 - 1  # as in the SMPL-X release

    comps = np.linalg.qr(rng.normal(size=(45, 45)))[0]
    return {
        "v_template": v_template.astype(np.float32),
        "f": faces,
        "shapedirs": (0.01 * rng.normal(size=(V, 3, shape_columns))).astype(np.float32),
        "posedirs": (0.01 * rng.normal(size=(V, 3, (J - 1) * 9))).astype(np.float32),
        "J_regressor": J_regressor.astype(np.float32),
        "weights": weights.astype(np.float32),
        "kintree_table": kintree,
        "hands_componentsl": comps.astype(np.float32),
        "hands_componentsr": comps[::-1].copy().astype(np.float32),
        "hands_meanl": (0.1 * rng.normal(size=45)).astype(np.float32),
        "hands_meanr": (0.1 * rng.normal(size=45)).astype(np.float32),
        "lmk_faces_idx": rng.integers(0, F, smplx_tables.NUM_LANDMARKS).astype(np.uint32),
        "lmk_bary_coords": rng.dirichlet(np.ones(3), smplx_tables.NUM_LANDMARKS).astype(np.float32),
        "dynamic_lmk_faces_idx": rng.integers(0, F, (79, smplx_tables.NUM_CONTOUR)).astype(np.uint32),
        "dynamic_lmk_bary_coords": rng.dirichlet(np.ones(3), (79, smplx_tables.NUM_CONTOUR)).astype(np.float32),
    }


def write_synthetic_body(path, seed: int = 0, meta: Optional[dict] = SYNTHETIC_META, parts: bool = True,
                         overrides: Optional[dict] = None, drop=(), **kw) -> Path:
    """Write a synthetic model npz at `path` (and, with parts, the two part files next to it,
    named as in the SMPL-X downloads). `overrides` replace arrays, `drop` removes keys,
    meta=None leaves out `dwg_meta` (the file then reads as SMPL-X)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = synthetic_arrays(seed, **kw)
    arrays.update(overrides or {})
    for k in drop:
        arrays.pop(k)
    if meta is not None:
        arrays["dwg_meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    if parts:
        write_part_files(path.parent)
    return path


def write_part_files(folder, prefix: str = "smplx") -> None:
    folder = Path(folder)
    seg = {name: list(range(a, b)) for name, (a, b) in PART_RANGES.items()}
    (folder / f"{prefix}_vert_segmentation.json").write_text(json.dumps(seg))
    np.save(folder / ("SMPL-X__FLAME_vertex_ids.npy" if prefix == "smplx" else f"{prefix}_FLAME_vertex_ids.npy"),
            np.arange(*FLAME_RANGE, dtype=np.int64))

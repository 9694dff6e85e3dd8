"""Body parts that Stage II binds mesh Gaussians to: both hands and the face.

Hands come from the per-vertex segmentation file (SMPL-X's smplx_vert_segmentation.json, or the
free body's freebody_vert_segmentation.json): a JSON object {part name: [vertex ids]}; the left hand
is leftHand + leftHandIndex1, the right hand rightHand + rightHandIndex1. The face is the set of
vertices the FLAME head shares with SMPL-X (SMPL-X__FLAME_vertex_ids.npy, or the free body's
freebody_FLAME_vertex_ids.npy): a 1-D integer array of SMPL-X vertex ids. A part's triangles are those
whose three vertices all lie in the part (as the authors' code picks the triangles it binds Gaussians to).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict

import numpy as np

from dwg.usd.errors import DwgError

PART_NAMES = ("left_hand", "right_hand", "face")
HAND_SEGMENTS = {
    "left_hand": ("leftHand", "leftHandIndex1"),
    "right_hand": ("rightHand", "rightHandIndex1"),
}


class PartFileError(DwgError):
    """A part file is missing or malformed (the loader rewraps it as BodyModelError)."""


@dataclass(frozen=True)
class BodyParts:
    """vertex_ids[name]: sorted unique vertex ids (int64); face_ids[name]: sorted ids of the
    triangles lying fully inside the part (int64), for name in PART_NAMES."""

    vertex_ids: Dict[str, np.ndarray]
    face_ids: Dict[str, np.ndarray]

    @property
    def names(self):
        return tuple(self.vertex_ids)

    def vertex_mask(self, name: str, num_vertices: int) -> np.ndarray:
        mask = np.zeros(num_vertices, dtype=bool)
        mask[self.vertex_ids[name]] = True
        return mask

    @classmethod
    def from_vertex_sets(cls, vertex_ids: Dict[str, np.ndarray], faces: np.ndarray,
                         num_vertices: int) -> "BodyParts":
        faces = np.asarray(faces, dtype=np.int64)
        verts, tris = {}, {}
        for name, ids in vertex_ids.items():
            ids = np.unique(np.asarray(ids, dtype=np.int64))
            mask = np.zeros(num_vertices, dtype=bool)
            mask[ids] = True
            verts[name] = ids
            tris[name] = np.flatnonzero(mask[faces].all(axis=1)).astype(np.int64)
        return cls(vertex_ids=verts, face_ids=tris)

    @classmethod
    def from_files(cls, segmentation_path, flame_ids_path, faces: np.ndarray,
                   num_vertices: int) -> "BodyParts":
        segmentation_path, flame_ids_path = Path(segmentation_path), Path(flame_ids_path)
        try:
            segmentation = json.loads(segmentation_path.read_text())
        except (OSError, ValueError) as e:
            raise PartFileError(f"{segmentation_path}: cannot read the vertex segmentation JSON ({e})") from None
        if not isinstance(segmentation, dict):
            raise PartFileError(f"{segmentation_path}: expected a JSON object {{part name: [vertex ids]}}")
        sets = {}
        for name, segments in HAND_SEGMENTS.items():
            missing = [s for s in segments if s not in segmentation]
            if missing:
                raise PartFileError(f"{segmentation_path}: missing part(s) {', '.join(missing)} "
                                    f"(needs {', '.join(segments)} for {name})")
            sets[name] = np.concatenate([_ids(segmentation[s], f"{segmentation_path}[{s!r}]", num_vertices)
                                         for s in segments])
        try:
            flame = np.load(flame_ids_path, allow_pickle=False)
        except (OSError, ValueError) as e:
            raise PartFileError(f"{flame_ids_path}: cannot read the FLAME vertex ids ({e})") from None
        if flame.ndim != 1:
            raise PartFileError(f"{flame_ids_path}: expected a 1-D array of vertex ids, found shape {flame.shape}")
        sets["face"] = _ids(flame, str(flame_ids_path), num_vertices)
        return cls.from_vertex_sets(sets, faces, num_vertices)


def _ids(values, where: str, num_vertices: int) -> np.ndarray:
    ids = np.asarray(values)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
        raise PartFileError(f"{where}: expected a non-empty list of integer vertex ids")
    if ids.min() < 0 or ids.max() >= num_vertices:
        raise PartFileError(f"{where}: vertex ids must lie in [0, {num_vertices}), "
                            f"found {ids.min()}..{ids.max()}")
    return ids.astype(np.int64)

"""Body parts that Stage II binds mesh Gaussians to: both hands and the face.

Hands come from the per-vertex segmentation file (SMPL-X's smplx_vert_segmentation.json, or the
free body's freebody_vert_segmentation.json): a JSON object {part name: [vertex ids]}; the left hand
is leftHand + leftHandIndex1, the right hand rightHand + rightHandIndex1.

The face is FLAME's 'face' region only, as the authors bind and constrain it: SMPL-X's
SMPL-X__FLAME_vertex_ids.npy (from smplx_mano_flame_correspondences.zip on the SMPL-X site) holds
one SMPL-X vertex id per FLAME vertex (5023), which also covers the scalp, ears, eyeballs and neck
(binding those would give a bald, mesh-bound head), so the face part is those ids picked by the
'face' entry of FLAME_masks.pkl (FLAME's "vertex masks" download, https://flame.is.tue.mpg.de: a
latin1 pickle of a dict {region: FLAME vertex ids}), read by ``dwg.runtime.readers.safepickle``,
which never runs code from a file. An ids file of any other length is the face region itself (the
free body's freebody_FLAME_vertex_ids.npy is built that way) and needs no mask.

A part's triangles are those whose three vertices all lie in the part (as the authors' code picks
the triangles it binds Gaussians to).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Dict

import numpy as np

from dwg.usd.errors import DwgError

PART_NAMES = ("left_hand", "right_hand", "face")
FLAME_NUM_VERTICES = 5023
FLAME_MASKS_NAME = "FLAME_masks.pkl"
FLAME_URL = "https://flame.is.tue.mpg.de"
MAX_MASK_BYTES = 16 << 20  # the real file is ~0.3 MB
HAND_SEGMENTS = {
    "left_hand": ("leftHand", "leftHandIndex1"),
    "right_hand": ("rightHand", "rightHandIndex1"),
}


class PartFileError(DwgError):
    """A part file is missing or malformed (the loader rewraps it as BodyModelError)."""


class FaceMaskMissing(PartFileError):
    """A full FLAME correspondence without FLAME_masks.pkl beside it (the loader defers it until the
    parts are needed, like missing part files)."""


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
                   num_vertices: int, flame_masks_path=None) -> "BodyParts":
        """The parts from the segmentation JSON and the FLAME ids file; ``flame_masks_path``
        (FLAME_masks.pkl) is needed when the ids file maps all 5023 FLAME vertices."""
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
        ids = _ids(flame, str(flame_ids_path), num_vertices)
        if len(ids) == FLAME_NUM_VERTICES:
            if flame_masks_path is None:
                raise FaceMaskMissing(
                    f"{flame_ids_path}: maps all {FLAME_NUM_VERTICES} FLAME vertices (scalp, ears and neck too), "
                    f"but the face part is FLAME's 'face' region: put {FLAME_MASKS_NAME} (FLAME vertex masks, "
                    f"{FLAME_URL}) next to it")
            ids = ids[face_mask(flame_masks_path)]
        sets["face"] = ids
        return cls.from_vertex_sets(sets, faces, num_vertices)


def face_mask(path) -> np.ndarray:
    """The 'face' entry of FLAME_masks.pkl: sorted unique FLAME vertex ids (int64), read without
    running anything from the file (a pickle that names code is refused before it is called)."""
    from dwg.runtime.motion import MotionError
    from dwg.runtime.readers.safepickle import PickleRefused, loads

    path = Path(path)
    fix = f"use {FLAME_MASKS_NAME} as downloaded from {FLAME_URL} (FLAME vertex masks)"
    try:
        size = path.stat().st_size
        if size > MAX_MASK_BYTES:
            raise PartFileError(f"{path}: {size} bytes, over the {MAX_MASK_BYTES} byte limit for FLAME masks; {fix}")
        blob = path.read_bytes()
    except OSError as e:
        raise PartFileError(f"{path}: cannot read the FLAME masks ({e.strerror}); {fix}") from None
    try:
        masks = loads(path, blob)
    except PickleRefused:
        raise PartFileError(f"{path}: the pickle refers to code, not only arrays; refused without running it; "
                            f"{fix}") from None
    except MotionError:
        raise PartFileError(f"{path}: not a readable pickle of FLAME masks; {fix}") from None
    if not isinstance(masks, dict) or "face" not in masks:
        found = ", ".join(sorted(map(str, masks)))[:120] if isinstance(masks, dict) else type(masks).__name__
        raise PartFileError(f"{path}: no 'face' entry (found {found or 'nothing'}); {fix}")
    face = np.asarray(masks["face"])
    if face.ndim != 1 or face.size == 0 or not np.issubdtype(face.dtype, np.integer):
        raise PartFileError(f"{path}: 'face' is not a list of FLAME vertex ids (shape {face.shape}, "
                            f"dtype {face.dtype}); {fix}")
    if face.min() < 0 or face.max() >= FLAME_NUM_VERTICES:
        raise PartFileError(f"{path}: 'face' holds ids {face.min()}..{face.max()}, FLAME has "
                            f"{FLAME_NUM_VERTICES} vertices; {fix}")
    return np.unique(face.astype(np.int64))


def _ids(values, where: str, num_vertices: int) -> np.ndarray:
    ids = np.asarray(values)
    if ids.ndim != 1 or ids.size == 0 or not np.issubdtype(ids.dtype, np.integer):
        raise PartFileError(f"{where}: expected a non-empty list of integer vertex ids")
    if ids.min() < 0 or ids.max() >= num_vertices:
        raise PartFileError(f"{where}: vertex ids must lie in [0, {num_vertices}), "
                            f"found {ids.min()}..{ids.max()}")
    return ids.astype(np.int64)

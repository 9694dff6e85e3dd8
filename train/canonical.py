"""The canonical space both stages work in, and the record of it that Stage I's field carries.

Canonical space: the body model in the A-pose (``dwg.train.poses.a_pose``), moved by
transl = -pelvis so the pelvis sits at the origin (the authors' placement): Stage II's extraction
cube [-1, 1]^3 around the pelvis then covers the feet. ``field.pt`` records the body model it was
trained with (name, SHA-256 of the model file, canonical pose, transl); Stage II and the exporter
refuse a different body with one line, since the field's density only makes sense around that body.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from dwg.usd import DwgError


class BodyMismatch(DwgError):
    """A run's field was trained on another body model than the one given."""


def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def canonical_placement(body) -> tuple[np.ndarray, np.ndarray]:
    """(canonical body pose (63,), transl (3,)) of ``body``: the A-pose, pelvis moved to the origin."""
    from dwg.train.poses import a_pose

    pose = np.asarray(a_pose(), np.float64).reshape(63)
    with torch.no_grad():
        pelvis = body(body_pose=torch.as_tensor(pose, dtype=torch.float32)[None]).joints[0, 0].double().cpu().numpy()
    return pose, -pelvis


def body_record(body, pose, transl) -> dict:
    """What field.pt stores about its body: plain lists and strings (loadable with weights_only)."""
    meta = getattr(body, "meta", {}) or {}
    path = meta.get("path", "")
    return {"name": str(meta.get("name", "")), "path": str(path),
            "sha256": file_sha256(path) if path and Path(path).is_file() else "",
            "canonical_pose": [float(v) for v in np.asarray(pose).reshape(-1)],
            "transl": [float(v) for v in np.asarray(transl).reshape(-1)]}


def check_body(record: dict, body, where) -> None:
    """Raise BodyMismatch (one line naming ``where``) unless ``body`` is the model ``record`` describes."""
    got = body_record(body, record.get("canonical_pose", np.zeros(63)), record.get("transl", np.zeros(3)))
    if record.get("sha256") != got["sha256"] or record.get("name") != got["name"]:
        raise BodyMismatch.at(where, "body", f"the field was trained on body model {record.get('name')!r} "
                              f"(sha256 {str(record.get('sha256'))[:12]}), not {got['name']!r} "
                              f"(sha256 {got['sha256'][:12]}, {got['path']})",
                              f"pass the same model with --smplx {record.get('path') or 'PATH'}")

"""Finding and loading a body model in the SMPL-X npz format (the keys and shapes of the SMPL-X release).

Where the model comes from, first match wins:
1. the `path` argument (an npz file, or a folder: see `find_body_files`);
2. the environment variable DWG_SMPLX_DIR (same forms);
3. the built-in free body, train/body/data/freebody.npz (from Anny/MakeHuman, CC0), which is never
   labelled SMPL-X.

Only the neutral model is looked up in folders; a gendered file works when named directly.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np
import torch

from dwg.runtime import smplx_tables

from .errors import BodyModelError
from .model import BodyModel
from .parts import FLAME_MASKS_NAME, FLAME_URL, BodyParts, FaceMaskMissing, PartFileError

ENV_VAR = "DWG_SMPLX_DIR"
DATA_DIR = Path(__file__).resolve().parent / "data"
FREEBODY_FILES = ("freebody.npz", "freebody_vert_segmentation.json", "freebody_FLAME_vertex_ids.npy")
SMPLX_URL = "https://smpl-x.is.tue.mpg.de"
EXPECTED = (f"expected SMPLX_NEUTRAL.npz (directly, in smplx/ or in models/smplx/) plus "
            f"smplx_vert_segmentation.json and SMPL-X__FLAME_vertex_ids.npy for the hand and face parts "
            f"(with FLAME_masks.pkl from {FLAME_URL} for the face region); "
            f"get them from {SMPLX_URL} (free registration, non-commercial licence)")
MODEL_NAMES = ("SMPLX_NEUTRAL.npz", "freebody.npz")
MODEL_SUBDIRS = (".", "smplx", "models/smplx", "models")
SEGMENTATION_GLOB = "*vert_segmentation.json"
FLAME_IDS_GLOB = "*FLAME_vertex_ids.npy"
FLAME_MASKS_GLOB = "*" + FLAME_MASKS_NAME
MAX_BETAS, MAX_EXPRESSION = 300, 100
NUM_DYNAMIC_ROWS = 79

SMPLX_META = {"name": "SMPL-X", "source": f"SMPL-X (MPI-IS, {SMPLX_URL}), non-commercial licence",
              "is_smplx": True}


@dataclass(frozen=True)
class BodyFiles:
    model: Path
    segmentation: Optional[Path]
    flame_ids: Optional[Path]
    flame_masks: Optional[Path] = None


def add_body_model_argument(parser) -> None:
    """The `--smplx PATH` flag every CLI shares (argparse)."""
    parser.add_argument(
        "--smplx", metavar="PATH", default=None,
        help=f"SMPL-X model: SMPLX_NEUTRAL.npz or the folder it was unpacked into (default: ${ENV_VAR}, "
             f"else the built-in free body)")


def default_body_path() -> Path:
    env = os.environ.get(ENV_VAR, "").strip()
    return Path(env).expanduser() if env else DATA_DIR / FREEBODY_FILES[0]


def _shallowest(root: Path, pattern: str, depth: int = 3) -> Optional[Path]:
    found = []
    for d in range(depth + 1):
        found = sorted(root.glob("/".join(["*"] * d + [pattern])))
        if found:
            return found[0]
    return None


def find_body_files(path) -> BodyFiles:
    """Resolve a model file and its part files.

    `path` is an npz, or a folder holding SMPLX_NEUTRAL.npz (or freebody.npz) directly, in smplx/,
    models/smplx/ or models/. Part files (*vert_segmentation.json, *FLAME_vertex_ids.npy,
    *FLAME_masks.pkl) are looked for next to the model, then in the folders above it up to the one
    given (or two levels for a file), shallowest first; FLAME_masks.pkl also one folder down from
    those (its zip unpacks into FLAME_masks/).
    """
    path = Path(path).expanduser()
    if path.is_dir():
        root = path
        model = next((root / sub / name for name in MODEL_NAMES for sub in MODEL_SUBDIRS
                      if (root / sub / name).is_file()), None)
        if model is None:
            model = _shallowest(root, MODEL_NAMES[0])
        if model is None:
            gendered = sorted({p.name for d in range(4) for p in root.glob("/".join(["*"] * d + ["SMPLX_*"]))})
            hint = f" (found {', '.join(gendered)}: only SMPLX_NEUTRAL.npz is looked up in a folder; name another .npz file directly)" if gendered else ""
            raise BodyModelError(f"{root}: no body model found{hint}; {EXPECTED}")
    elif path.is_file():
        model, root = path, None
    else:
        raise BodyModelError(f"{path}: no such file or folder; {EXPECTED}")
    if model.suffix != ".npz":
        raise BodyModelError(f"{model}: not an .npz file (the .pkl release is not read); {EXPECTED}")
    if root is not None:  # a folder was given: anywhere inside it, shallowest first
        search = [(root, 3)]
    else:  # a file was given: its folder and the two above it
        search = [(model.parent, 0), (model.parent.parent, 0), (model.parent.parent.parent, 0)]
    found = {}
    for key, pattern in (("segmentation", SEGMENTATION_GLOB), ("flame_ids", FLAME_IDS_GLOB),
                         ("flame_masks", FLAME_MASKS_GLOB)):
        deeper = 1 if key == "flame_masks" and root is None else 0
        found[key] = next((p for d, depth in search for p in [_shallowest(d, pattern, depth + deeper)] if p), None)
    return BodyFiles(model=model, **found)


def _expected_shapes(V: int, F: int, K: int, n_pca_l: int, n_pca_r: int):
    J = smplx_tables.NUM_JOINTS
    return {
        "v_template": (V, 3), "f": (F, 3), "shapedirs": (V, 3, K), "posedirs": (V, 3, (J - 1) * 9),
        "J_regressor": (J, V), "weights": (V, J), "kintree_table": (2, J),
        "hands_componentsl": (n_pca_l, 45), "hands_componentsr": (n_pca_r, 45),
        "hands_meanl": (45,), "hands_meanr": (45,),
        "lmk_faces_idx": (smplx_tables.NUM_LANDMARKS,), "lmk_bary_coords": (smplx_tables.NUM_LANDMARKS, 3),
        "dynamic_lmk_faces_idx": (NUM_DYNAMIC_ROWS, smplx_tables.NUM_CONTOUR),
        "dynamic_lmk_bary_coords": (NUM_DYNAMIC_ROWS, smplx_tables.NUM_CONTOUR, 3),
    }


def read_model_arrays(model_path) -> Tuple[dict, dict]:
    """Read and check the npz. Returns (arrays, meta)."""
    model_path = Path(model_path)
    try:
        npz = np.load(model_path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise BodyModelError(f"{model_path}: cannot read as npz ({e}); {EXPECTED}") from None
    with npz:
        keys = set(npz.files)
        required = list(_expected_shapes(0, 0, 0, 0, 0))
        missing = [k for k in required if k not in keys]
        if missing:
            raise BodyModelError(f"{model_path}: missing key(s) {', '.join(missing)}; not an SMPL-X model file; "
                                 f"{EXPECTED}")
        arrays = {}
        for k in required:
            try:
                arrays[k] = np.asarray(npz[k])
            except ValueError as e:  # object arrays (pickled) are refused
                raise BodyModelError(f"{model_path}: key {k!r} cannot be read without pickle ({e})") from None
        meta_raw = npz["dwg_meta"] if "dwg_meta" in keys else None
    V = arrays["v_template"].shape[0] if arrays["v_template"].ndim == 2 else -1
    F = arrays["f"].shape[0] if arrays["f"].ndim == 2 else -1
    K = arrays["shapedirs"].shape[-1]
    n_l = arrays["hands_componentsl"].shape[0] if arrays["hands_componentsl"].ndim == 2 else -1
    n_r = arrays["hands_componentsr"].shape[0] if arrays["hands_componentsr"].ndim == 2 else -1
    for k, shape in _expected_shapes(V, F, K, n_l, n_r).items():
        a = arrays[k]
        if k in ("hands_meanl", "hands_meanr") and a.size == 45:
            continue
        if a.shape != shape:
            raise BodyModelError(f"{model_path}: key {k!r} has shape {a.shape}, expected {shape} "
                                 f"(V={V} vertices, F={F} triangles, {smplx_tables.NUM_JOINTS} joints)")
        kind = "iu" if k in ("f", "kintree_table", "lmk_faces_idx", "dynamic_lmk_faces_idx") else "fiu"
        if a.dtype.kind not in kind:
            raise BodyModelError(f"{model_path}: key {k!r} has dtype {a.dtype}, expected "
                                 f"{'integers' if kind == 'iu' else 'numbers'}")
    if V <= int(smplx_tables.EXTRA_JOINT_VERTEX_IDS.max()):
        raise BodyModelError(f"{model_path}: key 'v_template' has {V} vertices; SMPL-X's vertex-picked joints "
                             f"need at least {int(smplx_tables.EXTRA_JOINT_VERTEX_IDS.max()) + 1}")
    if K < 20:
        raise BodyModelError(f"{model_path}: key 'shapedirs' has shape {arrays['shapedirs'].shape}, expected "
                             f"({V}, 3, 20) (10 betas + 10 expressions) or ({V}, 3, >=400) (300 + 100)")
    parents = arrays["kintree_table"][0].astype(np.int64)
    if not np.array_equal(parents[1:], smplx_tables.SMPLX_PARENTS[1:]):
        raise BodyModelError(f"{model_path}: key 'kintree_table' row 0 gives parents {parents[1:].tolist()}, "
                             f"expected SMPL-X's {smplx_tables.SMPLX_PARENTS[1:].tolist()} for joints 1..54")
    f = arrays["f"]
    if f.min() < 0 or f.max() >= V:
        raise BodyModelError(f"{model_path}: key 'f' has vertex ids {f.min()}..{f.max()}, expected 0..{V - 1}")
    for k, n in (("lmk_faces_idx", F), ("dynamic_lmk_faces_idx", F)):
        if arrays[k].min() < 0 or arrays[k].max() >= n:
            raise BodyModelError(f"{model_path}: key {k!r} has triangle ids {arrays[k].min()}..{arrays[k].max()}, "
                                 f"expected 0..{n - 1}")
    bad = [k for k in _expected_shapes(V, F, K, n_l, n_r) if not np.all(np.isfinite(arrays[k]))]
    if bad:
        raise BodyModelError(f"{model_path}: key(s) {', '.join(bad)} hold NaN or infinite values")
    return arrays, _read_meta(model_path, meta_raw)


def _read_meta(model_path: Path, raw) -> dict:
    if raw is None:
        return dict(SMPLX_META, path=str(model_path))
    try:
        if raw.size != 1:
            raise ValueError(f"expected one string, found shape {raw.shape}")
        meta = json.loads(str(raw.reshape(-1)[0]))  # 0-d or (1,) string array
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (ValueError, TypeError) as e:
        raise BodyModelError(f"{model_path}: key 'dwg_meta' is not a JSON object string ({e})") from None
    meta.setdefault("name", model_path.stem)
    meta.setdefault("source", "unknown")
    meta["is_smplx"] = bool(meta.get("is_smplx", False))
    meta["path"] = str(model_path)
    return meta


def shape_layout(num_columns: int) -> Tuple[slice, slice, int, int]:
    """Where betas and expressions live in shapedirs' last axis (the two SMPL-X layouts):
    >= 400 columns: betas 0:300, expressions 300:400; fewer (the 20-column release): 0:10, 10:20."""
    if num_columns >= MAX_BETAS + MAX_EXPRESSION:
        return slice(0, MAX_BETAS), slice(MAX_BETAS, MAX_BETAS + MAX_EXPRESSION), MAX_BETAS, MAX_EXPRESSION
    return slice(0, 10), slice(10, 20), 10, 10


def load_body_model(path=None, device="cpu", num_betas: int = 10, num_expression: int = 10,
                    dtype: torch.dtype = torch.float32) -> BodyModel:
    """Load a body model (see the module docstring for where it is looked up).

    num_betas <= 300 and num_expression <= 100; a 20-column model offers at most 10 of each, and the
    counts are clamped to what the file has (`model.num_betas`, `model.num_expression` tell).
    """
    if not 0 <= num_betas <= MAX_BETAS:
        raise BodyModelError(f"num_betas={num_betas}: SMPL-X has at most {MAX_BETAS} shape coefficients")
    if not 0 <= num_expression <= MAX_EXPRESSION:
        raise BodyModelError(f"num_expression={num_expression}: SMPL-X has at most {MAX_EXPRESSION} "
                             f"expression coefficients")
    from_env = path is None and bool(os.environ.get(ENV_VAR, "").strip())
    if path is None:
        path = default_body_path()
        if not from_env and not path.is_file():
            raise BodyModelError(f"{path}: the built-in free body is missing (files {', '.join(FREEBODY_FILES)}); "
                                 f"reinstall dwg, or point {ENV_VAR} or --smplx at SMPL-X: {EXPECTED}")
    try:
        files = find_body_files(path)
    except BodyModelError as e:
        if from_env:  # say where the path came from, or the user hunts for a flag they never passed
            raise BodyModelError(f"{ENV_VAR}={path} (environment): {e}; fix or unset {ENV_VAR}") from None
        raise
    arrays, meta = read_model_arrays(files.model)
    b_slice, e_slice, b_max, e_max = shape_layout(arrays["shapedirs"].shape[-1])
    parts, parts_error = None, ""
    if files.segmentation is not None and files.flame_ids is not None:
        try:
            parts = BodyParts.from_files(files.segmentation, files.flame_ids, arrays["f"],
                                         arrays["v_template"].shape[0], files.flame_masks)
        except FaceMaskMissing as e:  # like missing part files: told when the parts are needed
            parts_error = str(e)
        except PartFileError as e:
            raise BodyModelError(str(e)) from None
    else:
        missing = [n for n, p in (("*vert_segmentation.json", files.segmentation),
                                  ("*FLAME_vertex_ids.npy", files.flame_ids)) if p is None]
        parts_error = (f"{files.model}: no part files ({', '.join(missing)}) next to the model or in the "
                       f"folders above it; {EXPECTED}")
    meta.update(num_betas=min(num_betas, b_max), num_expression=min(num_expression, e_max))
    model = BodyModel(arrays, num_betas=min(num_betas, b_max), num_expression=min(num_expression, e_max),
                      betas_slice=b_slice, expression_slice=e_slice, meta=meta, parts=parts,
                      parts_error=parts_error, dtype=dtype)
    return model.to(device)

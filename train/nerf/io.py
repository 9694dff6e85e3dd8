"""Stage I's output file, ``field.pt``: the canonical NeRF that Stage II and the exporter start from.

Layout (a torch.save'd dict, loadable with ``weights_only=True``):
    format        "dwg.stage1.field"
    version       2
    kwargs        NGPField constructor arguments (grid_backend is the backend the tables were made by)
    state_dict    NGPField weights
    grid          {"resolution", "bound", "state_dict"} of the OccupancyGrid, or absent
    config        the resolved Stage I config as a plain dict (may be empty)
    step          the training step the field was saved at
    body          the body model the field was trained around (dwg.train.canonical.body_record:
                  name, path, sha256, canonical_pose, transl); empty for a test's own template

``load_field(run_dir_or_file)`` accepts a run directory (reads ``DIR/field.pt``) or the file itself.
"""
from __future__ import annotations

from pathlib import Path

import torch

from dwg.train.checkpoint import safe_torch_load
from dwg.usd import DwgError, atomic_output

from .encoding import TcnnHashGridEncoding
from .field import NGPField
from .renderer import OccupancyGrid

FORMAT = "dwg.stage1.field"
VERSION = 2  # 2: the body record, canonical space centred on the pelvis


class FieldFileError(DwgError):
    """A field file is missing, unreadable, or not a Stage I field (the message names the file and the fix)."""


def save_field(path, field: NGPField, kwargs: dict, grid: OccupancyGrid | None = None, config: dict | None = None,
               step: int = 0, body: dict | None = None) -> Path:
    """Write ``field.pt`` atomically (temporary name, then rename)."""
    path = Path(path)
    kwargs = dict(kwargs)
    kwargs["grid_backend"] = "tcnn" if isinstance(field.encoding, TcnnHashGridEncoding) else "torch"
    payload = {"format": FORMAT, "version": VERSION, "kwargs": kwargs,
               "state_dict": {k: v.detach().cpu() for k, v in field.state_dict().items()},
               "config": config or {}, "step": int(step),
               "body": dict(body or {})}
    if grid is not None:
        payload["grid"] = {"resolution": grid.resolution, "bound": grid.bound,
                           "state_dict": {k: v.cpu() for k, v in grid.state_dict().items()}}
    with atomic_output(path, field="field file", suffix=".tmp", error=FieldFileError) as tmp:
        torch.save(payload, tmp)
    return path


def _resolve(path) -> Path:
    p = Path(path)
    if p.is_dir():
        f = p / "field.pt"
        if not f.exists():
            raise FieldFileError(f"{p}: no field.pt in this run directory; finish Stage I first "
                                 f"(dwg-train --out {p} --stage 1 --resume)")
        return f
    if not p.exists():
        raise FieldFileError(f"{p}: no such file; pass a Stage I run directory or its field.pt")
    return p


def read_field_file(path) -> dict:
    """The validated payload of a field file (see the module docstring); raises FieldFileError."""
    p = _resolve(path)
    data = safe_torch_load(p, field="Stage I field file", fix="pass the field.pt a dwg-train run wrote",
                           error=FieldFileError)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FieldFileError(f"{p}: not a Stage I field file (format is "
                             f"{data.get('format') if isinstance(data, dict) else type(data).__name__!r}, "
                             f"expected {FORMAT!r}); pass the field.pt a dwg-train run wrote")
    if data.get("version") != VERSION:
        raise FieldFileError(f"{p}: field file version {data.get('version')!r}, this dwg reads {VERSION}; "
                             f"re-run Stage I or upgrade dwg")
    for key in ("kwargs", "state_dict", "body"):
        if not isinstance(data.get(key), dict):
            raise FieldFileError(f"{p}: field file lacks {key!r}; the file is truncated, re-run Stage I")
    data["path"] = str(p)
    return data


def load_field(path, device="cpu") -> NGPField:
    """NGPField (eval mode, on ``device``) from a run directory or its ``field.pt``."""
    data = read_field_file(path)
    kwargs = dict(data["kwargs"])
    if kwargs.get("grid_backend") == "tcnn" and not (torch.device(device).type == "cuda"):
        raise FieldFileError(f"{data['path']}: the field was trained with tiny-cuda-nn tables; load it on CUDA "
                             f"with tinycudann installed (device='cuda')")
    try:
        field = NGPField(**kwargs)
        field.load_state_dict(data["state_dict"])
    except (TypeError, RuntimeError) as exc:
        raise FieldFileError(f"{data['path']}: kwargs/state_dict do not build an NGPField ({exc}); "
                             f"the file is from another dwg version, re-run Stage I") from exc
    return field.to(device).eval()


def load_occupancy(path, device="cpu") -> OccupancyGrid | None:
    """The occupancy grid saved with the field (None if the file has none)."""
    data = read_field_file(path)
    g = data.get("grid")
    if not g:
        return None
    grid = OccupancyGrid(int(g["resolution"]), float(g["bound"]))
    grid.load_state_dict(g["state_dict"])
    return grid.to(device)

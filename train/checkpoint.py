"""Loading torch files without running code: ``torch.load(weights_only=True)`` behind one helper.

A pickle can run any code while it loads; torch's weights-only unpickler builds only tensors and
plain containers (dict, list, tuple, str, int, float, bool, None). So every file dwg loads with
torch goes through :func:`safe_torch_load`, and what dwg saves holds only those types: RNG states as
tensors (:func:`numpy_rng_state` / :func:`set_numpy_rng_state`), configs as plain dicts.
"""
from __future__ import annotations

import os
import stat
import warnings

import numpy as np
import torch

from dwg.usd.errors import DwgError


class CheckpointError(DwgError):
    """A checkpoint (or other torch file) is missing, damaged, foreign or needs code to load."""


def safe_torch_load(path, *, field: str = "checkpoint", fix: str = "pass a file that dwg-train wrote",
                    error: type = CheckpointError, map_location="cpu"):
    """``torch.load(path, weights_only=True)``; every failure is one ``error`` naming ``path``.

    Refused before loading: anything that is not a non-empty regular file (a FIFO or device would
    block or never end). A file whose unpickling needs anything beyond tensors and plain containers
    is refused without running it.
    """
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise error.at(path, field, "does not exist", fix) from None
    except OSError as e:
        raise error.at(path, field, f"cannot be inspected ({e.strerror})", fix) from None
    if not stat.S_ISREG(st.st_mode):
        raise error.at(path, field, "is not a regular file", fix)
    if st.st_size == 0:
        raise error.at(path, field, "is empty", fix)
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols: the refusal says it all
            warnings.simplefilter("ignore")
            return torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, EOFError, ...
        text = str(e)
        why = ("it needs code to load (only tensors and plain data are read)"
               if "weights_only" in text or "Unsupported global" in text or "GLOBAL" in text
               else f"not a readable torch file ({type(e).__name__})")
        raise error.at(path, field, why, fix) from None


def numpy_rng_state(rng: np.random.Generator) -> dict:
    """A PCG64 generator's state as tensors (128-bit state and increment as 16 little-endian bytes)."""
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise TypeError(f"numpy_rng_state: only PCG64 is stored, got {st['bit_generator']}")

    def u128(x: int) -> torch.Tensor:
        return torch.tensor(list(int(x).to_bytes(16, "little")), dtype=torch.uint8)

    return {"state": u128(st["state"]["state"]), "inc": u128(st["state"]["inc"]),
            "has_uint32": torch.tensor(int(st["has_uint32"])), "uinteger": torch.tensor(int(st["uinteger"]))}


def set_numpy_rng_state(rng: np.random.Generator, saved: dict) -> None:
    """Restore what :func:`numpy_rng_state` returned."""
    def u128(t) -> int:
        return int.from_bytes(bytes(t.to(torch.uint8).tolist()), "little")

    rng.bit_generator.state = {"bit_generator": "PCG64",
                               "state": {"state": u128(saved["state"]), "inc": u128(saved["inc"])},
                               "has_uint32": int(saved["has_uint32"]), "uinteger": int(saved["uinteger"])}

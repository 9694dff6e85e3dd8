"""dwg.runtime: the CPU player (cameras, SMPL-X joint tables, motions, rotations, splatting, posing).

Imports numpy, onnxruntime, OpenCV, numba and dwg.usd; never torch, dwg.train or dwg.export.
The names below load their modules on first use, so ``import dwg.runtime.cameras`` pulls in
neither numba nor onnxruntime. The CPU splatter is the subpackage ``dwg.runtime.splat``.
"""
from __future__ import annotations

import importlib

# name -> module that defines it (loaded on first access)
_LAZY = {
    "Avatar": "dwg.runtime.avatar",
    "PosedGaussians": "dwg.runtime.avatar",
    "SplatInputError": "dwg.runtime.splat",
    "splat_reference": "dwg.runtime.splat",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

"""numba kernel that applies a trained NRDeform's offsets to the canonical free Gaussians
(``dwg.runtime.avatar.Avatar._deform``): one pass over a block instead of numpy's six (add the
position, add the quaternion, its norm by einsum, divide, add the scale, clamp), each of which
streamed the block through memory with its own temporaries. 100k Gaussians, a pose of 8 frames on
one thread: 44.5-46.3 -> 41.0-42.3 ms a frame of process CPU (the same avatar, interleaved).

Imported on a trained avatar's first pose only, so playing a template never compiles it; cached on
disk like the splatter's kernels.
"""
from __future__ import annotations

import numba
import numpy as np


@numba.njit(nogil=True, cache=True, error_model="numpy")
def apply_offsets(positions, rotations, scales, position_offsets, scale_offsets, rotation_offsets, first,
                  out_positions, out_rotations, out_scales, scale_row):
    """Canonical positions (n, 3), wxyz rotations (n, 4), scales (n, 3) of a block, and NRDeform's
    offsets (F, b, ...) for its Gaussians first .. first + b -> out_positions / out_rotations (F, n, ...)
    at those Gaussians: position + offset, (rotation + offset) / |rotation + offset|; and
    out_scales (F, G, 3) at rows scale_row + first ..: max(scale + offset, 0)."""
    F, b = position_offsets.shape[0], position_offsets.shape[1]
    zero = np.float32(0.0)
    for f in range(F):
        for i in range(b):
            g = first + i
            for c in range(3):
                out_positions[f, g, c] = positions[g, c] + position_offsets[f, i, c]
                s = scales[g, c] + scale_offsets[f, i, c]
                out_scales[f, scale_row + g, c] = s if s > zero else zero
            w = rotations[g, 0] + rotation_offsets[f, i, 0]
            x = rotations[g, 1] + rotation_offsets[f, i, 1]
            y = rotations[g, 2] + rotation_offsets[f, i, 2]
            z = rotations[g, 3] + rotation_offsets[f, i, 3]
            inv = np.float32(1.0) / np.sqrt(w * w + x * x + y * y + z * z)
            out_rotations[f, g, 0] = w * inv
            out_rotations[f, g, 1] = x * inv
            out_rotations[f, g, 2] = y * inv
            out_rotations[f, g, 3] = z * inv

"""Standard 3DGS PLY: binary little endian, the property order of Inria's 3D Gaussian Splatting code
(``save_ply`` in graphdeco-inria/gaussian-splatting, scene/gaussian_model.py):

x y z nx ny nz f_dc_0..2 f_rest_0..(3 (K-1) - 1) (channel-major) opacity (logit) scale_0..2 (log)
rot_0..3 (wxyz). Read by SuperSplat, gsplat and nerfstudio.

Frame: 3DGS scenes are COLMAP-framed (-Y up) and SuperSplat/PlayCanvas turn every PLY 180 degrees
about Z when they load it, so a +Y-up avatar opens upside down there. By default (``frame="3dgs"``)
the avatar is written turned 180 degrees about Z: (x, y, z) -> (-x, -y, z), q -> q_z(180) q, and each
real SH coefficient of order m multiplied by (-1)^m (the rotation's action on the real SH basis).
``frame="yup"`` writes the avatar's own frame. Always 45 f_rest (degree 3, zeros above the avatar's
degree): Inria's ``load_ply`` asserts that count for its default degree.
"""
from __future__ import annotations

import numpy as np

from dwg.usd import AssetError, atomic_output


PLY_FRAMES = ("3dgs", "yup")
PLY_SH_COEFFS = 16  # degree 3


def _sh_orders(k: int) -> np.ndarray:
    """The order m of each of the first k real SH coefficients (band l runs m = -l..l)."""
    return np.concatenate([np.arange(-l, l + 1) for l in range(4)])[:k]


def to_3dgs_frame(positions, quats, sh):
    """The avatar turned 180 degrees about Z (see the module docstring); returns new arrays."""
    positions = np.asarray(positions, np.float64) * np.array([-1.0, -1.0, 1.0])
    w, x, y, z = np.moveaxis(np.asarray(quats, np.float64), -1, 0)
    quats = np.stack([-z, -y, x, w], -1)  # (0, 0, 0, 1) * (w, x, y, z)
    signs = np.where(_sh_orders(sh.shape[1]) % 2 == 0, 1.0, -1.0)
    return positions, quats, np.asarray(sh, np.float64) * signs[None, :, None]


def write_ply(path, positions, quats, scales, opacities, sh, *, field="output path", inputs=(),
              frame: str = "3dgs") -> None:
    """positions (N,3), quats (N,4) wxyz, scales (N,3) linear, opacities (N,) linear, sh (N,K,3).

    Flat Gaussians (scale 0) are written as log(1e-8) and opacity is clipped to (1e-6, 1 - 1e-6)
    so that the log and logit stay finite. ``field``/``inputs``: as :func:`dwg.usd.atomic_output`.
    ``frame``: "3dgs" (default) or "yup", see the module docstring."""
    if frame not in PLY_FRAMES:
        raise ValueError(f"write_ply: frame {frame!r} is not one of {PLY_FRAMES}")
    if frame == "3dgs":
        positions, quats, sh = to_3dgs_frame(positions, quats, sh)
    n = sh.shape[0]
    sh = np.concatenate([np.asarray(sh, np.float64), np.zeros((n, PLY_SH_COEFFS - sh.shape[1], 3))], 1)
    k = PLY_SH_COEFFS
    rest = np.transpose(sh[:, 1:, :], (0, 2, 1)).reshape(n, 3 * (k - 1))  # channel-major
    op = np.clip(opacities, 1e-6, 1 - 1e-6)
    cols = [positions, np.zeros((n, 3)), sh[:, 0, :], rest, np.log(op / (1 - op))[:, None],
            np.log(np.maximum(scales, 1e-8)), quats]
    data = np.concatenate([np.asarray(c, np.float64).reshape(n, -1) for c in cols], 1).astype("<f4")
    names = (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
             + [f"f_rest_{i}" for i in range(rest.shape[1])] + ["opacity", "scale_0", "scale_1", "scale_2"]
             + [f"rot_{i}" for i in range(4)])
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property float {p}\n" for p in names) + "end_header\n"
    with atomic_output(path, field=field, inputs=inputs, suffix=".ply", error=AssetError) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())

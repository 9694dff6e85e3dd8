"""Standard 3DGS PLY: binary little endian, the property order of Inria's 3D Gaussian Splatting code
(``save_ply`` in graphdeco-inria/gaussian-splatting, scene/gaussian_model.py):

x y z nx ny nz f_dc_0..2 f_rest_0..(3 (K-1) - 1) (channel-major) opacity (logit) scale_0..2 (log)
rot_0..3 (wxyz). Read by SuperSplat, gsplat and nerfstudio.
"""
from __future__ import annotations

import numpy as np

from dwg.usd import AssetError, atomic_output


def write_ply(path, positions, quats, scales, opacities, sh, *, field="output path", inputs=()) -> None:
    """positions (N,3), quats (N,4) wxyz, scales (N,3) linear, opacities (N,) linear, sh (N,K,3).

    Flat Gaussians (scale 0) are written as log(1e-8) and opacity is clipped to (1e-6, 1 - 1e-6)
    so that the log and logit stay finite. ``field``/``inputs``: as :func:`dwg.usd.atomic_output`."""
    n, k = sh.shape[0], sh.shape[1]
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

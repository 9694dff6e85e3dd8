"""Standard 3DGS PLY (REFERENCE 7): binary little endian, the Inria property order.

x y z nx ny nz f_dc_0..2 f_rest_0..(3 (K-1) - 1) (channel-major) opacity (logit) scale_0..2 (log)
rot_0..3 (wxyz). Read by SuperSplat, gsplat and nerfstudio.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from dwg.usd.asset import publish


def write_ply(path, positions, quats, scales, opacities, sh) -> None:
    """positions (N,3), quats (N,4) wxyz, scales (N,3) linear, opacities (N,) linear, sh (N,K,3).

    Flat Gaussians (scale 0) are written as log(1e-8) and opacity is clipped to (1e-6, 1 - 1e-6)
    so that the log and logit stay finite."""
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
    path = os.fspath(path)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".ply", dir=os.path.dirname(os.path.abspath(path)))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())
        publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise

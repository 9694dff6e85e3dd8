"""Standard 3DGS PLY for exported avatars. The layout and the writer live in ``dwg.runtime.ply``
(the player reads scenes in the same layout without torch); this is the exporter's entry to it.

Frame: 3DGS scenes are COLMAP-framed (-Y up) and SuperSplat/PlayCanvas turn every PLY 180 degrees
about Z when they load it, so a +Y-up avatar opens upside down there. By default (``frame="3dgs"``)
the avatar is written turned 180 degrees about Z: (x, y, z) -> (-x, -y, z), each orientation
rotated with it and the SH rotated exactly (``dwg.runtime.gaussians``: for this rotation every real
SH coefficient of order m is multiplied by (-1)^m). ``frame="yup"`` writes the avatar's own frame.
Always 45 f_rest (degree 3, zeros above the avatar's degree): Inria's ``load_ply`` asserts that
count for its default degree.
"""
from __future__ import annotations

import numpy as np

from dwg.runtime import ply
from dwg.runtime.gaussians import GaussianCloud
from dwg.usd import AssetError

PLY_FRAMES = ("3dgs", "yup")
# 180 degrees about Z: the turn PLY viewers undo on load.
VIEWER_TURN = np.diag([-1.0, -1.0, 1.0])


def write_ply(path, positions, quats, scales, opacities, sh, *, field="output path", inputs=(),
              frame: str = "3dgs") -> None:
    """:func:`dwg.runtime.ply.write_ply` of the avatar in ``frame`` at SH degree 3, raising AssetError
    (an export's output error). Arrays as there: positions (N,3), quats (N,4) wxyz, scales (N,3)
    linear, opacities (N,) linear, sh (N,K,3)."""
    if frame not in PLY_FRAMES:
        raise ValueError(f"write_ply: frame {frame!r} is not one of {PLY_FRAMES}")
    cloud = GaussianCloud(np.asarray(positions, np.float32), np.asarray(quats, np.float32),
                          np.asarray(scales, np.float32), np.asarray(opacities, np.float32),
                          np.asarray(sh, np.float32))
    if frame == "3dgs":
        cloud = cloud.transformed(VIEWER_TURN)
    ply.write_cloud(path, cloud, field=field, inputs=inputs, sh_degree=3, error=AssetError)

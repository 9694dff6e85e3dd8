"""Standard 3DGS PLY for exported avatars: the layout and the writer live in ``dwg.runtime.ply``
(the player reads scenes in the same layout without torch); this is the exporter's entry to it."""
from __future__ import annotations

from dwg.runtime import ply
from dwg.usd import AssetError


def write_ply(path, positions, quats, scales, opacities, sh, *, field="output path", inputs=(),
              sh_degree: int | None = 3) -> None:
    """:func:`dwg.runtime.ply.write_ply` raising AssetError (an export's output error)."""
    ply.write_ply(path, positions, quats, scales, opacities, sh, field=field, inputs=inputs,
                  sh_degree=sh_degree, error=AssetError)

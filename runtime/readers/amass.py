"""AMASS ``.npz`` (SMPL-X stage-ii ``poses`` 165 wide, the split ``root_orient``/``pose_body``/...
layout, SMPL+H ``poses`` 156 wide with ``mocap_framerate``): Z up, flat hands.

``dwg.runtime.motion`` reads the arrays; this turns the result into dwg's Y-up world (a rotation
R_x(-90 deg) about the avatar's pelvis) and adds the stage-ii ``expression`` (MoSh++ face fits).
"""
from __future__ import annotations

from dwg.runtime.motion import _array, _from_fields
from dwg.runtime.readers.world import into_world


def amass_motion(path, data, fields, F, rate, betas):
    if "expression" in data.files and F:
        fields["expression"] = _array(path, data, "expression", None, F)
    motion = _from_fields(path, fields, F, rate, betas, source="amass", hands="flat")
    return into_world(motion, "z")

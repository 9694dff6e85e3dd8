"""The choices that define the free body: Anny's phenotype, how its bones map onto SMPL-X's joints
and parts, the shape and expression layout, and the regressor's settings."""
from __future__ import annotations

from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).resolve().parent.parent / "data"
OUTPUT_FILES = ("freebody.npz", "freebody_vert_segmentation.json", "freebody_FLAME_vertex_ids.npy")
ANNY_VERSION = "0.6.2"
PELVIS_AT = np.array([0.0, -0.35, 0.0])
NUM_SHAPE, NUM_EXPR = 300, 100
PHENOTYPES = {"gender": 0.5, "age": 0.78, "muscle": 0.5, "weight": 0.5, "height": 0.39, "proportions": 0.5}
# betas 0..5, in this order; one unit moves the phenotype by SHAPE_STEP.
SHAPE_ORDER = ("height", "weight", "muscle", "gender", "proportions", "age")
SHAPE_STEP = 0.25
REGRESSOR_NEIGHBOURS = 600
REGRESSOR_SHAPE_WEIGHT = 1e4  # trade-off: joints follow the shapes vs. weights stay near uniform
ZIP_DATE = (1980, 1, 1, 0, 0, 0)

# SMPL-X joint <- Anny bones; the joint sits at the head of the first bone listed.
JOINT_BONES = {
    "pelvis": ["pelvis.L", "root", "pelvis.R", "spine05"],
    "spine1": ["spine04", "spine03"], "spine2": ["spine02"], "spine3": ["spine01"],
    "neck": ["neck01", "neck02", "neck03"], "head": ["head"], "jaw": ["jaw"],
    "left_eye": ["eye.L"], "right_eye": ["eye.R"],
}
for _s, _S in (("left", "L"), ("right", "R")):
    JOINT_BONES.update({
        f"{_s}_hip": [f"upperleg01.{_S}", f"upperleg02.{_S}"],
        f"{_s}_knee": [f"lowerleg01.{_S}", f"lowerleg02.{_S}"],
        f"{_s}_ankle": [f"foot.{_S}"],
        f"{_s}_foot": [f"toe{t}-{k}.{_S}" for t in range(1, 6) for k in range(1, 3 if t == 1 else 4)],
        f"{_s}_collar": [f"clavicle.{_S}", f"shoulder01.{_S}"],
        f"{_s}_shoulder": [f"upperarm01.{_S}", f"upperarm02.{_S}"],
        f"{_s}_elbow": [f"lowerarm01.{_S}", f"lowerarm02.{_S}"],
        f"{_s}_wrist": [f"wrist.{_S}"] + [f"metacarpal{k}.{_S}" for k in range(1, 5)],
    })
    for _finger, _n in (("thumb", 1), ("index", 2), ("middle", 3), ("ring", 4), ("pinky", 5)):
        for _k in (1, 2, 3):
            JOINT_BONES[f"{_s}_{_finger}{_k}"] = [f"finger{_n}-{_k}.{_S}"]

# SMPL-X part names (smplx_vert_segmentation.json) by the joint a vertex is most weighted to.
JOINT_PART = {"pelvis": "hips", "spine1": "spine", "spine2": "spine1", "spine3": "spine2", "neck": "neck",
               "head": "head", "jaw": "head", "left_eye": "leftEye", "right_eye": "rightEye"}
for _s, _P in (("left", "left"), ("right", "right")):
    JOINT_PART.update({f"{_s}_hip": f"{_P}UpLeg", f"{_s}_knee": f"{_P}Leg", f"{_s}_ankle": f"{_P}Foot",
                        f"{_s}_foot": f"{_P}ToeBase", f"{_s}_collar": f"{_P}Shoulder",
                        f"{_s}_shoulder": f"{_P}Arm", f"{_s}_elbow": f"{_P}ForeArm", f"{_s}_wrist": f"{_P}Hand"})
    for _finger in ("thumb", "index", "middle", "ring", "pinky"):
        for _k in (1, 2, 3):
            JOINT_PART[f"{_s}_{_finger}{_k}"] = f"{_P}HandIndex1"

"""Body layer: our own SMPL-X forward pass in torch, the model loader and the hand/face parts.

    from dwg.train.body import load_body_model
    body = load_body_model()            # $DWG_SMPLX_DIR, else the built-in free body
    out = body(body_pose=pose)          # BodyOutput: vertices, joints (144), transforms, keypoints
"""
from .loader import (ENV_VAR, BodyModelError, add_body_model_argument, find_body_files,
                     load_body_model)
from .model import (BodyModel, BodyOutput, batch_rodrigues, kinematic_chain, skin_points)
from .parts import PART_NAMES, BodyParts

__all__ = [
    "ENV_VAR", "BodyModelError", "add_body_model_argument", "find_body_files", "load_body_model",
    "BodyModel", "BodyOutput", "batch_rodrigues", "kinematic_chain", "skin_points",
    "PART_NAMES", "BodyParts",
]

"""Builder of the free body: a license-free body in exactly the SMPL-X npz format, made from the CC0
MakeHuman assets of Anny (the `anny` package on PyPI: Apache-2.0 code, CC0 assets).

    python -m dwg.train.body.freebody --out train/body/data           # rebuild (needs `anny`)
    python -m dwg.train.body.freebody --check                         # rebuild to a temp dir, compare sha256

Anny caches its built model data in a folder: pass `--anny-cache DIR`, or set ANNY_CACHE_DIR
(which Anny reads itself); with neither, Anny's own default applies.

Only Anny's CC0 `data/mpfb2` and `data/faceunits01` assets are read: the rig is built with
bone orientation "blender" (Anny's default "cached" orientation reads `data/cached`), and none of
Anny's "smplx"/"smpl" topologies, `anny.models.smpl`, `data/keypoints` or `data/segmentation` is used.

What the builder does, in order:
1. Anny's default adult (gender 0.5, age 0.78, height 0.39, others 0.5; ~1.71 m), its rig with the
   jaw bone kept (105 bones), all 52 ARKit facial actions.
2. Our own forward kinematics and linear blend skinning on Anny's rest data pose it into SMPL-X's
   rest pose: upper arms and forearms along +-X, palms down, fingers 2..5 straightened along their
   metacarpals (the thumb keeps Anny's rest). Anny's bones are rotated about their heads, so the
   skinning equals Anny's own LBS.
3. Axes: Anny is Z up, facing -Y; SMPL-X is y up, facing +Z: (x, y, z) -> (x, z, -y). The body is
   translated so that its pelvis joint sits at PELVIS_AT (SMPL-X's neutral pelvis is near there).
4. Anny's bone weights are summed onto the 55 SMPL-X joints (recipe.JOINT_BONES); a joint sits at the
   head of its first bone (the foot at the mean of the first toe-segment heads).
5. The J_regressor uses the 600 vertices nearest each joint (the face's joints skip vertices that
   expressions move), with weights as close to uniform as possible such that it reproduces the
   joint at rest exactly and follows it under the shape directions (soft, ~4 mm worst per unit).
6. shapedirs (V, 3, 400): columns 0..5 are phenotype central differences (one unit = +-0.25 of the
   phenotype, SHAPE_ORDER), 6..299 zeros; 300..351 are the 52 facial actions (value 1 minus 0),
   352..399 zeros. posedirs are zero. Hand PCA is the identity with a zero mean.
7. Vertices are reordered so SMPL-X's hard-coded vertex ids (runtime.smplx_tables.SMPLX_EXTRA_JOINTS)
   land on matching anatomy, and 51 + 17 face landmarks are placed on the face by geometry.

Modules: `recipe` (the settings above and the bone -> joint / part maps), `anny_model` (the only
import of anny), `rig` (kinematics and the T-pose), `regressor`, `mesh_queries`, `landmarks`
(face landmarks, jaw contour, hard-coded vertex targets), `build` (the steps in order), `writer`
(deterministic npz / json / npy), `cli`.
"""
from .anny_model import ANNY_CACHE_ENV, AnnyModel, FreeBodyBuildError
from .build import build
from .cli import main
from .recipe import DATA_DIR, OUTPUT_FILES, PELVIS_AT, ZIP_DATE
from .writer import sha256s, write_npz, write_outputs

__all__ = ["ANNY_CACHE_ENV", "AnnyModel", "FreeBodyBuildError", "build", "main", "DATA_DIR", "OUTPUT_FILES",
           "PELVIS_AT", "ZIP_DATE", "sha256s", "write_npz", "write_outputs"]

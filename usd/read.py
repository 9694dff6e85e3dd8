"""Reading an avatar: the .usdz package checked, its stage turned into an :class:`AvatarAsset`.

The layout is described in :mod:`dwg.usd.schema`. Every refusal is one :class:`AssetError`
naming the file, the prim or attribute, and the fix. Imports numpy and pxr only.
"""
from __future__ import annotations

import os
import posixpath
import zipfile

import numpy as np

from dwg.usd.errors import AssetError
from dwg.usd.schema import (
    FIX, FORMAT_VERSION, GRAPH_NAMES, OPTIONAL_GRAPH_NAMES, ROOT_PATH, STAGE_NAME, AvatarAsset, BoundGaussians, FreeGaussians, PartMesh,
    Skeleton, validate,
)


def _package_entry(path, fld, asset_path, names):
    """Resolve an asset path inside the package; refuse anything that points outside it."""
    p = asset_path.replace("\\", "/")
    if (not p or p.startswith("/") or ":" in p or ".." in p.split("/")
            or posixpath.normpath(p) != p):
        raise AssetError.at(path, fld, f"asset path {asset_path!r} points outside the package",
                            "only package-relative paths are allowed")
    if p not in names:
        raise AssetError.at(path, fld, f"asset path {asset_path!r} is not in the package", "re-export the avatar")
    return p


def _open_package(path) -> dict:
    """Check the package's layout; return its entries other than the stage (name -> bytes)."""
    not_usdz = "pass an avatar written by dwg-export"
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise AssetError.at(path, "file", "does not exist", "pass the path of an avatar .usdz") from None
    except IsADirectoryError:
        raise AssetError.at(path, "file", "is a folder", "pass the path of an avatar .usdz") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
        raise AssetError.at(path, "file", f"not a .usdz package ({e})", not_usdz) from None
    with zf:
        names = zf.namelist()
        if not names or names[0] != STAGE_NAME:
            raise AssetError.at(path, STAGE_NAME, "the package does not start with the avatar stage", not_usdz)
        # Before testzip: only stored entries are read, so no decompressor error can escape.
        if any(i.compress_type != zipfile.ZIP_STORED for i in zf.infolist()):
            raise AssetError.at(path, "file", "usdz entries must be stored uncompressed", "re-export the avatar")
        try:
            bad = zf.testzip()
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
            raise AssetError.at(path, "file", f"not a .usdz package ({e})", not_usdz) from None
        if bad is not None:
            raise AssetError.at(path, bad, "corrupt package entry", "re-export the avatar")
        if zf.read(STAGE_NAME)[:8] != b"PXR-USDC":
            raise AssetError.at(path, STAGE_NAME, "not a USD crate file", "re-export the avatar")
        return {n: zf.read(n) for n in names[1:]}


def _open_stage(path):
    from pxr import Tf, Usd

    try:
        stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
    except Tf.ErrorException as e:
        raise AssetError.at(path, STAGE_NAME, f"USD cannot open the stage ({str(e).strip().splitlines()[-1]})",
                            "re-export the avatar") from None
    if stage is None:
        raise AssetError.at(path, STAGE_NAME, "USD cannot open the stage", "re-export the avatar")
    return stage


class _StageReader:
    """Typed access to one stage's prims and attributes; every failure names ``path`` and the field."""

    def __init__(self, path, stage):
        self.path, self.stage = path, stage

    def prim(self, p, fld):
        pr = self.stage.GetPrimAtPath(p)
        if not pr or not pr.IsValid():
            raise AssetError.at(self.path, fld, f"prim {p} is missing", FIX)
        return pr

    def get(self, pr, name, fld=None, required=True):
        a = pr.GetAttribute(name)
        v = a.Get() if a and a.HasAuthoredValue() else None
        if v is None and required:
            raise AssetError.at(self.path, fld or f"{pr.GetPath()}.{name}", "attribute is missing", FIX)
        return v

    def array(self, v, dtype, fld):
        try:
            return np.array(v, dtype=dtype)
        except (TypeError, ValueError) as e:
            raise AssetError.at(self.path, fld, f"unreadable values ({e})", FIX) from None

    def rows(self, v, dtype, cols, fld):
        """``v`` as an (n, cols) array of ``dtype``."""
        flat = self.array(v, dtype, fld).ravel()
        if cols <= 0 or flat.size % cols:
            raise AssetError.at(self.path, fld, f"{flat.size} values do not split into rows of {cols}", FIX)
        return flat.reshape(-1, cols)

    def attr_rows(self, pr, name, label, dtype, cols):
        fld = f"{label}.{name}"
        return self.rows(self.get(pr, name, fld), dtype, cols, fld)

    def skin(self, binding, label):
        """(indices, weights), each (n, K), from a UsdSkel.BindingAPI's joint primvars."""
        ji, jw = binding.GetJointIndicesPrimvar(), binding.GetJointWeightsPrimvar()
        if not ji or not jw or ji.Get() is None or jw.Get() is None:
            raise AssetError.at(self.path, f"{label}.primvars:skel:jointIndices/jointWeights", "missing", FIX)
        k = int(ji.GetElementSize())
        return (self.rows(ji.Get(), np.int32, k, f"{label}.primvars:skel:jointIndices"),
                self.rows(jw.Get(), np.float32, k, f"{label}.primvars:skel:jointWeights"))


def _read_header(r: _StageReader, rp, entries):
    """The format version (checked), the stage metadata (checked) and the packed graphs."""
    from pxr import UsdGeom

    version = r.get(rp, "dwg:formatVersion")
    if not isinstance(version, int) or version != FORMAT_VERSION:
        raise AssetError.at(r.path, "dwg:formatVersion", f"version {version!r} is not supported "
                            f"(this dwg reads version {FORMAT_VERSION})", "re-export the avatar with this dwg")
    if UsdGeom.GetStageUpAxis(r.stage) != UsdGeom.Tokens.y or UsdGeom.GetStageMetersPerUnit(r.stage) != 1.0:
        raise AssetError.at(r.path, "stage metadata", "expected upAxis Y and metersPerUnit 1", FIX)
    graphs = {}
    for name in GRAPH_NAMES + tuple(n for n in OPTIONAL_GRAPH_NAMES if rp.HasAttribute(f"dwg:graphs:{n}")):
        ap = r.get(rp, f"dwg:graphs:{name}")
        graphs[name] = entries[_package_entry(r.path, f"dwg:graphs:{name}", ap.path, entries)]
    return version, graphs


def _read_joints(r: _StageReader):
    """The Skeleton prim's joints: (names, parents, bind transforms (J,4,4) column-vector, prim)."""
    from pxr import UsdSkel

    skel = UsdSkel.Skeleton(r.prim(f"{ROOT_PATH}/Skeleton", "Skeleton"))
    jpaths = list(skel.GetJointsAttr().Get() or [])
    J = len(jpaths)
    joint_names = tuple(p.split("/")[-1] for p in jpaths)
    index = {p: i for i, p in enumerate(jpaths)}
    parents = np.array([index.get(p.rsplit("/", 1)[0], -2) if "/" in p else -1 for p in jpaths], np.int32)
    if np.any(parents == -2):
        raise AssetError.at(r.path, "Skeleton.joints", "a joint path names a parent that is not a joint", FIX)
    bind = skel.GetBindTransformsAttr().Get()
    rest = skel.GetRestTransformsAttr().Get()
    if bind is None or rest is None or len(bind) != J or len(rest) != J:
        raise AssetError.at(r.path, "Skeleton.bindTransforms/restTransforms", f"expected {J} matrices each", FIX)
    # Gf matrices are row-vector: transpose back to column vectors.
    bind_t = r.array(bind, np.float64, "Skeleton.bindTransforms").reshape(J, 4, 4).transpose(0, 2, 1).copy()
    return joint_names, parents, bind_t, skel.GetPrim()


def _read_gaussians(r: _StageReader, pr, label):
    """The ParticleField3DGaussianSplat attributes: (positions, wxyz, scales, opacities, sh, degree)."""
    pos = r.attr_rows(pr, "positions", label, np.float32, 3)
    q = r.attr_rows(pr, "orientations", label, np.float32, 4)[:, [3, 0, 1, 2]].copy()  # USD's xyzw -> wxyz
    sc = r.attr_rows(pr, "scales", label, np.float32, 3)
    op = r.array(r.get(pr, "opacities", f"{label}.opacities"), np.float32, f"{label}.opacities").ravel()
    fld = f"{label}.radiance:sphericalHarmonicsDegree"
    deg = r.get(pr, "radiance:sphericalHarmonicsDegree", fld)
    if not isinstance(deg, int) or not 0 <= deg <= 3:
        raise AssetError.at(r.path, fld, f"must be 0..3, got {deg!r}", FIX)
    fld = f"{label}.radiance:sphericalHarmonicsCoefficients"
    sh = r.array(r.get(pr, "radiance:sphericalHarmonicsCoefficients", fld), np.float32, fld).ravel()
    C = (deg + 1) ** 2
    if sh.size != pos.shape[0] * C * 3:
        raise AssetError.at(r.path, fld, f"expected {pos.shape[0]} x {C} coefficients, got {sh.size // 3}", FIX)
    return pos, q, sc, op, sh.reshape(pos.shape[0], C, 3), deg


def _read_part(r: _StageReader, child, expr_names) -> PartMesh:
    """One Parts/<name> mesh with its skin weights and its (sparse) expression blend shapes, densified."""
    from pxr import UsdGeom, UsdSkel

    label = f"Parts/{child.GetName()}"
    if not child.IsA(UsdGeom.Mesh):
        raise AssetError.at(r.path, label, "expected a Mesh", FIX)
    mesh = UsdGeom.Mesh(child)
    pts = r.rows(mesh.GetPointsAttr().Get(), np.float32, 3, f"{label}.points")
    counts = r.array(mesh.GetFaceVertexCountsAttr().Get(), np.int32, f"{label}.faceVertexCounts")
    if counts.size and np.any(counts != 3):
        raise AssetError.at(r.path, f"{label}.faceVertexCounts", "part meshes must be triangles", FIX)
    faces = r.rows(mesh.GetFaceVertexIndicesAttr().Get(), np.int32, 3, f"{label}.faceVertexIndices")
    if faces.shape[0] != counts.size:
        raise AssetError.at(r.path, f"{label}.faceVertexIndices", "count disagrees with faceVertexCounts", FIX)
    mb = UsdSkel.BindingAPI(child)
    pidx, pw = r.skin(mb, label)
    offsets = np.zeros((len(expr_names), pts.shape[0], 3), np.float32)
    shapes = list(mb.GetBlendShapesAttr().Get() or [])
    targets = mb.GetBlendShapeTargetsRel().GetTargets() if shapes else []
    if len(shapes) != len(targets):
        raise AssetError.at(r.path, f"{label}.skel:blendShapes", "names and targets differ in count", FIX)
    for nm, tp in zip(shapes, targets):
        if nm not in expr_names:
            raise AssetError.at(r.path, f"{label}.skel:blendShapes", f"{nm!r} is not in dwg:expressionNames", FIX)
        bs = UsdSkel.BlendShape(r.stage.GetPrimAtPath(tp))
        if not bs:
            raise AssetError.at(r.path, f"{label}.skel:blendShapeTargets", f"{tp} is not a BlendShape", FIX)
        off = r.rows(bs.GetOffsetsAttr().Get(), np.float32, 3, f"{tp}.offsets")
        ids = r.array(bs.GetPointIndicesAttr().Get(), np.int64, f"{tp}.pointIndices").ravel()
        if ids.shape[0] != off.shape[0] or (ids.size and (ids.min() < 0 or ids.max() >= pts.shape[0])):
            raise AssetError.at(r.path, f"{tp}.pointIndices", "indices do not match the offsets or the mesh", FIX)
        offsets[expr_names.index(nm), ids] = off
    return PartMesh(child.GetName(), pts, faces, pidx, pw, offsets)


def read_avatar(path) -> AvatarAsset:
    """Read and validate an avatar package written by :func:`dwg.usd.write_avatar`."""
    from pxr import UsdSkel

    path = os.fspath(path)
    entries = _open_package(path)
    r = _StageReader(path, _open_stage(path))
    rp = r.prim(ROOT_PATH, "/Avatar")
    version, graphs = _read_header(r, rp, entries)

    joint_names, parents, bind_t, sp = _read_joints(r)
    rest_joints = r.attr_rows(sp, "dwg:restJoints", "Skeleton", np.float32, 3)
    keypoints = r.attr_rows(sp, "dwg:keypoints", "Skeleton", np.float32, 3)

    fp = r.prim(f"{ROOT_PATH}/FreeGaussians", "FreeGaussians")
    fidx, fw = r.skin(UsdSkel.BindingAPI(fp), "FreeGaussians")
    K = fidx.shape[1]  # the keypoints share the free Gaussians' influence count
    kp_idx = r.attr_rows(sp, "dwg:keypointJointIndices", "Skeleton", np.int32, K)
    kp_w = r.attr_rows(sp, "dwg:keypointJointWeights", "Skeleton", np.float32, K)
    skeleton = Skeleton(joint_names, parents, rest_joints, bind_t, keypoints, kp_idx, kp_w)

    *gaussians, deg = _read_gaussians(r, fp, "FreeGaussians")
    free = FreeGaussians(*gaussians, fidx, fw)
    bpr = r.prim(f"{ROOT_PATH}/BoundGaussians", "BoundGaussians")
    *gaussians, bdeg = _read_gaussians(r, bpr, "BoundGaussians")
    if bdeg != deg:
        raise AssetError.at(path, "BoundGaussians.radiance:sphericalHarmonicsDegree", "differs from FreeGaussians", FIX)
    btri = r.array(r.get(bpr, "dwg:triangles"), np.int32, "BoundGaussians.dwg:triangles").ravel()
    bbar = r.attr_rows(bpr, "dwg:barycentrics", "BoundGaussians", np.float32, 3)
    bound = BoundGaussians(*gaussians, btri, bbar)

    expr_names = tuple(r.get(rp, "dwg:expressionNames") or ())
    parts = tuple(_read_part(r, child, expr_names)
                  for child in r.prim(f"{ROOT_PATH}/Parts", "Parts").GetChildren())

    def optional(name):
        return r.get(rp, name, required=False)

    asset = AvatarAsset(
        skeleton=skeleton, free=free, bound=bound, parts=parts, expression_names=expr_names, graphs=graphs,
        sh_degree=deg, prompt=str(optional("dwg:prompt") or ""), body_model=str(optional("dwg:bodyModel") or ""),
        body_model_is_free=bool(optional("dwg:bodyModelIsFree")), body_source=str(optional("dwg:bodySource") or ""),
        betas=r.array(optional("dwg:betas") or [], np.float32, "dwg:betas").ravel(), format_version=version,
    )
    validate(asset, path)
    return asset


def validate_package(path) -> list:
    """Run usd-core's validators on a written package; return [(error name, message), ...]."""
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    stage = Usd.Stage.Open(os.fspath(path))
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [(e.GetName(), e.GetMessage()) for e in errors]

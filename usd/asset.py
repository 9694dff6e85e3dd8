"""The avatar asset: one ``.usdz`` package holding a whole animatable Gaussian avatar.

Layout of the package (format version 1)::

    avatar.usdc                      the stage (metersPerUnit 1, upAxis Y, defaultPrim /Avatar)
    graphs/skinning.onnx             LBS + mesh-bound posing, a pure function of its inputs
    graphs/nrdeform.onnx             non-rigid deformation (identity until Stage II)

    /Avatar                          SkelRoot; dwg:formatVersion, dwg:prompt, dwg:bodyModel,
                                     dwg:bodyModelIsFree, dwg:bodySource, dwg:betas,
                                     dwg:graphs:skinning / dwg:graphs:nrdeform (asset paths)
      Skeleton                       UsdSkel.Skeleton, 55 SMPL-X joints (joint paths follow the
                                     parents), restTransforms (local, zero pose), bindTransforms
                                     (world, canonical pose), dwg:keypoints* (the 89 non-kinematic
                                     outputs of the 144 SMPL-X joints, with their skin weights)
      FreeGaussians                  UsdVol.ParticleField3DGaussianSplat + UsdSkel.BindingAPI:
                                     primvars:skel:jointIndices / jointWeights, elementSize K
      BoundGaussians                 ParticleField3DGaussianSplat riding on the part meshes:
                                     dwg:triangles (index into the parts' triangles, concatenated
                                     in prim order) and dwg:barycentrics
      Parts/<name>                   UsdGeom.Mesh + UsdSkel.BindingAPI (exact per-vertex joint
                                     weights) with expression BlendShape children

Conventions: all geometry is in the avatar's canonical (bind) space, metres, y up, facing +Z.
Quaternions are wxyz in this dataclass (USD's numpy view of quatf is xyzw; we swap on the way).
Scales and opacities are linear. SH coefficients are (N, (d+1)^2, 3), DC first, particle-major.

One home per array: every per-Gaussian and per-vertex array lives in the USD stage; the ONNX
graphs hold only code and small constants and take those arrays as inputs at load time.
Canonical positions/orientations of the bound Gaussians are stored too (ordinary USD tools
show them); they are derived from the part meshes, and the reader checks they agree.

This module imports numpy and pxr only (it is the bottom of dwg's import chain).
"""
from __future__ import annotations

import os
import posixpath
import tempfile
import zipfile
from dataclasses import dataclass, field

import numpy as np

from dwg.usd.errors import DwgError

FORMAT_VERSION = 1
# Free Gaussians keep their K strongest joint influences, renormalised to sum to one.
FREE_INFLUENCES = 8
ROOT_PATH = "/Avatar"
STAGE_NAME = "avatar.usdc"
GRAPH_NAMES = ("skinning", "nrdeform")


class AssetError(DwgError):
    """An avatar file is malformed or cannot be written (the message names file, field and fix)."""


@dataclass
class PartMesh:
    """A template part (hand or face) that mesh-bound Gaussians ride on.

    points: (V, 3) float32 canonical vertices (avatar's own shape applied).
    faces: (F, 3) int32 triangles.
    joint_indices, joint_weights: (V, Kp) int32 / float32, exact LBS weights (rows sum to 1).
    expression_offsets: (E, V, 3) float32 expression blend shapes (vertex offsets per unit).
    """

    name: str
    points: np.ndarray
    faces: np.ndarray
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    expression_offsets: np.ndarray


@dataclass
class AvatarAsset:
    """Everything an avatar file holds, as plain numpy arrays (shapes named per field).

    J joints (55), N free Gaussians, M mesh-bound Gaussians, C = (sh_degree + 1)^2, E expressions.
    """

    joint_names: tuple            # (J,) str
    parents: np.ndarray           # (J,) int32, -1 for the root
    rest_joints: np.ndarray       # (J, 3) float32 zero-pose joint positions
    bind_transforms: np.ndarray   # (J, 4, 4) float64 canonical joint-to-world (column vectors)
    keypoints: np.ndarray         # (P, 3) float32 canonical positions of the non-kinematic joints
    keypoint_joint_indices: np.ndarray  # (P, K) int32
    keypoint_joint_weights: np.ndarray  # (P, K) float32
    free_positions: np.ndarray    # (N, 3) float32
    free_orientations: np.ndarray  # (N, 4) float32 wxyz
    free_scales: np.ndarray       # (N, 3) float32 linear
    free_opacities: np.ndarray    # (N,) float32 linear
    free_sh: np.ndarray           # (N, C, 3) float32
    free_joint_indices: np.ndarray  # (N, K) int32
    free_joint_weights: np.ndarray  # (N, K) float32
    bound_positions: np.ndarray   # (M, 3) float32
    bound_orientations: np.ndarray  # (M, 4) float32 wxyz
    bound_scales: np.ndarray      # (M, 3) float32
    bound_opacities: np.ndarray   # (M,) float32
    bound_sh: np.ndarray          # (M, C, 3) float32
    bound_triangles: np.ndarray   # (M,) int32 into the parts' triangles, concatenated in order
    bound_barycentrics: np.ndarray  # (M, 3) float32
    parts: tuple                  # PartMesh, ...
    expression_names: tuple       # (E,) str
    graphs: dict                  # name -> ONNX bytes, names GRAPH_NAMES
    sh_degree: int = 0
    prompt: str = ""
    body_model: str = ""
    body_model_is_free: bool = True
    body_source: str = ""
    betas: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    format_version: int = FORMAT_VERSION

    @property
    def num_free(self) -> int:
        return int(self.free_positions.shape[0])

    @property
    def num_bound(self) -> int:
        return int(self.bound_positions.shape[0])

    def part_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """The parts concatenated: points (Vp, 3) and faces (Fp, 3) indexing them."""
        pts, tris, off = [], [], 0
        for p in self.parts:
            pts.append(p.points)
            tris.append(p.faces + off)
            off += p.points.shape[0]
        if not pts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
        return np.concatenate(pts), np.concatenate(tris).astype(np.int32)


# --------------------------------------------------------------------------- validation


def _err(path, fld, msg, fix):
    return AssetError(f"{path}: {fld}: {msg}; {fix}")


def validate(asset: AvatarAsset, path="<avatar>") -> None:
    """Check shapes, counts, index ranges and finite values; raise AssetError naming the field."""
    fix = "re-export the avatar with dwg-export"

    def arr(name, ndim_shape, dtype_kind):
        a = getattr(asset, name)
        if not isinstance(a, np.ndarray):
            raise _err(path, name, f"expected a numpy array, got {type(a).__name__}", fix)
        if a.ndim != len(ndim_shape) or any(s is not None and s != d for s, d in zip(ndim_shape, a.shape)):
            want = "(" + ", ".join("?" if s is None else str(s) for s in ndim_shape) + ")"
            raise _err(path, name, f"expected shape {want}, got {a.shape}", fix)
        if a.dtype.kind not in dtype_kind:
            raise _err(path, name, f"expected dtype kind {dtype_kind!r}, got {a.dtype}", fix)
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise _err(path, name, "holds NaN or infinite values", fix)
        return a

    if asset.format_version != FORMAT_VERSION:
        raise _err(path, "dwg:formatVersion", f"version {asset.format_version} is not supported "
                   f"(this dwg reads version {FORMAT_VERSION})", "re-export the avatar with this dwg")
    J = len(asset.joint_names)
    if J == 0:
        raise _err(path, "Skeleton.joints", "no joints", fix)
    par = arr("parents", (J,), "iu")
    if par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, J)):
        raise _err(path, "Skeleton.joints", "parents must come before their children, root first", fix)
    arr("rest_joints", (J, 3), "f")
    arr("bind_transforms", (J, 4, 4), "f")
    if not np.allclose(asset.bind_transforms[:, 3], [0, 0, 0, 1]):
        raise _err(path, "Skeleton.bindTransforms", "last row must be (0, 0, 0, 1)", fix)
    kp = arr("keypoints", (None, 3), "f")
    K = asset.free_joint_indices.shape[1] if asset.free_joint_indices.ndim == 2 else None
    arr("keypoint_joint_indices", (kp.shape[0], K), "iu")
    arr("keypoint_joint_weights", (kp.shape[0], K), "f")
    C = (int(asset.sh_degree) + 1) ** 2
    if not 0 <= int(asset.sh_degree) <= 3:
        raise _err(path, "radiance:sphericalHarmonicsDegree", f"must be 0..3, got {asset.sh_degree}", fix)
    for pre in ("free", "bound"):
        n = getattr(asset, f"{pre}_positions").shape[0] if getattr(asset, f"{pre}_positions").ndim else -1
        arr(f"{pre}_positions", (None, 3), "f")
        arr(f"{pre}_orientations", (n, 4), "f")
        arr(f"{pre}_scales", (n, 3), "f")
        arr(f"{pre}_opacities", (n,), "f")
        arr(f"{pre}_sh", (n, C, 3), "f")
        q = getattr(asset, f"{pre}_orientations")
        if n and np.abs(np.linalg.norm(q, axis=1) - 1).max() > 1e-3:
            raise _err(path, f"{pre}_orientations", "quaternions must have unit length", fix)
        if n and (getattr(asset, f"{pre}_scales").min() < 0 or getattr(asset, f"{pre}_opacities").min() < 0):
            raise _err(path, f"{pre}_scales/opacities", "must be non-negative (they are linear)", fix)
    N = asset.num_free
    arr("free_joint_indices", (N, None), "iu")
    arr("free_joint_weights", (N, asset.free_joint_indices.shape[1]), "f")
    for pre in ("free", "keypoint"):
        idx, w = getattr(asset, f"{pre}_joint_indices"), getattr(asset, f"{pre}_joint_weights")
        if idx.size and (idx.min() < 0 or idx.max() >= J):
            raise _err(path, f"{pre}_joint_indices", f"joint index outside 0..{J - 1}", fix)
        if w.shape[0] and (w.min() < 0 or np.abs(w.sum(1) - 1).max() > 1e-4):
            raise _err(path, f"{pre}_joint_weights", "weights must be non-negative and sum to 1", fix)
    E = len(asset.expression_names)
    if not asset.parts:
        raise _err(path, "Parts", "no part meshes", fix)
    for p in asset.parts:
        f = f"Parts/{p.name}"
        for nm, shape, kind in (("points", (None, 3), "f"), ("faces", (None, 3), "iu")):
            a = getattr(p, nm)
            if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind not in kind:
                raise _err(path, f"{f}.{nm}", f"expected (?, 3) {kind} array", fix)
        V = p.points.shape[0]
        if not np.isfinite(p.points).all():
            raise _err(path, f"{f}.points", "holds NaN or infinite values", fix)
        if p.faces.size and (p.faces.min() < 0 or p.faces.max() >= V):
            raise _err(path, f"{f}.faceVertexIndices", f"vertex index outside 0..{V - 1}", fix)
        if (p.joint_indices.ndim != 2 or p.joint_indices.shape[0] != V or p.joint_weights.shape != p.joint_indices.shape):
            raise _err(path, f"{f}.primvars:skel:joint*", f"expected (V={V}, K) joint indices and weights", fix)
        if p.joint_indices.size and (p.joint_indices.min() < 0 or p.joint_indices.max() >= J):
            raise _err(path, f"{f}.primvars:skel:jointIndices", f"joint index outside 0..{J - 1}", fix)
        if not np.isfinite(p.joint_weights).all() or np.abs(p.joint_weights.sum(1) - 1).max() > 1e-4:
            raise _err(path, f"{f}.primvars:skel:jointWeights", "weights must be finite and sum to 1", fix)
        if p.expression_offsets.shape != (E, V, 3) or not np.isfinite(p.expression_offsets).all():
            raise _err(path, f"{f}.blendShapes", f"expected finite offsets of shape ({E}, {V}, 3), "
                       f"got {p.expression_offsets.shape}", fix)
    M = asset.num_bound
    arr("bound_triangles", (M,), "iu")
    arr("bound_barycentrics", (M, 3), "f")
    pts, tris = asset.part_triangles()
    if M and (asset.bound_triangles.min() < 0 or asset.bound_triangles.max() >= tris.shape[0]):
        raise _err(path, "BoundGaussians.dwg:triangles", f"triangle index outside 0..{tris.shape[0] - 1}", fix)
    if M:
        canon = np.einsum("mk,mkc->mc", asset.bound_barycentrics, pts[tris[asset.bound_triangles]])
        if np.abs(canon - asset.bound_positions).max() > 1e-4:
            raise _err(path, "BoundGaussians.positions", "do not lie at their barycentrics on the part meshes", fix)
    for name in GRAPH_NAMES:
        g = asset.graphs.get(name) if isinstance(asset.graphs, dict) else None
        if not isinstance(g, (bytes, bytearray)) or not g:
            raise _err(path, f"dwg:graphs:{name}", "missing ONNX graph", fix)
    if not isinstance(asset.betas, np.ndarray) or asset.betas.ndim != 1 or not np.isfinite(asset.betas).all():
        raise _err(path, "dwg:betas", "expected a finite 1-d array", fix)


# --------------------------------------------------------------------------- writing


def _joint_paths(names, parents):
    paths = []
    for j, n in enumerate(names):
        paths.append(n if parents[j] < 0 else f"{paths[parents[j]]}/{n}")
    return paths


def _local_rest(rest_joints, parents):
    """Zero-pose local transforms: identity rotation, translation from the parent."""
    J = rest_joints.shape[0]
    m = np.tile(np.eye(4), (J, 1, 1))
    m[:, :3, 3] = rest_joints
    m[1:, :3, 3] -= rest_joints[parents[1:]]
    return m


def _build_stage(asset: AvatarAsset, layer_path: str, graph_paths: dict):
    from pxr import Sdf, Usd, UsdGeom, UsdSkel, UsdVol, Vt

    stage = Usd.Stage.CreateNew(layer_path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdSkel.Root.Define(stage, ROOT_PATH)
    stage.SetDefaultPrim(root.GetPrim())
    rp = root.GetPrim()
    T = Sdf.ValueTypeNames

    def attr(prim, name, typ, value):
        prim.CreateAttribute(name, typ, custom=True).Set(value)

    attr(rp, "dwg:formatVersion", T.Int, int(asset.format_version))
    attr(rp, "dwg:prompt", T.String, str(asset.prompt))
    attr(rp, "dwg:bodyModel", T.String, str(asset.body_model))
    attr(rp, "dwg:bodyModelIsFree", T.Bool, bool(asset.body_model_is_free))
    attr(rp, "dwg:bodySource", T.String, str(asset.body_source))
    attr(rp, "dwg:betas", T.FloatArray, Vt.FloatArray.FromNumpy(np.asarray(asset.betas, np.float32)))
    attr(rp, "dwg:freeInfluences", T.Int, int(asset.free_joint_indices.shape[1]))
    for name, p in graph_paths.items():
        attr(rp, f"dwg:graphs:{name}", T.Asset, Sdf.AssetPath(p))

    skel = UsdSkel.Skeleton.Define(stage, f"{ROOT_PATH}/Skeleton")
    parents = np.asarray(asset.parents)
    skel.CreateJointsAttr(_joint_paths(asset.joint_names, parents))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(
        np.ascontiguousarray(_local_rest(asset.rest_joints.astype(np.float64), parents).transpose(0, 2, 1))))
    # Gf matrices are row-vector (translation in the last row): store the transpose.
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(
        np.ascontiguousarray(asset.bind_transforms.astype(np.float64).transpose(0, 2, 1))))
    sp = skel.GetPrim()
    attr(sp, "dwg:restJoints", T.Point3fArray, Vt.Vec3fArray.FromNumpy(asset.rest_joints.astype(np.float32)))
    attr(sp, "dwg:keypoints", T.Point3fArray, Vt.Vec3fArray.FromNumpy(asset.keypoints.astype(np.float32)))
    attr(sp, "dwg:keypointJointIndices", T.IntArray,
         Vt.IntArray.FromNumpy(asset.keypoint_joint_indices.astype(np.int32).ravel()))
    attr(sp, "dwg:keypointJointWeights", T.FloatArray,
         Vt.FloatArray.FromNumpy(asset.keypoint_joint_weights.astype(np.float32).ravel()))
    skel_path = skel.GetPath()

    def splats(path, pre):
        pf = UsdVol.ParticleField3DGaussianSplat.Define(stage, path)
        pos = getattr(asset, f"{pre}_positions").astype(np.float32)
        pf.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(pos))
        q = getattr(asset, f"{pre}_orientations").astype(np.float32)
        pf.CreateOrientationsAttr(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(q[:, [1, 2, 3, 0]])))
        pf.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(getattr(asset, f"{pre}_scales").astype(np.float32)))
        pf.CreateOpacitiesAttr(Vt.FloatArray.FromNumpy(getattr(asset, f"{pre}_opacities").astype(np.float32)))
        pf.CreateRadianceSphericalHarmonicsDegreeAttr(int(asset.sh_degree))
        sh = getattr(asset, f"{pre}_sh").astype(np.float32).reshape(-1, 3)
        pf.CreateRadianceSphericalHarmonicsCoefficientsAttr(Vt.Vec3fArray.FromNumpy(sh))
        if len(pos):
            lo, hi = pos.min(0), pos.max(0)
            pf.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi])))
        return pf

    free = splats(f"{ROOT_PATH}/FreeGaussians", "free")
    fb = UsdSkel.BindingAPI.Apply(free.GetPrim())
    fb.CreateSkeletonRel().SetTargets([skel_path])
    K = asset.free_joint_indices.shape[1]
    fb.CreateJointIndicesPrimvar(False, K).Set(Vt.IntArray.FromNumpy(asset.free_joint_indices.astype(np.int32).ravel()))
    fb.CreateJointWeightsPrimvar(False, K).Set(Vt.FloatArray.FromNumpy(asset.free_joint_weights.astype(np.float32).ravel()))

    bound = splats(f"{ROOT_PATH}/BoundGaussians", "bound")
    bp = bound.GetPrim()
    attr(bp, "dwg:triangles", T.IntArray, Vt.IntArray.FromNumpy(asset.bound_triangles.astype(np.int32)))
    attr(bp, "dwg:barycentrics", T.Float3Array, Vt.Vec3fArray.FromNumpy(asset.bound_barycentrics.astype(np.float32)))

    UsdGeom.Scope.Define(stage, f"{ROOT_PATH}/Parts")
    names = list(asset.expression_names)
    for part in asset.parts:
        mesh = UsdGeom.Mesh.Define(stage, f"{ROOT_PATH}/Parts/{part.name}")
        mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(part.points.astype(np.float32)))
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(part.faces.shape[0], 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(part.faces.astype(np.int32).ravel()))
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mb = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
        mb.CreateSkeletonRel().SetTargets([skel_path])
        kp = part.joint_indices.shape[1]
        mb.CreateJointIndicesPrimvar(False, kp).Set(Vt.IntArray.FromNumpy(part.joint_indices.astype(np.int32).ravel()))
        mb.CreateJointWeightsPrimvar(False, kp).Set(Vt.FloatArray.FromNumpy(part.joint_weights.astype(np.float32).ravel()))
        # Only shapes that move this part are authored; the rest are zero by construction.
        used, targets = [], []
        for e, nm in enumerate(names):
            off = part.expression_offsets[e]
            nz = np.flatnonzero(np.any(off != 0, axis=1)).astype(np.int32)
            if nz.size == 0:
                continue
            bs = UsdSkel.BlendShape.Define(stage, mesh.GetPath().AppendChild(nm))
            bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(off[nz].astype(np.float32))))
            bs.CreatePointIndicesAttr(Vt.IntArray.FromNumpy(nz))
            used.append(nm)
            targets.append(bs.GetPath())
        if used:
            mb.CreateBlendShapesAttr(used)
            mb.CreateBlendShapeTargetsRel().SetTargets(targets)
    # The full expression list, in the order the skinning graph takes coefficients.
    attr(rp, "dwg:expressionNames", T.TokenArray, names)
    stage.GetRootLayer().Save()


def publish(tmp: str, path: str) -> None:
    """Rename a finished temporary file onto ``path`` with ordinary permissions (mkstemp makes 0600)."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def check_output_path(path, fld: str = "output path") -> str:
    """The folder a file at ``path`` would be written into; AssetError if it cannot be (cheap, so
    callers run it before expensive work)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        raise AssetError(f"{path}: {fld}: is a folder; name the file to write")
    out_dir = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(out_dir) or not os.access(out_dir, os.W_OK):
        raise AssetError(f"{path}: {fld}: folder {out_dir} does not exist or is not writable; "
                         "choose a writable location")
    return out_dir


def write_avatar(asset: AvatarAsset, path) -> None:
    """Write ``asset`` as a .usdz package at ``path`` (atomically: temp name, then rename)."""
    from pxr import Sdf

    path = os.fspath(path)
    validate(asset, path)
    out_dir = check_output_path(path)
    with tempfile.TemporaryDirectory(prefix="dwg-usd-") as tmp:
        graph_paths = {}
        for name in GRAPH_NAMES:
            rel = f"graphs/{name}.onnx"
            os.makedirs(os.path.join(tmp, "graphs"), exist_ok=True)
            with open(os.path.join(tmp, rel), "wb") as f:
                f.write(bytes(asset.graphs[name]))
            graph_paths[name] = rel
        _build_stage(asset, os.path.join(tmp, STAGE_NAME), graph_paths)
        try:  # os.access can say yes where creating a file still fails (e.g. /proc, a read-only mount)
            fd, tmp_out = tempfile.mkstemp(prefix=".tmp-", suffix=".usdz", dir=out_dir)
        except OSError as e:
            raise AssetError(f"{path}: output path: cannot create a file in {out_dir} ({e.strerror}); "
                             "choose a writable location") from None
        os.close(fd)
        try:
            w = Sdf.ZipFileWriter.CreateNew(tmp_out)
            w.AddFile(os.path.join(tmp, STAGE_NAME), STAGE_NAME)  # the first entry is the root layer
            for rel in graph_paths.values():
                w.AddFile(os.path.join(tmp, rel), rel)
            w.Save()
            publish(tmp_out, path)
        except BaseException:
            if os.path.exists(tmp_out):
                os.unlink(tmp_out)
            raise


# --------------------------------------------------------------------------- reading


def _package_entry(path, fld, asset_path, names):
    """Resolve an asset path inside the package; refuse anything that points outside it."""
    p = asset_path.replace("\\", "/")
    if (not p or p.startswith("/") or ":" in p or ".." in p.split("/")
            or posixpath.normpath(p) != p):
        raise _err(path, fld, f"asset path {asset_path!r} points outside the package",
                   "only package-relative paths are allowed")
    if p not in names:
        raise _err(path, fld, f"asset path {asset_path!r} is not in the package", "re-export the avatar")
    return p


def _open_package(path) -> dict:
    """Check the package's layout; return its entries other than the stage (name -> bytes)."""
    try:
        zf = zipfile.ZipFile(path)
    except FileNotFoundError:
        raise AssetError(f"{path}: file: does not exist; pass the path of an avatar .usdz") from None
    except IsADirectoryError:
        raise AssetError(f"{path}: file: is a folder; pass the path of an avatar .usdz") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as e:
        raise AssetError(f"{path}: file: not a .usdz package ({e}); pass an avatar written by dwg-export") from None
    with zf:
        names = zf.namelist()
        if not names or names[0] != STAGE_NAME:
            raise AssetError(f"{path}: {STAGE_NAME}: the package does not start with the avatar stage; "
                             "pass an avatar written by dwg-export")
        # Before testzip: only stored entries are read, so no decompressor error can escape.
        if any(i.compress_type != zipfile.ZIP_STORED for i in zf.infolist()):
            raise AssetError(f"{path}: file: usdz entries must be stored uncompressed; re-export the avatar")
        try:
            bad = zf.testzip()
        except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
            raise AssetError(f"{path}: file: not a .usdz package ({e}); pass an avatar written by dwg-export") from None
        if bad is not None:
            raise AssetError(f"{path}: {bad}: corrupt package entry; re-export the avatar")
        if zf.read(STAGE_NAME)[:8] != b"PXR-USDC":
            raise AssetError(f"{path}: {STAGE_NAME}: not a USD crate file; re-export the avatar")
        return {n: zf.read(n) for n in names[1:]}


def read_avatar(path) -> AvatarAsset:
    """Read and validate an avatar package written by :func:`write_avatar`."""
    from pxr import Tf, Usd, UsdGeom, UsdSkel

    path = os.fspath(path)
    entries = _open_package(path)
    try:
        stage = Usd.Stage.Open(path, Usd.Stage.LoadAll)
    except Tf.ErrorException as e:
        raise AssetError(f"{path}: {STAGE_NAME}: USD cannot open the stage ({str(e).strip().splitlines()[-1]}); "
                         "re-export the avatar") from None
    if stage is None:
        raise AssetError(f"{path}: {STAGE_NAME}: USD cannot open the stage; re-export the avatar")
    fix = "re-export the avatar with dwg-export"

    def prim(p, fld):
        pr = stage.GetPrimAtPath(p)
        if not pr or not pr.IsValid():
            raise _err(path, fld, f"prim {p} is missing", fix)
        return pr

    def get(pr, name, fld=None, required=True):
        a = pr.GetAttribute(name)
        v = a.Get() if a and a.HasAuthoredValue() else None
        if v is None and required:
            raise _err(path, fld or f"{pr.GetPath()}.{name}", "attribute is missing", fix)
        return v

    def np_(v, dtype, fld):
        try:
            a = np.array(v, dtype=dtype)
        except (TypeError, ValueError) as e:
            raise _err(path, fld, f"unreadable values ({e})", fix) from None
        return a

    def shaped(flat, cols, fld):
        if cols <= 0 or flat.size % cols:
            raise _err(path, fld, f"{flat.size} values do not split into rows of {cols}", fix)
        return flat.reshape(-1, cols)

    rp = prim(ROOT_PATH, "/Avatar")
    version = get(rp, "dwg:formatVersion")
    if not isinstance(version, int) or version != FORMAT_VERSION:
        raise _err(path, "dwg:formatVersion", f"version {version!r} is not supported "
                   f"(this dwg reads version {FORMAT_VERSION})", "re-export the avatar with this dwg")
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y or UsdGeom.GetStageMetersPerUnit(stage) != 1.0:
        raise _err(path, "stage metadata", "expected upAxis Y and metersPerUnit 1", fix)
    graphs = {}
    for name in GRAPH_NAMES:
        ap = get(rp, f"dwg:graphs:{name}")
        graphs[name] = entries[_package_entry(path, f"dwg:graphs:{name}", ap.path, entries)]

    skel = UsdSkel.Skeleton(prim(f"{ROOT_PATH}/Skeleton", "Skeleton"))
    jpaths = list(skel.GetJointsAttr().Get() or [])
    J = len(jpaths)
    joint_names = tuple(p.split("/")[-1] for p in jpaths)
    index = {p: i for i, p in enumerate(jpaths)}
    parents = np.array([index.get(p.rsplit("/", 1)[0], -2) if "/" in p else -1 for p in jpaths], np.int32)
    if np.any(parents == -2):
        raise _err(path, "Skeleton.joints", "a joint path names a parent that is not a joint", fix)
    bind = skel.GetBindTransformsAttr().Get()
    rest = skel.GetRestTransformsAttr().Get()
    if bind is None or rest is None or len(bind) != J or len(rest) != J:
        raise _err(path, "Skeleton.bindTransforms/restTransforms", f"expected {J} matrices each", fix)
    bind_t = np_(bind, np.float64, "Skeleton.bindTransforms").reshape(J, 4, 4).transpose(0, 2, 1).copy()
    sp = skel.GetPrim()
    rest_joints = shaped(np_(get(sp, "dwg:restJoints"), np.float32, "Skeleton.dwg:restJoints").ravel(), 3,
                         "Skeleton.dwg:restJoints")
    keypoints = shaped(np_(get(sp, "dwg:keypoints"), np.float32, "Skeleton.dwg:keypoints").ravel(), 3,
                       "Skeleton.dwg:keypoints")

    fp = prim(f"{ROOT_PATH}/FreeGaussians", "FreeGaussians")
    fb = UsdSkel.BindingAPI(fp)
    jip, jwp = fb.GetJointIndicesPrimvar(), fb.GetJointWeightsPrimvar()
    if not jip or not jwp or jip.Get() is None or jwp.Get() is None:
        raise _err(path, "FreeGaussians.primvars:skel:jointIndices/jointWeights", "missing", fix)
    K = int(jip.GetElementSize())
    kp_idx = shaped(np_(get(sp, "dwg:keypointJointIndices"), np.int32, "Skeleton.dwg:keypointJointIndices"), K,
                    "Skeleton.dwg:keypointJointIndices")
    kp_w = shaped(np_(get(sp, "dwg:keypointJointWeights"), np.float32, "Skeleton.dwg:keypointJointWeights"), K,
                  "Skeleton.dwg:keypointJointWeights")

    def splats(pr, label):
        pos = shaped(np_(get(pr, "positions", f"{label}.positions"), np.float32, f"{label}.positions").ravel(), 3,
                     f"{label}.positions")
        q = shaped(np_(get(pr, "orientations", f"{label}.orientations"), np.float32, f"{label}.orientations").ravel(),
                   4, f"{label}.orientations")[:, [3, 0, 1, 2]].copy()
        sc = shaped(np_(get(pr, "scales", f"{label}.scales"), np.float32, f"{label}.scales").ravel(), 3,
                    f"{label}.scales")
        op = np_(get(pr, "opacities", f"{label}.opacities"), np.float32, f"{label}.opacities").ravel()
        deg = get(pr, "radiance:sphericalHarmonicsDegree", f"{label}.radiance:sphericalHarmonicsDegree")
        if not isinstance(deg, int) or not 0 <= deg <= 3:
            raise _err(path, f"{label}.radiance:sphericalHarmonicsDegree", f"must be 0..3, got {deg!r}", fix)
        sh = np_(get(pr, "radiance:sphericalHarmonicsCoefficients", f"{label}.radiance:sphericalHarmonicsCoefficients"),
                 np.float32, f"{label}.radiance:sphericalHarmonicsCoefficients").ravel()
        C = (deg + 1) ** 2
        if sh.size != pos.shape[0] * C * 3:
            raise _err(path, f"{label}.radiance:sphericalHarmonicsCoefficients",
                       f"expected {pos.shape[0]} x {C} coefficients, got {sh.size // 3}", fix)
        return pos, q, sc, op, sh.reshape(pos.shape[0], C, 3), deg

    fpos, fq, fsc, fop, fsh, deg = splats(fp, "FreeGaussians")
    fidx = shaped(np_(jip.Get(), np.int32, "FreeGaussians.primvars:skel:jointIndices"), K,
                  "FreeGaussians.primvars:skel:jointIndices")
    fw = shaped(np_(jwp.Get(), np.float32, "FreeGaussians.primvars:skel:jointWeights"), K,
                "FreeGaussians.primvars:skel:jointWeights")
    bpr = prim(f"{ROOT_PATH}/BoundGaussians", "BoundGaussians")
    bpos, bq, bsc, bop, bsh, bdeg = splats(bpr, "BoundGaussians")
    if bdeg != deg:
        raise _err(path, "BoundGaussians.radiance:sphericalHarmonicsDegree", "differs from FreeGaussians", fix)
    btri = np_(get(bpr, "dwg:triangles"), np.int32, "BoundGaussians.dwg:triangles").ravel()
    bbar = shaped(np_(get(bpr, "dwg:barycentrics"), np.float32, "BoundGaussians.dwg:barycentrics").ravel(), 3,
                  "BoundGaussians.dwg:barycentrics")

    expr_names = tuple(get(rp, "dwg:expressionNames") or ())
    parts = []
    scope = prim(f"{ROOT_PATH}/Parts", "Parts")
    for child in scope.GetChildren():
        label = f"Parts/{child.GetName()}"
        if not child.IsA(UsdGeom.Mesh):
            raise _err(path, label, "expected a Mesh", fix)
        mesh = UsdGeom.Mesh(child)
        pts = shaped(np_(mesh.GetPointsAttr().Get(), np.float32, f"{label}.points").ravel(), 3, f"{label}.points")
        counts = np_(mesh.GetFaceVertexCountsAttr().Get(), np.int32, f"{label}.faceVertexCounts")
        if counts.size and np.any(counts != 3):
            raise _err(path, f"{label}.faceVertexCounts", "part meshes must be triangles", fix)
        faces = shaped(np_(mesh.GetFaceVertexIndicesAttr().Get(), np.int32, f"{label}.faceVertexIndices"), 3,
                       f"{label}.faceVertexIndices")
        if faces.shape[0] != counts.size:
            raise _err(path, f"{label}.faceVertexIndices", "count disagrees with faceVertexCounts", fix)
        mb = UsdSkel.BindingAPI(child)
        ji, jw = mb.GetJointIndicesPrimvar(), mb.GetJointWeightsPrimvar()
        if not ji or not jw or ji.Get() is None or jw.Get() is None:
            raise _err(path, f"{label}.primvars:skel:jointIndices/jointWeights", "missing", fix)
        kpart = int(ji.GetElementSize())
        pidx = shaped(np_(ji.Get(), np.int32, f"{label}.primvars:skel:jointIndices"), kpart,
                      f"{label}.primvars:skel:jointIndices")
        pw = shaped(np_(jw.Get(), np.float32, f"{label}.primvars:skel:jointWeights"), kpart,
                    f"{label}.primvars:skel:jointWeights")
        offsets = np.zeros((len(expr_names), pts.shape[0], 3), np.float32)
        shapes = list(mb.GetBlendShapesAttr().Get() or [])
        targets = mb.GetBlendShapeTargetsRel().GetTargets() if shapes else []
        if len(shapes) != len(targets):
            raise _err(path, f"{label}.skel:blendShapes", "names and targets differ in count", fix)
        for nm, tp in zip(shapes, targets):
            if nm not in expr_names:
                raise _err(path, f"{label}.skel:blendShapes", f"{nm!r} is not in dwg:expressionNames", fix)
            bs = UsdSkel.BlendShape(stage.GetPrimAtPath(tp))
            if not bs:
                raise _err(path, f"{label}.skel:blendShapeTargets", f"{tp} is not a BlendShape", fix)
            off = shaped(np_(bs.GetOffsetsAttr().Get(), np.float32, f"{tp}.offsets").ravel(), 3, f"{tp}.offsets")
            ids = np_(bs.GetPointIndicesAttr().Get(), np.int64, f"{tp}.pointIndices").ravel()
            if ids.shape[0] != off.shape[0] or (ids.size and (ids.min() < 0 or ids.max() >= pts.shape[0])):
                raise _err(path, f"{tp}.pointIndices", "indices do not match the offsets or the mesh", fix)
            offsets[expr_names.index(nm), ids] = off
        parts.append(PartMesh(child.GetName(), pts, faces, pidx, pw, offsets))

    betas = np_(get(rp, "dwg:betas", required=False) or [], np.float32, "dwg:betas").ravel()
    asset = AvatarAsset(
        joint_names=joint_names, parents=parents, rest_joints=rest_joints, bind_transforms=bind_t,
        keypoints=keypoints, keypoint_joint_indices=kp_idx, keypoint_joint_weights=kp_w,
        free_positions=fpos, free_orientations=fq, free_scales=fsc, free_opacities=fop, free_sh=fsh,
        free_joint_indices=fidx, free_joint_weights=fw,
        bound_positions=bpos, bound_orientations=bq, bound_scales=bsc, bound_opacities=bop, bound_sh=bsh,
        bound_triangles=btri, bound_barycentrics=bbar, parts=tuple(parts), expression_names=expr_names,
        graphs=graphs, sh_degree=deg, prompt=str(get(rp, "dwg:prompt", required=False) or ""),
        body_model=str(get(rp, "dwg:bodyModel", required=False) or ""),
        body_model_is_free=bool(get(rp, "dwg:bodyModelIsFree", required=False)),
        body_source=str(get(rp, "dwg:bodySource", required=False) or ""),
        betas=betas, format_version=version,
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

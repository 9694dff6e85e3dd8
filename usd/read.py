"""Reading an avatar: the .usdz package checked, its stage turned into an :class:`AvatarAsset`.

The layout is described in :mod:`dwg.usd.schema`. Every refusal is one :class:`AssetError`
naming the file, the prim or attribute, and the fix. Imports numpy and pxr only.
"""
from __future__ import annotations

import os
import posixpath
import stat
import struct
import zipfile

import numpy as np

from dwg.usd.errors import AssetError
from dwg.usd.schema import (
    BODY_PART, FIX, FORMAT_VERSION, ROOT_PATH, STAGE_NAME, AvatarAsset, BoundGaussians, FreeGaussians, GraphRecord,
    PartMesh, Skeleton, validate,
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


# Bounds on a package, checked before its contents are parsed: a dwg avatar has a handful of
# entries and a few hundred layer specs; anything far past that is refused, not explored.
MAX_PACKAGE_BYTES = 4 << 30
MAX_ENTRIES = 64
MAX_SPECS = 20_000
MAX_VALUES = 64_000_000  # elements of one array attribute (16M Gaussians' positions)
# Bytes of one graph: a trained avatar's field graph with the paper's hash tables (16 levels x 2^19
# entries x 2 features, float32) is ~100 MB; protobuf caps an ONNX model at 2 GB.
MAX_GRAPH_BYTES = 1 << 30
_EOCD = b"PK\x05\x06"


def check_package_file(path) -> None:
    """The avatar path names a regular file of a sane size (a FIFO or device would block or never end)."""
    fix = "pass the path of an avatar .usdz"
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise AssetError.at(path, "file", "does not exist", fix) from None
    except OSError as e:
        raise AssetError.at(path, "file", f"cannot be inspected ({e.strerror})", fix) from None
    if stat.S_ISDIR(st.st_mode):
        raise AssetError.at(path, "file", "is a folder", fix)
    if not stat.S_ISREG(st.st_mode):
        raise AssetError.at(path, "file", "is not a regular file", fix)
    if st.st_size > MAX_PACKAGE_BYTES:
        raise AssetError.at(path, "file", f"{st.st_size} bytes, more than {MAX_PACKAGE_BYTES}", fix)


def check_zip_layout(path) -> None:
    """Refuse a zip whose directory is oversized, whose names repeat, or whose entries overlap.

    Reads only the end record, the central directory (at most MAX_ENTRIES) and the local headers,
    so the work is bounded whatever the file declares.
    """
    bad = "pass an avatar written by dwg-export"
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        tail_len = min(size, 22 + 65535)
        f.seek(size - tail_len)
        tail = f.read(tail_len)
        at = tail.rfind(_EOCD)
        if at < 0 or len(tail) - at < 22:
            raise AssetError.at(path, "file", "not a .usdz package (no zip end record)", bad)
        _, disk, cd_disk, n_here, n_total, cd_size, cd_offset, _ = struct.unpack("<4sHHHHIIH", tail[at:at + 22])
        if disk or cd_disk or n_here != n_total or n_total in (0, 0xFFFF) or cd_offset == 0xFFFFFFFF:
            raise AssetError.at(path, "file", "not a single-volume zip of a few entries", bad)
        if n_total > MAX_ENTRIES:
            raise AssetError.at(path, "file", f"{n_total} entries, more than {MAX_ENTRIES}", bad)
        if cd_offset + cd_size > size - tail_len + at:
            raise AssetError.at(path, "file", "the zip directory lies outside the file", bad)
    with zipfile.ZipFile(path) as zf:
        infos = zf.infolist()
        names = [i.filename for i in infos]
        if len(set(names)) != len(names):
            dup = next(n for n in names if names.count(n) > 1)
            raise AssetError.at(path, dup, "the package holds this entry twice", bad)
        spans = []
        with open(path, "rb") as f:
            for i in infos:
                f.seek(i.header_offset)
                head = f.read(30)
                if len(head) < 30 or head[:4] != b"PK\x03\x04":
                    raise AssetError.at(path, i.filename, "no local header where the directory says", bad)
                name_len, extra_len = struct.unpack("<HH", head[26:30])
                spans.append((i.header_offset, i.header_offset + 30 + name_len + extra_len + i.compress_size,
                              i.filename))
        spans.sort()
        for (s0, e0, n0), (s1, _, n1) in zip(spans, spans[1:] + [(cd_offset, 0, "zip directory")]):
            if e0 > s1:
                raise AssetError.at(path, n0, f"overlaps {n1} in the zip", bad)


def _asset_paths(value):
    """Every Sdf.AssetPath in a layer value (an asset, an asset array, or a dict/list holding them)."""
    from pxr import Sdf

    if isinstance(value, Sdf.AssetPath):
        yield value.path
    elif isinstance(value, dict):
        for v in value.values():
            yield from _asset_paths(v)
    elif isinstance(value, (list, tuple)) or type(value).__name__ == "AssetPathArray":
        for v in value:
            yield from _asset_paths(v)


def check_layer_self_contained(path, names):
    """Open the package's root layer without composing it; refuse anything that reaches outside.

    No sublayer, reference or payload at all (a dwg avatar has none), no value clips, and every
    asset-valued attribute and metadatum must name an entry of the package. Returns the layer.
    """
    from pxr import Sdf, Tf

    fix = "pass an avatar written by dwg-export (a self-contained package)"
    try:
        layer = Sdf.Layer.FindOrOpen(path)
    except Tf.ErrorException as e:
        raise AssetError.at(path, STAGE_NAME, f"USD cannot read the layer ({str(e).strip().splitlines()[-1]})",
                            "re-export the avatar") from None
    if layer is None:
        raise AssetError.at(path, STAGE_NAME, "USD cannot read the layer", "re-export the avatar")
    deps = list(layer.subLayerPaths) + list(layer.GetCompositionAssetDependencies())
    if deps:
        raise AssetError.at(path, STAGE_NAME, f"the stage composes {deps[0]!r} (a sublayer, reference or payload)",
                            fix)
    specs = []

    def visit(p):
        specs.append(p)
        if len(specs) > MAX_SPECS:
            raise OverflowError

    try:
        layer.Traverse(Sdf.Path.absoluteRootPath, visit)
    except OverflowError:
        raise AssetError.at(path, STAGE_NAME, f"more than {MAX_SPECS} layer specs", fix) from None
    for p in specs:
        spec = layer.GetObjectAtPath(p)
        if spec is None:
            continue
        keys = spec.ListInfoKeys()
        if "clips" in keys or "clipSets" in keys:
            raise AssetError.at(path, str(p), "value clips are not allowed", fix)
        for key in keys:
            if key in ("references", "payload", "inheritPaths", "specializes", "subLayers"):
                continue  # composition arcs: external ones were refused above, internal ones are harmless
            for ap in _asset_paths(spec.GetInfo(key)):
                _package_entry(path, f"{p}.{key}", ap, names)
        if isinstance(spec, Sdf.AttributeSpec) and spec.HasInfo("timeSamples"):
            for t in layer.ListTimeSamplesForPath(p):
                for ap in _asset_paths(layer.QueryTimeSample(p, t)):
                    _package_entry(path, f"{p}.timeSamples", ap, names)
    return layer


def _open_package(path) -> dict:
    """Check the package's layout; return its entries other than the stage (name -> bytes)."""
    not_usdz = "pass an avatar written by dwg-export"
    check_package_file(path)
    try:
        check_zip_layout(path)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, struct.error) as e:
        if isinstance(e, AssetError):
            raise
        raise AssetError.at(path, "file", f"not a .usdz package ({e})", not_usdz) from None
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


def _open_stage(path, layer):
    from pxr import Tf, Usd

    try:
        stage = Usd.Stage.Open(layer, Usd.Stage.LoadAll)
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

    def array(self, v, dtype, fld, limit: int | None = None):
        limit = MAX_VALUES if limit is None else limit
        if v is not None and hasattr(v, "__len__") and len(v) > limit:
            raise AssetError.at(self.path, fld, f"{len(v)} values, more than {limit}", FIX)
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


def _read_header(r: _StageReader, rp):
    """The format version (checked) and the stage metadata (checked)."""
    from pxr import UsdGeom

    version = r.get(rp, "dwg:formatVersion")
    if not isinstance(version, int) or version != FORMAT_VERSION:
        raise AssetError.at(r.path, "dwg:formatVersion", f"version {version!r} is not supported "
                            f"(this dwg reads version {FORMAT_VERSION})", "re-export the avatar with this dwg")
    if UsdGeom.GetStageUpAxis(r.stage) != UsdGeom.Tokens.y or UsdGeom.GetStageMetersPerUnit(r.stage) != 1.0:
        raise AssetError.at(r.path, "stage metadata", "expected upAxis Y and metersPerUnit 1", FIX)
    return version


def _read_graphs(r: _StageReader) -> dict:
    """/Avatar/Graphs/<name> -> {name: GraphRecord}: the uchar[] bytes and the interface version."""
    graphs = {}
    for gp in r.prim(f"{ROOT_PATH}/Graphs", "Graphs").GetChildren():
        label = f"Graphs/{gp.GetName()}"
        blob = r.get(gp, "dwg:onnx", f"{label}.dwg:onnx")
        typ = str(gp.GetAttribute("dwg:onnx").GetTypeName())
        if typ != "uchar[]":  # numpy would wrap ints or truncate floats into "bytes" without a word
            raise AssetError.at(r.path, f"{label}.dwg:onnx", f"expected uchar[] (the ONNX bytes), got {typ}", FIX)
        version = r.get(gp, "dwg:interfaceVersion", f"{label}.dwg:interfaceVersion")
        if not isinstance(version, int):
            raise AssetError.at(r.path, f"{label}.dwg:interfaceVersion", f"expected an int, got {version!r}", FIX)
        graphs[gp.GetName()] = GraphRecord(r.array(blob, np.uint8, f"{label}.dwg:onnx", MAX_GRAPH_BYTES).tobytes(), version)
    return graphs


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


def _read_part(r: _StageReader, child, expr_names, shape_names, J) -> PartMesh:
    """One Parts/<name> mesh with its skin weights, its (sparse) expression and shape blend shapes
    densified, and its pose correctives."""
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
    shape_offsets = np.zeros((len(shape_names), pts.shape[0], 3), np.float32)
    shapes = list(mb.GetBlendShapesAttr().Get() or [])
    targets = mb.GetBlendShapeTargetsRel().GetTargets() if shapes else []
    if len(shapes) != len(targets):
        raise AssetError.at(r.path, f"{label}.skel:blendShapes", "names and targets differ in count", FIX)
    for nm, tp in zip(shapes, targets):
        if nm not in expr_names and nm not in shape_names:
            raise AssetError.at(r.path, f"{label}.skel:blendShapes",
                                f"{nm!r} is in neither dwg:expressionNames nor dwg:shapeNames", FIX)
        bs = UsdSkel.BlendShape(r.stage.GetPrimAtPath(tp))
        if not bs:
            raise AssetError.at(r.path, f"{label}.skel:blendShapeTargets", f"{tp} is not a BlendShape", FIX)
        off = r.rows(bs.GetOffsetsAttr().Get(), np.float32, 3, f"{tp}.offsets")
        ids = r.array(bs.GetPointIndicesAttr().Get(), np.int64, f"{tp}.pointIndices").ravel()
        if ids.shape[0] != off.shape[0] or (ids.size and (ids.min() < 0 or ids.max() >= pts.shape[0])):
            raise AssetError.at(r.path, f"{tp}.pointIndices", "indices do not match the offsets or the mesh", FIX)
        if nm in expr_names:
            offsets[expr_names.index(nm), ids] = off
        else:
            shape_offsets[shape_names.index(nm), ids] = off
    cidx, corr = _read_correctives(r, child, label, J)
    return PartMesh(child.GetName(), pts, faces, pidx, pw, offsets, shape_offsets, cidx, corr)


def _read_correctives(r: _StageReader, prim, label, J):
    """A part's sparse pose correctives: vertex ids (n,) and their blend shapes (n, 3, 9 (J - 1))."""
    ids = r.get(prim, "dwg:poseCorrectiveIndices", required=False)
    if ids is None:
        return np.zeros(0, np.int32), np.zeros((0, 3, 0), np.float32)
    ids = r.array(ids, np.int32, f"{label}.dwg:poseCorrectiveIndices").ravel()
    fld = f"{label}.dwg:poseCorrectives"
    corr = r.array(r.get(prim, "dwg:poseCorrectives", fld), np.float32, fld).ravel()
    width = 3 * 9 * (J - 1)
    if J < 2 or corr.size != ids.size * width:
        raise AssetError.at(r.path, fld, f"expected {ids.size} x 3 x {9 * (J - 1)} values, got {corr.size}", FIX)
    return ids, corr.reshape(ids.size, 3, 9 * (J - 1))


def _read_body_binding(r: _StageReader, fp, parts):
    """The free Gaussians' binding points on the Body part (empty arrays when there is no Body)."""
    if not any(p.name == BODY_PART for p in parts):
        return np.zeros(0, np.int32), np.zeros((0, 3), np.float32)
    tri = r.array(r.get(fp, "dwg:bodyTriangles", "FreeGaussians.dwg:bodyTriangles"), np.int32,
                  "FreeGaussians.dwg:bodyTriangles").ravel()
    return tri, r.attr_rows(fp, "dwg:bodyBarycentrics", "FreeGaussians", np.float32, 3)





def read_avatar(path) -> AvatarAsset:
    """Read and validate an avatar package written by :func:`dwg.usd.write_avatar`."""
    from pxr import UsdSkel

    from pxr import UsdUtils

    path = os.fspath(path)
    if path.endswith(os.sep):
        raise AssetError.at(path, "file", "ends in a path separator", "pass the path of an avatar .usdz")
    entries = _open_package(path)
    # USD reports problems as diagnostics on stderr, not exceptions: collect them instead, so a bad
    # package is one line; any error USD raised while reading becomes an AssetError.
    diagnostics = UsdUtils.CoalescingDiagnosticDelegate()
    layer = check_layer_self_contained(path, set(entries) | {STAGE_NAME})
    r = _StageReader(path, _open_stage(path, layer))
    rp = r.prim(ROOT_PATH, "/Avatar")
    version = _read_header(r, rp)
    graphs = _read_graphs(r)

    joint_names, parents, bind_t, sp = _read_joints(r)
    rest_joints = r.attr_rows(sp, "dwg:restJoints", "Skeleton", np.float32, 3)
    keypoints = r.attr_rows(sp, "dwg:keypoints", "Skeleton", np.float32, 3)

    fp = r.prim(f"{ROOT_PATH}/FreeGaussians", "FreeGaussians")
    fidx, fw = r.skin(UsdSkel.BindingAPI(fp), "FreeGaussians")
    K = fidx.shape[1]  # the keypoints share the free Gaussians' influence count
    kp_idx = r.attr_rows(sp, "dwg:keypointJointIndices", "Skeleton", np.int32, K)
    kp_w = r.attr_rows(sp, "dwg:keypointJointWeights", "Skeleton", np.float32, K)
    shape_names = tuple(r.get(rp, "dwg:shapeNames", required=False) or ())
    jsd = r.array(r.get(sp, "dwg:jointShapeDirs", "Skeleton.dwg:jointShapeDirs"), np.float32,
                  "Skeleton.dwg:jointShapeDirs").ravel()
    if jsd.size != len(joint_names) * 3 * len(shape_names):
        raise AssetError.at(path, "Skeleton.dwg:jointShapeDirs",
                            f"expected {len(joint_names)} x 3 x {len(shape_names)} values, got {jsd.size}", FIX)
    skeleton = Skeleton(joint_names, parents, rest_joints, bind_t, keypoints, kp_idx, kp_w,
                        jsd.reshape(len(joint_names), 3, len(shape_names)))

    *free_gaussians, deg = _read_gaussians(r, fp, "FreeGaussians")
    bpr = r.prim(f"{ROOT_PATH}/BoundGaussians", "BoundGaussians")
    *gaussians, bdeg = _read_gaussians(r, bpr, "BoundGaussians")
    if bdeg != deg:
        raise AssetError.at(path, "BoundGaussians.radiance:sphericalHarmonicsDegree", "differs from FreeGaussians", FIX)
    btri = r.array(r.get(bpr, "dwg:triangles"), np.int32, "BoundGaussians.dwg:triangles").ravel()
    bbar = r.attr_rows(bpr, "dwg:barycentrics", "BoundGaussians", np.float32, 3)
    bound = BoundGaussians(*gaussians, btri, bbar)

    expr_names = tuple(r.get(rp, "dwg:expressionNames") or ())
    parts = tuple(_read_part(r, child, expr_names, shape_names, len(joint_names))
                  for child in r.prim(f"{ROOT_PATH}/Parts", "Parts").GetChildren())
    free = FreeGaussians(*free_gaussians, fidx, fw, *_read_body_binding(r, fp, parts))

    def optional(name):
        return r.get(rp, name, required=False)

    asset = AvatarAsset(
        skeleton=skeleton, free=free, bound=bound, parts=parts, expression_names=expr_names, graphs=graphs,
        sh_degree=deg, prompt=str(optional("dwg:prompt") or ""), body_model=str(optional("dwg:bodyModel") or ""),
        body_model_is_free=bool(optional("dwg:bodyModelIsFree")), body_source=str(optional("dwg:bodySource") or ""),
        betas=r.array(optional("dwg:betas") or [], np.float32, "dwg:betas").ravel(), format_version=version,
        shape_names=shape_names,
    )
    errors = [d for d in diagnostics.TakeUncoalescedDiagnostics() if "error" in str(d.diagnosticCode).lower()]
    if errors:
        raise AssetError.at(path, STAGE_NAME, f"USD reported {errors[0].commentary.strip()[:160]!r}",
                            "re-export the avatar")
    validate(asset, path)
    return asset


def validate_package(path) -> list:
    """Run usd-core's validators on a written package; return [(error name, message), ...]."""
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    stage = Usd.Stage.Open(os.fspath(path))
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [(e.GetName(), e.GetMessage()) for e in errors]

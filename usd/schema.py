"""The avatar asset schema: one ``.usdz`` package holding a whole animatable Gaussian avatar.

Layout of the package (format version 4): one entry, the stage; the graphs live inside it, so
usd-core's validators find nothing to report (a usdz may hold only USD and media files)::

    avatar.usdc                      the stage (metersPerUnit 1, upAxis Y, defaultPrim /Avatar)

    /Avatar                          SkelRoot; dwg:formatVersion, dwg:prompt, dwg:bodyModel,
                                     dwg:bodyModelIsFree, dwg:bodySource, dwg:betas,
                                     dwg:expressionNames, dwg:shapeNames
      Graphs/<name>                  Scope per ONNX graph: dwg:onnx (uchar[], the graph's bytes) and
                                     dwg:interfaceVersion (int); which names and versions a player
                                     reads is the runtime's business (dwg.runtime.graphs)
      Skeleton                       UsdSkel.Skeleton, 55 SMPL-X joints (joint paths follow the
                                     parents), restTransforms (local, zero pose), bindTransforms
                                     (world, canonical pose), dwg:keypoints* (the 89 non-kinematic
                                     outputs of the 144 SMPL-X joints, with their skin weights),
                                     dwg:jointShapeDirs (J x 3 x S: how the rest joints move per
                                     unit shape coefficient, the joint regressor times shapedirs)
      FreeGaussians                  UsdVol.ParticleField3DGaussianSplat + UsdSkel.BindingAPI:
                                     primvars:skel:jointIndices / jointWeights, elementSize K;
                                     dwg:bodyTriangles / dwg:bodyBarycentrics: each Gaussian's
                                     binding point on the Body mesh (shape editing moves it with it)
      BoundGaussians                 ParticleField3DGaussianSplat riding on the part meshes:
                                     dwg:triangles (index into the parts' triangles, concatenated
                                     in prim order) and dwg:barycentrics
      Parts/<name>                   UsdGeom.Mesh + UsdSkel.BindingAPI (exact per-vertex joint
                                     weights) with expression and shape BlendShape children (named
                                     by dwg:expressionNames / dwg:shapeNames) and sparse pose
                                     correctives (dwg:poseCorrectiveIndices, dwg:poseCorrectives)
      Parts/Body                     the whole template body mesh (optional, last): posed by the
                                     skinning graph like any part, for silhouettes and shape editing

Conventions: all geometry is in the avatar's canonical (bind) space, metres, y up, facing +Z.
Quaternions are wxyz in these dataclasses (USD's numpy view of quatf is xyzw; we swap on the way).
Scales and opacities are linear. SH coefficients are (N, (d+1)^2, 3), DC first, particle-major.

One home per array: every per-Gaussian and per-vertex array lives in the USD stage; the ONNX
graphs hold only code and small constants and take those arrays as inputs at load time.
Canonical positions/orientations of the bound Gaussians are stored too (ordinary USD tools
show them); they are derived from the part meshes, and the reader checks they agree.

This module imports numpy only; dwg.usd.read and dwg.usd.write turn it into USD and back.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from dwg.usd.errors import AssetError

FORMAT_VERSION = 5  # 3: optional "field" graph, nrdeform 2; 4: the free Gaussians skinned by a graph of their
# own; 5: the mesh-bound ones too (bound_skinning, skinning 4)
# Free Gaussians keep their K strongest joint influences, renormalised to sum to one.
FREE_INFLUENCES = 8
ROOT_PATH = "/Avatar"
STAGE_NAME = "avatar.usdc"
# The part holding the whole template body mesh (written last, so the other parts' triangle
# indices do not depend on it).
BODY_PART = "Body"
# Graph names are prim names under /Avatar/Graphs.
GRAPH_NAME_PATTERN = r"[A-Za-z_][A-Za-z0-9_]*\Z"


@dataclass(frozen=True)
class GraphRecord:
    """One ONNX graph of the asset: its bytes and the version of the interface it implements
    (input and output names and their meaning, declared per name by ``dwg.runtime.graphs``)."""

    onnx: bytes
    interface_version: int


@dataclass
class PartMesh:
    """A template part (hand, face, or the whole ``BODY_PART``) posed by the skinning graph.

    points: (V, 3) float32 canonical vertices (avatar's own shape applied).
    faces: (F, 3) int32 triangles.
    joint_indices, joint_weights: (V, Kp) int32 / float32, exact LBS weights (rows sum to 1).
    expression_offsets: (E, V, 3) float32 expression blend shapes (vertex offsets per unit).
    shape_offsets: (S, V, 3) float32 shape blend shapes (the body model's shapedirs on these
        vertices, per unit of the coefficients added to the avatar's own betas); None: S = 0.
    corrective_vertices: (n,) int32 vertices that have pose correctives; None: none.
    correctives: (n, 3, 9 (J - 1)) float32 their pose blend shapes (SMPL-X posedirs): offset =
        correctives @ (R_j - I) of joints 1.., flattened row-major, added before skinning.
    """

    name: str
    points: np.ndarray
    faces: np.ndarray
    joint_indices: np.ndarray
    joint_weights: np.ndarray
    expression_offsets: np.ndarray
    shape_offsets: np.ndarray = None
    corrective_vertices: np.ndarray = None
    correctives: np.ndarray = None

    def __post_init__(self):
        V = self.points.shape[0] if isinstance(self.points, np.ndarray) and self.points.ndim == 2 else 0
        if self.shape_offsets is None:
            self.shape_offsets = np.zeros((0, V, 3), np.float32)
        if self.corrective_vertices is None:
            self.corrective_vertices = np.zeros(0, np.int32)
        if self.correctives is None:
            self.correctives = np.zeros((0, 3, 0), np.float32)


@dataclass
class Gaussians:
    """3D Gaussians in the avatar's canonical space; N of them, C = (sh_degree + 1)^2."""

    positions: np.ndarray     # (N, 3) float32
    orientations: np.ndarray  # (N, 4) float32 wxyz
    scales: np.ndarray        # (N, 3) float32 linear
    opacities: np.ndarray     # (N,) float32 linear
    sh: np.ndarray            # (N, C, 3) float32, DC first

    def __len__(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class FreeGaussians(Gaussians):
    """Gaussians skinned to the skeleton (linear blend skinning with K influences each)."""

    joint_indices: np.ndarray  # (N, K) int32
    joint_weights: np.ndarray  # (N, K) float32, rows sum to one
    # Binding point on the Body part (shape editing gives each Gaussian its displacement):
    # (N,) int32 triangle of the Body mesh and (N, 3) float32 barycentrics; empty without a Body.
    body_triangles: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    body_barycentrics: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))


@dataclass
class BoundGaussians(Gaussians):
    """Gaussians riding on the part meshes' triangles (M of them)."""

    triangles: np.ndarray     # (M,) int32 into the parts' triangles, concatenated in prim order
    barycentrics: np.ndarray  # (M, 3) float32


@dataclass
class Skeleton:
    """The kinematic tree (J joints, 55 for SMPL-X) and the P non-kinematic keypoints skinned to it."""

    joint_names: tuple            # (J,) str
    parents: np.ndarray           # (J,) int32, -1 for the root
    rest_joints: np.ndarray       # (J, 3) float32 zero-pose joint positions
    bind_transforms: np.ndarray   # (J, 4, 4) float64 canonical joint-to-world (column vectors)
    keypoints: np.ndarray         # (P, 3) float32 canonical positions of the non-kinematic joints
    keypoint_joint_indices: np.ndarray  # (P, K) int32
    keypoint_joint_weights: np.ndarray  # (P, K) float32
    # (J, 3, S) float32: rest joints move by joint_shapedirs @ shape coefficients (J_regressor @ shapedirs)
    joint_shapedirs: np.ndarray = None

    def __post_init__(self):
        if self.joint_shapedirs is None:
            self.joint_shapedirs = np.zeros((len(self.joint_names), 3, 0), np.float32)


@dataclass
class AvatarAsset:
    """Everything an avatar file holds, as plain numpy arrays (shapes named per field).

    E expressions; the sub-records name their own shapes.
    """

    skeleton: Skeleton
    free: FreeGaussians
    bound: BoundGaussians
    parts: tuple                  # PartMesh, ...
    expression_names: tuple       # (E,) str
    graphs: dict                  # name -> GraphRecord (names and versions: dwg.runtime.graphs)
    sh_degree: int = 0
    prompt: str = ""
    body_model: str = ""
    body_model_is_free: bool = True
    body_source: str = ""
    betas: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    format_version: int = FORMAT_VERSION
    shape_names: tuple = ()       # (S,) str, the shape coefficients the parts' shape_offsets take

    @property
    def body(self):
        """The ``BODY_PART`` mesh (the whole template body), or None when the asset has none."""
        return next((p for p in self.parts if p.name == BODY_PART), None)

    @property
    def num_free(self) -> int:
        return len(self.free)

    @property
    def num_bound(self) -> int:
        return len(self.bound)

    def part_triangles(self) -> tuple[np.ndarray, np.ndarray]:
        """The parts that mesh-bound Gaussians ride on (all but the Body), concatenated: points (Vp, 3)
        and faces (Fp, 3) indexing them."""
        pts, tris, off = [], [], 0
        for p in self.parts:
            if p.name == BODY_PART:
                continue
            pts.append(p.points)
            tris.append(p.faces + off)
            off += p.points.shape[0]
        if not pts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
        return np.concatenate(pts), np.concatenate(tris).astype(np.int32)


# --------------------------------------------------------------------------- validation

FIX = "re-export the avatar with dwg-export"


def _array(path, label, a, shape, dtype_kind):
    """``a`` checked against ``shape`` (None: any size) and a dtype kind; AssetError naming ``label``."""
    if not isinstance(a, np.ndarray):
        raise AssetError.at(path, label, f"expected a numpy array, got {type(a).__name__}", FIX)
    if a.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise AssetError.at(path, label, f"expected shape {want}, got {a.shape}", FIX)
    if a.dtype.kind not in dtype_kind:
        raise AssetError.at(path, label, f"expected dtype kind {dtype_kind!r}, got {a.dtype}", FIX)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise AssetError.at(path, label, "holds NaN or infinite values", FIX)
    return a


def _check_skin(path, label, idx, w, J):
    if idx.size and (idx.min() < 0 or idx.max() >= J):
        raise AssetError.at(path, f"{label}_joint_indices", f"joint index outside 0..{J - 1}", FIX)
    if w.shape[0] and (w.min() < 0 or np.abs(w.sum(1) - 1).max() > 1e-4):
        raise AssetError.at(path, f"{label}_joint_weights", "weights must be non-negative and sum to 1", FIX)


def _validate_skeleton(path, sk: Skeleton, K):
    J = len(sk.joint_names)
    if J == 0:
        raise AssetError.at(path, "Skeleton.joints", "no joints", FIX)
    par = _array(path, "parents", sk.parents, (J,), "iu")
    if par[0] != -1 or np.any(par[1:] < 0) or np.any(par[1:] >= np.arange(1, J)):
        raise AssetError.at(path, "Skeleton.joints", "parents must come before their children, root first", FIX)
    _array(path, "rest_joints", sk.rest_joints, (J, 3), "f")
    _array(path, "bind_transforms", sk.bind_transforms, (J, 4, 4), "f")
    if not np.allclose(sk.bind_transforms[:, 3], [0, 0, 0, 1]):
        raise AssetError.at(path, "Skeleton.bindTransforms", "last row must be (0, 0, 0, 1)", FIX)
    det = np.linalg.det(np.asarray(sk.bind_transforms, np.float64)[:, :3, :3])
    if not np.all(np.abs(det) > 1e-12):
        raise AssetError.at(path, "Skeleton.bindTransforms", f"joint {int(np.argmin(np.abs(det)))}'s matrix is singular", FIX)
    kp = _array(path, "keypoints", sk.keypoints, (None, 3), "f")
    _array(path, "keypoint_joint_indices", sk.keypoint_joint_indices, (kp.shape[0], K), "iu")
    _array(path, "keypoint_joint_weights", sk.keypoint_joint_weights, (kp.shape[0], K), "f")


def _validate_gaussians(path, label, g: Gaussians, C):
    n = g.positions.shape[0] if isinstance(g.positions, np.ndarray) and g.positions.ndim else -1
    _array(path, f"{label}_positions", g.positions, (None, 3), "f")
    _array(path, f"{label}_orientations", g.orientations, (n, 4), "f")
    _array(path, f"{label}_scales", g.scales, (n, 3), "f")
    _array(path, f"{label}_opacities", g.opacities, (n,), "f")
    _array(path, f"{label}_sh", g.sh, (n, C, 3), "f")
    if n and np.abs(np.linalg.norm(g.orientations, axis=1) - 1).max() > 1e-3:
        raise AssetError.at(path, f"{label}_orientations", "quaternions must have unit length", FIX)
    if n and (g.scales.min() < 0 or g.opacities.min() < 0):
        raise AssetError.at(path, f"{label}_scales/opacities", "must be non-negative (they are linear)", FIX)


def _validate_part(path, p: PartMesh, J, E):
    f = f"Parts/{p.name}"
    for nm, a, kind in (("points", p.points, "f"), ("faces", p.faces, "iu")):
        if not isinstance(a, np.ndarray) or a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind not in kind:
            raise AssetError.at(path, f"{f}.{nm}", f"expected (?, 3) {kind} array", FIX)
    V = p.points.shape[0]
    if not np.isfinite(p.points).all():
        raise AssetError.at(path, f"{f}.points", "holds NaN or infinite values", FIX)
    if p.faces.size and (p.faces.min() < 0 or p.faces.max() >= V):
        raise AssetError.at(path, f"{f}.faceVertexIndices", f"vertex index outside 0..{V - 1}", FIX)
    if (p.joint_indices.ndim != 2 or p.joint_indices.shape[0] != V or p.joint_weights.shape != p.joint_indices.shape):
        raise AssetError.at(path, f"{f}.primvars:skel:joint*", f"expected (V={V}, K) joint indices and weights", FIX)
    if p.joint_indices.size and (p.joint_indices.min() < 0 or p.joint_indices.max() >= J):
        raise AssetError.at(path, f"{f}.primvars:skel:jointIndices", f"joint index outside 0..{J - 1}", FIX)
    if not np.isfinite(p.joint_weights).all() or np.abs(p.joint_weights.sum(1) - 1).max() > 1e-4:
        raise AssetError.at(path, f"{f}.primvars:skel:jointWeights", "weights must be finite and sum to 1", FIX)
    if p.expression_offsets.shape != (E, V, 3) or not np.isfinite(p.expression_offsets).all():
        raise AssetError.at(path, f"{f}.blendShapes", f"expected finite offsets of shape ({E}, {V}, 3), "
                            f"got {p.expression_offsets.shape}", FIX)


def validate(asset: AvatarAsset, path="<avatar>") -> None:
    """Check shapes, counts, index ranges and finite values; raise AssetError naming the field."""
    if asset.format_version != FORMAT_VERSION:
        raise AssetError.at(path, "dwg:formatVersion", f"version {asset.format_version} is not supported "
                            f"(this dwg reads version {FORMAT_VERSION})", "re-export the avatar with this dwg")
    sk, free, bound = asset.skeleton, asset.free, asset.bound
    J = len(sk.joint_names)
    K = free.joint_indices.shape[1] if free.joint_indices.ndim == 2 else None
    _validate_skeleton(path, sk, K)
    C = (int(asset.sh_degree) + 1) ** 2
    if not 0 <= int(asset.sh_degree) <= 3:
        raise AssetError.at(path, "radiance:sphericalHarmonicsDegree", f"must be 0..3, got {asset.sh_degree}", FIX)
    _validate_gaussians(path, "free", free, C)
    _validate_gaussians(path, "bound", bound, C)
    N = asset.num_free
    if N < 1:
        raise AssetError.at(path, "FreeGaussians.positions", "no free Gaussians", FIX)
    _array(path, "free_joint_indices", free.joint_indices, (N, None), "iu")
    _array(path, "free_joint_weights", free.joint_weights, (N, free.joint_indices.shape[1]), "f")
    _check_skin(path, "free", free.joint_indices, free.joint_weights, J)
    _check_skin(path, "keypoint", sk.keypoint_joint_indices, sk.keypoint_joint_weights, J)
    if not asset.parts:
        raise AssetError.at(path, "Parts", "no part meshes", FIX)
    for p in asset.parts:
        _validate_part(path, p, J, len(asset.expression_names))
    M = asset.num_bound
    _array(path, "bound_triangles", bound.triangles, (M,), "iu")
    _array(path, "bound_barycentrics", bound.barycentrics, (M, 3), "f")
    pts, tris = asset.part_triangles()
    if M and (bound.triangles.min() < 0 or bound.triangles.max() >= tris.shape[0]):
        raise AssetError.at(path, "BoundGaussians.dwg:triangles", f"triangle index outside 0..{tris.shape[0] - 1}", FIX)
    if M:
        canon = np.einsum("mk,mkc->mc", bound.barycentrics, pts[tris[bound.triangles]])
        if np.abs(canon - bound.positions).max() > 1e-4:
            raise AssetError.at(path, "BoundGaussians.positions", "do not lie at their barycentrics on the part meshes", FIX)
    if not isinstance(asset.betas, np.ndarray) or asset.betas.ndim != 1 or not np.isfinite(asset.betas).all():
        raise AssetError.at(path, "dwg:betas", "expected a finite 1-d array", FIX)
    _validate_graphs(path, asset.graphs)
    _validate_shape_and_body(path, asset)


def _validate_graphs(path, graphs):
    """Graph records: names usable as prim names, non-empty bytes, a positive interface version.
    Which names a player needs, and in which versions, is checked by the runtime."""
    if not isinstance(graphs, dict) or not graphs:
        raise AssetError.at(path, "Graphs", "the asset carries no graphs", FIX)
    for name, g in graphs.items():
        if not isinstance(name, str) or not re.match(GRAPH_NAME_PATTERN, name):
            raise AssetError.at(path, f"Graphs/{name}", "a graph name must be a prim name (letters, digits, _)", FIX)
        if not isinstance(g, GraphRecord) or not isinstance(g.onnx, (bytes, bytearray)) or not g.onnx:
            raise AssetError.at(path, f"Graphs/{name}.dwg:onnx", "missing ONNX graph bytes", FIX)
        v = g.interface_version
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise AssetError.at(path, f"Graphs/{name}.dwg:interfaceVersion", f"must be a positive int, got {v!r}", FIX)


def _validate_shape_and_body(path, asset: AvatarAsset):
    """Shape blend shapes (S of them), pose correctives, the Body part and the free Gaussians' binding."""
    names = asset.shape_names
    if not isinstance(names, tuple) or not all(isinstance(n, str) and n for n in names) or len(set(names)) < len(names):
        raise AssetError.at(path, "dwg:shapeNames", "expected distinct non-empty names", FIX)
    if set(names) & set(asset.expression_names):
        raise AssetError.at(path, "dwg:shapeNames", "shape and expression names must differ", FIX)
    S, J = len(names), len(asset.skeleton.joint_names)
    _array(path, "Skeleton.dwg:jointShapeDirs", asset.skeleton.joint_shapedirs, (J, 3, S), "f")
    for p in asset.parts:
        f = f"Parts/{p.name}"
        V = p.points.shape[0]
        _array(path, f"{f}.shape blend shapes", p.shape_offsets, (S, V, 3), "f")
        idx = _array(path, f"{f}.dwg:poseCorrectiveIndices", p.corrective_vertices, (None,), "iu")
        n = idx.shape[0]
        _array(path, f"{f}.dwg:poseCorrectives", p.correctives, (n, 3, 9 * (J - 1) if n else None), "f")
        if n and (idx.min() < 0 or idx.max() >= V or np.unique(idx).size != n):
            raise AssetError.at(path, f"{f}.dwg:poseCorrectiveIndices", f"must be distinct vertices in 0..{V - 1}", FIX)
    body, free = asset.body, asset.free
    N = asset.num_free
    if body is not None and asset.parts[-1] is not body:
        raise AssetError.at(path, f"Parts/{BODY_PART}", "the body mesh must be the last part", FIX)
    M = N if body is not None else 0
    tri = _array(path, "FreeGaussians.dwg:bodyTriangles", free.body_triangles, (M,), "iu")
    bary = _array(path, "FreeGaussians.dwg:bodyBarycentrics", free.body_barycentrics, (M, 3), "f")
    if M and (tri.min() < 0 or tri.max() >= body.faces.shape[0]):
        raise AssetError.at(path, "FreeGaussians.dwg:bodyTriangles",
                            f"triangle index outside 0..{body.faces.shape[0] - 1} of Parts/{BODY_PART}", FIX)
    if M and np.abs(bary.sum(1) - 1).max() > 1e-3:
        raise AssetError.at(path, "FreeGaussians.dwg:bodyBarycentrics", "rows must sum to 1", FIX)

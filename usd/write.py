"""Writing an avatar: the USD stage built from an :class:`AvatarAsset`, packed as one .usdz.

The layout is described in :mod:`dwg.usd.schema`. Imports numpy and pxr only.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from dwg.usd.errors import AssetError
from dwg.usd.files import atomic_output, check_output
from dwg.usd.schema import GRAPH_NAMES, OPTIONAL_GRAPH_NAMES, ROOT_PATH, STAGE_NAME, AvatarAsset, Gaussians, PartMesh, Skeleton, validate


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


def _attr(prim, name, typ, value):
    prim.CreateAttribute(name, typ, custom=True).Set(value)


def _bind_skin(prim, skel_path, joint_indices, joint_weights):
    """UsdSkel.BindingAPI on ``prim``: the skeleton and (n, K) joint indices / weights primvars."""
    from pxr import UsdSkel, Vt

    binding = UsdSkel.BindingAPI.Apply(prim)
    binding.CreateSkeletonRel().SetTargets([skel_path])
    k = joint_indices.shape[1]
    binding.CreateJointIndicesPrimvar(False, k).Set(Vt.IntArray.FromNumpy(joint_indices.astype(np.int32).ravel()))
    binding.CreateJointWeightsPrimvar(False, k).Set(Vt.FloatArray.FromNumpy(joint_weights.astype(np.float32).ravel()))
    return binding


def _write_root(stage, asset: AvatarAsset, graph_paths: dict):
    from pxr import Sdf, UsdGeom, UsdSkel, Vt

    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdSkel.Root.Define(stage, ROOT_PATH)
    stage.SetDefaultPrim(root.GetPrim())
    rp = root.GetPrim()
    T = Sdf.ValueTypeNames
    _attr(rp, "dwg:formatVersion", T.Int, int(asset.format_version))
    _attr(rp, "dwg:prompt", T.String, str(asset.prompt))
    _attr(rp, "dwg:bodyModel", T.String, str(asset.body_model))
    _attr(rp, "dwg:bodyModelIsFree", T.Bool, bool(asset.body_model_is_free))
    _attr(rp, "dwg:bodySource", T.String, str(asset.body_source))
    _attr(rp, "dwg:betas", T.FloatArray, Vt.FloatArray.FromNumpy(np.asarray(asset.betas, np.float32)))
    _attr(rp, "dwg:freeInfluences", T.Int, int(asset.free.joint_indices.shape[1]))
    for name, p in graph_paths.items():
        _attr(rp, f"dwg:graphs:{name}", T.Asset, Sdf.AssetPath(p))
    return rp


def _write_skeleton(stage, sk: Skeleton):
    """The Skeleton prim; returns its path (the skin bindings target it)."""
    from pxr import Sdf, UsdSkel, Vt

    T = Sdf.ValueTypeNames
    skel = UsdSkel.Skeleton.Define(stage, f"{ROOT_PATH}/Skeleton")
    parents = np.asarray(sk.parents)
    skel.CreateJointsAttr(_joint_paths(sk.joint_names, parents))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(
        np.ascontiguousarray(_local_rest(sk.rest_joints.astype(np.float64), parents).transpose(0, 2, 1))))
    # Gf matrices are row-vector (translation in the last row): store the transpose.
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(
        np.ascontiguousarray(sk.bind_transforms.astype(np.float64).transpose(0, 2, 1))))
    sp = skel.GetPrim()
    _attr(sp, "dwg:restJoints", T.Point3fArray, Vt.Vec3fArray.FromNumpy(sk.rest_joints.astype(np.float32)))
    _attr(sp, "dwg:keypoints", T.Point3fArray, Vt.Vec3fArray.FromNumpy(sk.keypoints.astype(np.float32)))
    _attr(sp, "dwg:keypointJointIndices", T.IntArray,
          Vt.IntArray.FromNumpy(sk.keypoint_joint_indices.astype(np.int32).ravel()))
    _attr(sp, "dwg:keypointJointWeights", T.FloatArray,
          Vt.FloatArray.FromNumpy(sk.keypoint_joint_weights.astype(np.float32).ravel()))
    return skel.GetPath()


def _write_gaussians(stage, path, g: Gaussians, sh_degree: int):
    """A ParticleField3DGaussianSplat prim holding ``g`` (quaternions stored xyzw, as USD's numpy view)."""
    from pxr import UsdVol, Vt

    pf = UsdVol.ParticleField3DGaussianSplat.Define(stage, path)
    pos = g.positions.astype(np.float32)
    pf.CreatePositionsAttr(Vt.Vec3fArray.FromNumpy(pos))
    q = g.orientations.astype(np.float32)
    pf.CreateOrientationsAttr(Vt.QuatfArray.FromNumpy(np.ascontiguousarray(q[:, [1, 2, 3, 0]])))
    pf.CreateScalesAttr(Vt.Vec3fArray.FromNumpy(g.scales.astype(np.float32)))
    pf.CreateOpacitiesAttr(Vt.FloatArray.FromNumpy(g.opacities.astype(np.float32)))
    pf.CreateRadianceSphericalHarmonicsDegreeAttr(int(sh_degree))
    sh = g.sh.astype(np.float32).reshape(-1, 3)
    pf.CreateRadianceSphericalHarmonicsCoefficientsAttr(Vt.Vec3fArray.FromNumpy(sh))
    if len(pos):
        lo, hi = pos.min(0), pos.max(0)
        pf.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([lo, hi])))
    return pf.GetPrim()


def _write_part(stage, part: PartMesh, expression_names, skel_path):
    """One Parts/<name> mesh with its skin and the blend shapes that move it."""
    from pxr import UsdGeom, UsdSkel, Vt

    mesh = UsdGeom.Mesh.Define(stage, f"{ROOT_PATH}/Parts/{part.name}")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(part.points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(part.faces.shape[0], 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(part.faces.astype(np.int32).ravel()))
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    mb = _bind_skin(mesh.GetPrim(), skel_path, part.joint_indices, part.joint_weights)
    # Only shapes that move this part are authored; the rest are zero by construction.
    used, targets = [], []
    for e, nm in enumerate(expression_names):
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


def _build_stage(asset: AvatarAsset, layer_path: str, graph_paths: dict):
    from pxr import Sdf, Usd, UsdGeom, Vt

    T = Sdf.ValueTypeNames
    stage = Usd.Stage.CreateNew(layer_path)
    rp = _write_root(stage, asset, graph_paths)
    skel_path = _write_skeleton(stage, asset.skeleton)
    free = _write_gaussians(stage, f"{ROOT_PATH}/FreeGaussians", asset.free, asset.sh_degree)
    _bind_skin(free, skel_path, asset.free.joint_indices, asset.free.joint_weights)
    bound = _write_gaussians(stage, f"{ROOT_PATH}/BoundGaussians", asset.bound, asset.sh_degree)
    _attr(bound, "dwg:triangles", T.IntArray, Vt.IntArray.FromNumpy(asset.bound.triangles.astype(np.int32)))
    _attr(bound, "dwg:barycentrics", T.Float3Array,
          Vt.Vec3fArray.FromNumpy(asset.bound.barycentrics.astype(np.float32)))
    UsdGeom.Scope.Define(stage, f"{ROOT_PATH}/Parts")
    names = list(asset.expression_names)
    for part in asset.parts:
        _write_part(stage, part, names, skel_path)
    # The full expression list, in the order the skinning graph takes coefficients.
    _attr(rp, "dwg:expressionNames", T.TokenArray, names)
    stage.GetRootLayer().Save()


def write_avatar(asset: AvatarAsset, path, *, inputs=()) -> None:
    """Write ``asset`` as a .usdz package at ``path`` (atomically: temp name, then rename).

    ``inputs``: files the package must not replace (the caller's inputs)."""
    from pxr import Sdf

    path = os.fspath(path)
    validate(asset, path)
    check_output(path, inputs=inputs, error=AssetError)
    with tempfile.TemporaryDirectory(prefix="dwg-usd-") as tmp:
        graph_paths = {}
        for name in GRAPH_NAMES + tuple(n for n in OPTIONAL_GRAPH_NAMES if n in asset.graphs):
            rel = f"graphs/{name}.onnx"
            os.makedirs(os.path.join(tmp, "graphs"), exist_ok=True)
            with open(os.path.join(tmp, rel), "wb") as f:
                f.write(bytes(asset.graphs[name]))
            graph_paths[name] = rel
        _build_stage(asset, os.path.join(tmp, STAGE_NAME), graph_paths)
        with atomic_output(path, inputs=inputs, suffix=".usdz", error=AssetError) as tmp_out:
            w = Sdf.ZipFileWriter.CreateNew(tmp_out)
            w.AddFile(os.path.join(tmp, STAGE_NAME), STAGE_NAME)  # the first entry is the root layer
            for rel in graph_paths.values():
                w.AddFile(os.path.join(tmp, rel), rel)
            w.Save()

"""The .usdz avatar format: exact round trip, clean under usd-core's validators, refuses bad files;
the graph registry refuses older, newer and unknown graph interfaces."""
import dataclasses
import os
import zipfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from dwg.runtime.graphs import GRAPH_INTERFACES, check_graphs
from dwg.usd import (
    BODY_PART, AssetError, AvatarAsset, BoundGaussians, FreeGaussians, GraphRecord, PartMesh, Skeleton, read_avatar,
    validate_package, write_avatar,
)


def _quats(rng, n):
    q = rng.normal(size=(n, 4)).astype(np.float32)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _weights(rng, n, k):
    idx = np.stack([rng.choice(55, k, replace=False) for _ in range(n)]).astype(np.int32)
    w = rng.random((n, k)).astype(np.float32)
    return idx, (w / w.sum(1, keepdims=True)).astype(np.float32)


def make_asset(seed=0, n=50, sh_degree=1):
    """A small random but well-formed avatar (no torch: the graphs are opaque bytes here)."""
    rng = np.random.default_rng(seed)
    J, E, S, C = 55, 3, 2, (sh_degree + 1) ** 2
    rest = rng.normal(size=(J, 3)).astype(np.float32)
    bind = np.tile(np.eye(4), (J, 1, 1))
    bind[:, :3, 3] = rest
    parts = []
    for name, nv in (("LeftHand", 6), ("Face", 5), (BODY_PART, 7)):
        pts = rng.normal(size=(nv, 3)).astype(np.float32)
        faces = np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4]], np.int32)
        pi, pw = _weights(rng, nv, 4)
        off = np.zeros((E, nv, 3), np.float32)
        if name == "Face":
            off[0, 1:3] = rng.normal(size=(2, 3))
            off[2] = rng.normal(size=(nv, 3))
        shape = rng.normal(size=(S, nv, 3)).astype(np.float32)
        cv = np.array([1, 4], np.int32) if name != "LeftHand" else None
        corr = None if cv is None else rng.normal(size=(2, 3, 9 * (J - 1))).astype(np.float32)
        parts.append(PartMesh(name, pts, faces, pi, pw, off, shape, cv, corr))
    m = 12
    tri = rng.integers(0, 6, m).astype(np.int32)
    bary = rng.dirichlet([1, 1, 1], m).astype(np.float32)
    a = AvatarAsset(
        skeleton=Skeleton(
            joint_names=SMPLX_JOINT_NAMES, parents=SMPLX_PARENTS.astype(np.int32), rest_joints=rest,
            bind_transforms=bind, keypoints=rng.normal(size=(7, 3)).astype(np.float32),
            keypoint_joint_indices=_weights(rng, 7, 8)[0], keypoint_joint_weights=_weights(rng, 7, 8)[1],
            joint_shapedirs=rng.normal(size=(J, 3, S)).astype(np.float32)),
        free=FreeGaussians(
            positions=rng.normal(size=(n, 3)).astype(np.float32), orientations=_quats(rng, n),
            scales=rng.random((n, 3)).astype(np.float32), opacities=rng.random(n).astype(np.float32),
            sh=rng.normal(size=(n, C, 3)).astype(np.float32),
            joint_indices=_weights(rng, n, 8)[0], joint_weights=_weights(rng, n, 8)[1],
            body_triangles=rng.integers(0, 3, n).astype(np.int32),
            body_barycentrics=rng.dirichlet([1, 1, 1], n).astype(np.float32)),
        bound=BoundGaussians(
            positions=np.zeros((m, 3), np.float32), orientations=_quats(rng, m),
            scales=rng.random((m, 3)).astype(np.float32), opacities=np.ones(m, np.float32),
            sh=rng.normal(size=(m, C, 3)).astype(np.float32), triangles=tri, barycentrics=bary),
        parts=tuple(parts), expression_names=("expr000", "expr001", "expr002"),
        graphs={"skinning": GraphRecord(b"\x08\x09graph-a\x00", 2), "nrdeform": GraphRecord(b"graph-b", 1)},
        sh_degree=sh_degree, shape_names=("shape000", "shape001"),
        prompt="a knight in armour", body_model="freebody", body_model_is_free=True,
        body_source="free body, from Anny/MakeHuman CC0", betas=rng.normal(size=10).astype(np.float32),
    )
    pts, faces = a.part_triangles()
    a.bound.positions = np.einsum("mk,mkc->mc", bary, pts[faces[tri]]).astype(np.float32)
    return a


def _assert_same_fields(a, b, where=""):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        name = where + f.name
        if dataclasses.is_dataclass(x):
            assert type(x) is type(y), name
            _assert_same_fields(x, y, name + ".")
        elif f.name == "parts":
            assert len(x) == len(y)
            for p, q in zip(x, y):
                _assert_same_fields(p, q, name + ".")
        elif isinstance(x, np.ndarray):
            assert x.shape == y.shape and np.array_equal(x, y), name
        elif isinstance(x, dict):
            assert x == y, name
        else:
            assert tuple(x) == tuple(y) if isinstance(x, tuple) else x == y, name


def assert_same(a, b):
    assert type(a) is AvatarAsset and type(b) is AvatarAsset
    _assert_same_fields(a, b)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    path = tmp_path_factory.mktemp("asset") / "a.usdz"
    asset = make_asset()
    write_avatar(asset, path)
    return asset, path


def test_round_trip_is_exact(written):
    asset, path = written
    assert_same(asset, read_avatar(path))


def test_usd_validators_report_no_errors(written):
    _, path = written
    assert validate_package(path) == []


def test_graph_registry_refuses_other_interfaces(written):
    asset, path = written
    graphs = read_avatar(path).graphs
    assert {n: g.interface_version for n, g in graphs.items()} == {"skinning": 2, "nrdeform": 1}
    current = {n: GraphRecord(b"x", v) for n, v in GRAPH_INTERFACES.items()}
    check_graphs(current, "a.usdz")  # this dwg's own versions pass
    for edit, match in ((dict(skinning=GraphRecord(b"x", GRAPH_INTERFACES["skinning"] - 1)), "is older than"),
                        (dict(skinning=GraphRecord(b"x", GRAPH_INTERFACES["skinning"] + 1)), "is newer than"),
                        (dict(teleport=GraphRecord(b"x", 1)), "'teleport' is unknown")):
        with pytest.raises(AssetError, match=match) as e:
            check_graphs(dict(current, **edit), "a.usdz")
        assert str(e.value).startswith("a.usdz: Graphs/") and "\n" not in str(e.value)
    for name in ("skinning", "free_skinning", "bound_skinning", "nrdeform"):  # each required graph, missing
        with pytest.raises(AssetError, match=f"Graphs/{name}: the asset carries no such graph"):
            check_graphs({n: g for n, g in current.items() if n != name}, "a.usdz")


def test_graph_bytes_have_their_own_bound(written, tmp_path, monkeypatch):
    """A graph is bounded in bytes, not by the per-array element bound: a trained avatar's field
    graph with the paper's hash tables (~100 MB) is larger than any array of 16M Gaussians."""
    import dwg.usd.read as reader
    asset, _ = written
    blob = bytes(range(256)) * 40  # 10240 bytes, more values than any other array of this asset
    asset = dataclasses.replace(asset, graphs=dict(asset.graphs, skinning=GraphRecord(blob, 2)))
    write_avatar(asset, tmp_path / "big_graph.usdz")
    monkeypatch.setattr(reader, "MAX_VALUES", len(blob) - 1)
    assert read_avatar(tmp_path / "big_graph.usdz").graphs["skinning"].onnx == blob
    monkeypatch.setattr(reader, "MAX_GRAPH_BYTES", len(blob) - 1)
    with pytest.raises(AssetError, match=r"Graphs/skinning\.dwg:onnx: 10240 values, more than 10239") as e:
        read_avatar(tmp_path / "big_graph.usdz")
    assert "\n" not in str(e.value)


def test_package_layout_and_stage_metadata(written):
    from pxr import Usd, UsdGeom, UsdSkel, UsdVol
    asset, path = written
    assert zipfile.ZipFile(path).namelist() == ["avatar.usdc"]  # graphs live in the stage as uchar[]
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().IsA(UsdSkel.Root)
    assert stage.GetPrimAtPath("/Avatar/FreeGaussians").IsA(UsdVol.ParticleField3DGaussianSplat)
    assert stage.GetPrimAtPath("/Avatar/FreeGaussians").HasAPI(UsdSkel.BindingAPI)
    assert stage.GetPrimAtPath("/Avatar/Skeleton").IsA(UsdSkel.Skeleton)
    # Sparse blend shapes: only the two expressions that move the face are authored, then the shapes.
    face = UsdSkel.BindingAPI(stage.GetPrimAtPath("/Avatar/Parts/Face"))
    assert list(face.GetBlendShapesAttr().Get()) == ["expr000", "expr002", "shape000", "shape001"]
    blob = stage.GetPrimAtPath("/Avatar/Graphs/skinning").GetAttribute("dwg:onnx")
    assert blob.GetTypeName() == "uchar[]" and bytes(np.array(blob.Get(), np.uint8)) == asset.graphs["skinning"].onnx
    # UsdSkel itself computes the same skinning transforms we store (rest = bind here).
    query = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(stage.GetPrimAtPath("/Avatar/Skeleton")))
    xf = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(), atRest=True))  # row-vector matrices
    assert np.allclose(xf[:, 3, :3], read_avatar(path).skeleton.rest_joints, atol=1e-5)


def test_write_is_atomic_and_refuses_unwritable_paths(tmp_path):
    asset = make_asset()
    with pytest.raises(AssetError, match="not writable"):
        write_avatar(asset, tmp_path / "missing" / "a.usdz")
    (tmp_path / "dir.usdz").mkdir()
    with pytest.raises(AssetError, match="is a folder"):
        write_avatar(asset, tmp_path / "dir.usdz")
    (tmp_path / "dir.usdz").rmdir()
    bad = make_asset()
    bad.free.positions = bad.free.positions.copy()
    bad.free.positions[3, 1] = np.nan
    with pytest.raises(AssetError, match="free_positions"):
        write_avatar(bad, tmp_path / "a.usdz")
    assert os.listdir(tmp_path) == []


def _edited(tmp_path, path, edit):
    """The package at ``path`` with ``edit(stage)`` applied to its stage, repacked."""
    from pxr import Sdf, Usd
    d = tmp_path / f"case{len(os.listdir(tmp_path))}"
    d.mkdir()
    with zipfile.ZipFile(path) as zf:
        zf.extractall(d)
    stage = Usd.Stage.Open(str(d / "avatar.usdc"))
    edit(stage)
    stage.GetRootLayer().Save()
    out = d / "edited.usdz"
    w = Sdf.ZipFileWriter.CreateNew(str(out))
    w.AddFile(str(d / "avatar.usdc"), "avatar.usdc")
    w.Save()
    return out


def test_version_and_bad_fields_are_refused(tmp_path, written):
    from pxr import Vt
    _, path = written

    def setter(prim, attr, value):
        return lambda s: s.GetPrimAtPath(prim).GetAttribute(attr).Set(value)
    cases = ((setter("/Avatar", "dwg:formatVersion", 1), "formatVersion"),
             (lambda s: s.GetPrimAtPath("/Avatar/Graphs/skinning").GetAttribute("dwg:onnx").Clear(),
              "Graphs/skinning.dwg:onnx"),
             (lambda s: s.RemovePrim("/Avatar/Graphs"), "Graphs"),
             (setter("/Avatar/Parts/Body", "dwg:poseCorrectiveIndices", Vt.IntArray([1, 99])), "poseCorrective"),
             (setter("/Avatar/FreeGaussians", "dwg:bodyTriangles", Vt.IntArray([7] * 50)), "dwg:bodyTriangles"),
             (setter("/Avatar/Skeleton", "dwg:jointShapeDirs", Vt.FloatArray([1.0] * 7)), "jointShapeDirs"))
    for edit, match in cases:
        with pytest.raises(AssetError, match=match) as e:
            read_avatar(_edited(tmp_path, path, edit))
        assert "\n" not in str(e.value)


def test_truncated_and_foreign_files_are_refused(tmp_path, written):
    _, path = written
    data = path.read_bytes()
    cases = {"trunc.usdz": data[: len(data) // 2], "empty.usdz": b"", "text.usdz": b"hello world\n" * 10}
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
        with pytest.raises(AssetError, match=name):
            read_avatar(tmp_path / name)
    with pytest.raises(AssetError, match="does not exist"):
        read_avatar(tmp_path / "nope.usdz")


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_fuzz_reader_never_crashes(tmp_path, written, data):
    """Byte flips, truncations and splices give either a valid asset or an AssetError."""
    _, path = written
    blob = bytearray(path.read_bytes())
    kind = data.draw(st.sampled_from(["flip", "truncate", "splice"]))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(blob) - 1))
            blob[i] ^= data.draw(st.integers(1, 255))
    elif kind == "truncate":
        blob = blob[: data.draw(st.integers(0, len(blob) - 1))]
    else:
        i = data.draw(st.integers(0, len(blob) - 1))
        blob[i:i] = data.draw(st.binary(min_size=1, max_size=64))
    p = tmp_path / "fuzz.usdz"
    p.write_bytes(bytes(blob))
    try:
        read_avatar(p)
    except AssetError as e:
        assert "fuzz.usdz" in str(e) and "\n" not in str(e)

"""Hostile avatar packages and graphs through dwg-play: every one is one line, exit 2, nothing left.

Crafted here from the sample avatar: files that are not packages, zip layouts that lie (repeated,
overlapping, compressed entries, oversized directories), stages that reach outside the package
(sublayers to a FIFO, references, payloads, clips, asset paths), malformed schema values, and
graph records in the stage (/Avatar/Graphs/<name>: missing, unknown, of another interface version,
unreadable bytes) and foreign ONNX graphs put there (wrong inputs, outputs, dtypes, ranks, an
allocation that cannot succeed). The package holds only the stage (format 2), so the zip-layout cases
add the extra entries they need themselves.
"""
from __future__ import annotations

import os
import shutil
import struct
import zipfile

import numpy as np
import pytest
from attack_harness import check, run_cases

from dwg.runtime.play import sample_paths

AVATAR, MOTION = sample_paths()
STAGE = "avatar.usdc"


def _entries(src=AVATAR):
    with zipfile.ZipFile(src) as zf:
        return [(n, zf.read(n)) for n in zf.namelist()]


def _zip(dst, entries, compress=zipfile.ZIP_STORED):
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # repeated names are the point of some cases
        with zipfile.ZipFile(dst, "w", compress) as zf:
            for n, b in entries:
                zf.writestr(zipfile.ZipInfo(n), b, compress_type=compress)


def _extras(n):
    """``n`` small extra zip entries (the sample package holds only its stage)."""
    return [(f"extra/{i}.bin", bytes([i]) * 100) for i in range(n)]


def _restage(dst, work, edit):
    """The sample with its stage edited by ``edit(stage, layer)``, packed by USD."""
    from pxr import Sdf, Usd

    os.makedirs(work, exist_ok=True)
    entries = dict(_entries())
    for n, b in entries.items():
        os.makedirs(os.path.dirname(os.path.join(work, n)) or work, exist_ok=True)
        with open(os.path.join(work, n), "wb") as f:
            f.write(b)
    layer = Sdf.Layer.FindOrOpen(os.path.join(work, STAGE))
    if getattr(edit, "sdf_only", False):  # composing an arc to a FIFO would block the crafting itself
        edit(None, layer)
    elif edit is not None:
        edit(Usd.Stage.Open(layer), layer)
    layer.Save()
    w = Sdf.ZipFileWriter.CreateNew(dst)
    for n in entries:
        w.AddFile(os.path.join(work, n), n)
    w.Save()


def _attr(path, name, value):
    def edit(stage, layer):
        stage.GetPrimAtPath(path).GetAttribute(name).Set(value)
    return edit


def _free(name, fn):
    def edit(stage, layer):
        a = stage.GetPrimAtPath("/Avatar/FreeGaussians").GetAttribute(name)
        a.Set(fn(a.Get()))
    return edit


def _set_graph(name, blob=None, version=None, type_name="uchar[]"):
    """An edit storing ``blob`` as /Avatar/Graphs/<name>.dwg:onnx (a new graph prim if needed) and/or
    ``version`` as its dwg:interfaceVersion; ``type_name`` is the attribute's USD type."""
    def edit(stage, layer):
        from pxr import Vt
        gp = stage.DefinePrim(f"/Avatar/Graphs/{name}")
        if blob is not None:
            gp.RemoveProperty("dwg:onnx")
            value = Vt.UCharArray.FromNumpy(np.frombuffer(blob, np.uint8)) if type_name == "uchar[]" else blob
            gp.CreateAttribute("dwg:onnx", _type(type_name)).Set(value)
        if version is not None:
            gp.RemoveProperty("dwg:interfaceVersion")
            gp.CreateAttribute("dwg:interfaceVersion", _type("int" if isinstance(version, int) else "string")).Set(version)
    return edit


def _sample_graph(name):
    from dwg.usd import read_avatar
    return bytes(read_avatar(AVATAR).graphs[name].onnx)


def _graph(inputs, outputs, nodes):
    import onnx
    from onnx import helper

    g = helper.make_graph(nodes, "foreign", [helper.make_tensor_value_info(n, t, s) for n, t, s in inputs],
                          [helper.make_tensor_value_info(n, t, s) for n, t, s in outputs])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.checker.check_model(m)
    return m.SerializeToString()


def _foreign_graphs():
    """nrdeform stand-ins: valid ONNX with the right inputs, each breaking another part of the contract."""
    from onnx import TensorProto as T, helper

    F_ = T.FLOAT
    pos, pose = ("deform_features", F_, ["N", 3]), ("body_pose", F_, ["F", 63])
    ident = lambda o, i: helper.make_node("Identity", [i], [o])  # noqa: E731
    return {
        "two_outputs": _graph([pos, pose], [("a", F_, ["N", 3]), ("b", F_, ["N", 3])], [ident("a", "deform_features"), ident("b", "deform_features")]),
        "wrong_shapes": _graph([pos, pose], [(n, F_, ["N", 3]) for n in "abc"], [ident(n, "deform_features") for n in "abc"]),
        "int_input": _graph([pos, ("body_pose", T.INT64, ["F", 63])], [(n, F_, ["N", 3]) for n in "abc"],
                            [ident(n, "deform_features") for n in "abc"]),
        "rank3_input": _graph([pos, ("body_pose", F_, ["F", 63, 1])], [(n, F_, ["N", 3]) for n in "abc"],
                              [ident(n, "deform_features") for n in "abc"]),
        "int_outputs": _graph([pos, pose], [(n, T.INT64, ["N", 3]) for n in "abc"],
                              [helper.make_node("Cast", ["deform_features"], [n], to=T.INT64) for n in "abc"]),
        "renamed_input": _graph([("points", F_, ["N", 3]), pose], [(n, F_, ["N", 3]) for n in "abc"],
                                [ident(n, "points") for n in "abc"]),
        # Right names, dtypes and ranks, but each output is 12 TB: the allocation cannot succeed.
        "huge_allocation": _graph([pos, pose], [(n, F_, ["M", "K", 3]) for n in "abc"],
                                  [helper.make_node("Constant", [], ["shape"], value=helper.make_tensor(
                                      "shape", T.INT64, [3], [1 << 20, 1 << 20, 3]))]
                                  + [helper.make_node("ConstantOfShape", ["shape"], [n]) for n in "abc"]),
    }


def _overlapping(dst):
    """A package whose last two directory entries point at the same bytes."""
    _zip(dst, _entries() + _extras(2))
    blob = bytearray(open(dst, "rb").read())
    eocd = blob.rfind(b"PK\x05\x06")
    cd = struct.unpack("<I", blob[eocd + 16:eocd + 20])[0]
    offsets, p = [], cd
    while blob[p:p + 4] == b"PK\x01\x02":
        offsets.append(p)
        n, e, c = struct.unpack("<HHH", blob[p + 28:p + 34])
        p += 46 + n + e + c
    first_local = struct.unpack("<I", blob[offsets[1] + 42:offsets[1] + 46])[0]
    blob[offsets[2] + 42:offsets[2] + 46] = struct.pack("<I", first_local)
    open(dst, "wb").write(bytes(blob))


def _many_entries(dst, n=60_000):
    """About 10 MB of zip headers: far more entries than any avatar (and not zip64)."""
    _zip(dst, _entries()[:1] + [(f"x/{i:07d}{'_' * 40}.png", b"") for i in range(n)])


def _build(root):
    """{case id: dwg-play argv's avatar path} for every crafted package."""
    os.makedirs(root, exist_ok=True)
    out = {}

    def f(name):
        return os.path.join(root, name)

    # --- files that are not packages
    out["missing"] = f("missing.usdz")
    out["folder"] = f("folder.usdz")
    os.mkdir(out["folder"])
    out["dev_zero"] = "/dev/zero"
    out["dev_null"] = "/dev/null"
    out["fifo"] = f("fifo.usdz")
    os.mkfifo(out["fifo"])
    out["symlink_dev_zero"] = f("zero_link.usdz")
    os.symlink("/dev/zero", out["symlink_dev_zero"])
    out["trailing_sep"] = AVATAR + os.sep
    for name, blob in (("empty", b""), ("random", np.random.default_rng(0).bytes(4096)),
                       ("text", b"#usda 1.0\n"), ("eocd_only", b"PK\x05\x06" + bytes(18))):
        out[name] = f(name + ".usdz")
        open(out[name], "wb").write(blob)
    sample = open(AVATAR, "rb").read()
    for i, frac in enumerate((0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999)):
        out[f"truncated_{i}"] = f(f"trunc{i}.usdz")
        open(out[f"truncated_{i}"], "wb").write(sample[:int(len(sample) * frac)])
    rng = np.random.default_rng(1)
    for i in range(12):
        blob = bytearray(sample)
        at = int(rng.integers(0, len(blob) - 64))
        blob[at:at + 16] = bytes(b ^ 0xA5 for b in blob[at:at + 16])
        out[f"flipped_{i}"] = f(f"flip{i}.usdz")
        open(out[f"flipped_{i}"], "wb").write(bytes(blob))
    # --- zip layouts
    ents = _entries()
    out["duplicate_stage"] = f("dup.usdz")
    _zip(out["duplicate_stage"], ents + ents[:1])
    out["duplicate_entry"] = f("dup_entry.usdz")
    _zip(out["duplicate_entry"], ents + _extras(1) * 2)
    out["overlapping"] = f("overlap.usdz")
    _overlapping(out["overlapping"])
    out["deflated"] = f("deflated.usdz")
    _zip(out["deflated"], ents, zipfile.ZIP_DEFLATED)
    out["stage_not_first"] = f("order.usdz")
    _zip(out["stage_not_first"], _extras(1) + ents)
    out["no_stage"] = f("nostage.usdz")
    _zip(out["no_stage"], _extras(3))
    out["ascii_stage"] = f("ascii.usdz")
    _zip(out["ascii_stage"], [(STAGE, b"#usda 1.0\n")] + _extras(1))
    out["many_entries_10MB"] = f("many.usdz")
    _many_entries(out["many_entries_10MB"])
    out["random_10MB_with_end_record"] = f("random10.usdz")
    open(out["random_10MB_with_end_record"], "wb").write(
        np.random.default_rng(2).bytes(10 << 20) + b"PK\x05\x06" + struct.pack("<HHHHIIH", 0, 0, 3, 3, 1000, 5 << 20, 0))
    # --- stages reaching outside the package
    fifo_target = f("outside_fifo.usda")
    os.mkfifo(fifo_target)
    outside = f("outside.usda")
    open(outside, "w").write("#usda 1.0\ndef Xform \"X\" {}\n")

    def sdf_only(fn):
        fn.sdf_only = True
        return fn

    def sublayer(target):
        return sdf_only(lambda stage, layer: layer.subLayerPaths.append(target))

    def reference(target):
        from pxr import Sdf
        return sdf_only(lambda stage, layer: layer.GetPrimAtPath("/Avatar/Skeleton").referenceList.Prepend(
            Sdf.Reference(target)))

    def payload(target):
        from pxr import Sdf

        def edit(stage, layer):
            spec = Sdf.CreatePrimInLayer(layer, "/Avatar/Extra")
            spec.specifier = Sdf.SpecifierDef
            spec.payloadList.Prepend(Sdf.Payload(target))
        return sdf_only(edit)

    def asset_attr(value, prim="/Avatar", name="dwg:extra"):
        from pxr import Sdf

        def edit(stage, layer):
            stage.GetPrimAtPath(prim).CreateAttribute(name, Sdf.ValueTypeNames.Asset).Set(Sdf.AssetPath(value))
        return edit

    def asset_array(values):
        from pxr import Sdf

        def edit(stage, layer):
            a = stage.GetPrimAtPath("/Avatar").CreateAttribute("dwg:extras", Sdf.ValueTypeNames.AssetArray)
            a.Set(Sdf.AssetPathArray([Sdf.AssetPath(v) for v in values]))
        return edit

    def clips(stage, layer):
        from pxr import Sdf, Usd
        Usd.ClipsAPI(stage.GetPrimAtPath("/Avatar")).SetClipAssetPaths([Sdf.AssetPath(outside)])

    def graph_path(value):  # an asset path on a graph record, pointing at ONNX bytes elsewhere
        return asset_attr(value, prim="/Avatar/Graphs/skinning", name="dwg:onnxFile")

    edits = {
        "sublayer_fifo": sublayer(fifo_target), "sublayer_file": sublayer(outside),
        "sublayer_relative": sublayer("../outside.usda"), "reference_file": reference(outside),
        "reference_fifo": reference(fifo_target), "payload_file": payload(outside), "payload_fifo": payload(fifo_target),
        "asset_absolute": asset_attr("/etc/passwd"), "asset_dotdot": asset_attr("../outside.usda"),
        "asset_fifo": asset_attr(fifo_target), "asset_url": asset_attr("http://example.com/x.usda"),
        "asset_on_skeleton": asset_attr(outside, prim="/Avatar/Skeleton"),
        "asset_array_outside": asset_array([STAGE, outside]), "clips": clips,
        "graph_absolute": graph_path("/etc/passwd"), "graph_dotdot": graph_path("graphs/../../x.onnx"),
        "graph_missing": graph_path("graphs/none.onnx"), "graph_drive": graph_path("C:/x.onnx"),
        "graph_fifo": graph_path(fifo_target),
        # --- schema values
        "version_99": _attr("/Avatar", "dwg:formatVersion", 99), "version_0": _attr("/Avatar", "dwg:formatVersion", 0),
        "sh_degree_7": _attr("/Avatar/FreeGaussians", "radiance:sphericalHarmonicsDegree", 7),
        "positions_nan": _free("positions", lambda v: [(float("nan"),) * 3] + list(v)[1:]),
        "positions_inf": _free("positions", lambda v: [(float("inf"), 0, 0)] + list(v)[1:]),
        "positions_short": _free("positions", lambda v: list(v)[:-1]),
        "no_free_gaussians": lambda stage, layer: [stage.GetPrimAtPath("/Avatar/FreeGaussians").GetAttribute(n).Set([])
                                                   for n in ("positions", "orientations", "scales", "opacities",
                                                             "radiance:sphericalHarmonicsCoefficients",
                                                             "primvars:skel:jointIndices", "primvars:skel:jointWeights")],
        "scales_negative": _free("scales", lambda v: [(-1.0, 1.0, 1.0)] + list(v)[1:]),
        "opacities_negative": _free("opacities", lambda v: [-1.0] + list(v)[1:]),
        "quat_zero": _free("orientations", lambda v: [type(v[0])(0.0)] + list(v)[1:]),
        "joint_index_out_of_range": _free("primvars:skel:jointIndices", lambda v: [10**6] + list(v)[1:]),
        "weights_nan": _free("primvars:skel:jointWeights", lambda v: [float("nan")] + list(v)[1:]),
        "bind_singular": _attr_fn("/Avatar/Skeleton", "bindTransforms", _singular),
        "bind_short": _attr_fn("/Avatar/Skeleton", "bindTransforms", lambda v: list(v)[:-1]),
        "joints_short": _attr_fn("/Avatar/Skeleton", "joints", lambda v: list(v)[:-1]),
        "rest_joints_short": _attr_fn("/Avatar/Skeleton", "dwg:restJoints", lambda v: list(v)[:-1]),
        "up_axis_z": lambda stage, layer: stage.SetMetadata("upAxis", "Z"),
        "meters_per_unit": lambda stage, layer: stage.SetMetadata("metersPerUnit", 0.01),
        "no_free_prim": lambda stage, layer: stage.RemovePrim("/Avatar/FreeGaussians"),
        "no_parts": lambda stage, layer: [stage.RemovePrim(c.GetPath()) for c in
                                          list(stage.GetPrimAtPath("/Avatar/Parts").GetChildren())],
        "bound_triangles_out_of_range": _attr_fn("/Avatar/BoundGaussians", "dwg:triangles", lambda v: [10**7] + list(v)[1:]),
        "prompt_wrong_type": lambda stage, layer: (stage.GetPrimAtPath("/Avatar").RemoveProperty("dwg:formatVersion"),
                                                   stage.GetPrimAtPath("/Avatar").CreateAttribute(
                                                       "dwg:formatVersion", _type("string")).Set("1")),
    }
    for name, edit in edits.items():
        out[name] = f(name + ".usdz")
        _restage(out[name], f("work_" + name), edit)
    # --- foreign graphs (valid ONNX, wrong contract)
    # --- graph records in the stage (/Avatar/Graphs/<name>: dwg:onnx bytes, dwg:interfaceVersion)
    skinning, nrdeform = _sample_graph("skinning"), _sample_graph("nrdeform")
    graph_edits = {
        "no_graphs": lambda stage, layer: stage.RemovePrim("/Avatar/Graphs"),
        "graph_nrdeform_missing": lambda stage, layer: stage.RemovePrim("/Avatar/Graphs/nrdeform"),
        "graph_unknown_name": _set_graph("extra", nrdeform, 1),
        "graph_interface_newer": _set_graph("skinning", version=99),
        "graph_interface_older": _set_graph("skinning", version=1),
        "graph_interface_zero": _set_graph("nrdeform", version=0),
        "graph_interface_string": _set_graph("nrdeform", version="1"),
        "graph_interface_missing": lambda stage, layer: stage.GetPrimAtPath("/Avatar/Graphs/skinning").RemoveProperty(
            "dwg:interfaceVersion"),
        "graph_onnx_missing": lambda stage, layer: stage.GetPrimAtPath("/Avatar/Graphs/nrdeform").RemoveProperty(
            "dwg:onnx"),
        "graph_onnx_empty": _set_graph("skinning", b""),
        "graph_onnx_string": _set_graph("nrdeform", "not bytes", type_name="string"),
        "graph_onnx_ints_300": _set_graph("nrdeform", [300] * 16, type_name="int[]"),
        "graph_onnx_floats": _set_graph("nrdeform", [0.5] * 16, type_name="float[]"),
        "graph_swapped": lambda stage, layer: (_set_graph("skinning", nrdeform)(stage, layer),
                                               _set_graph("nrdeform", skinning)(stage, layer)),
        "graph_skinning_as_nrdeform": _set_graph("nrdeform", skinning),
        "graph_truncated": _set_graph("skinning", skinning[:len(skinning) // 2]),
        "graph_bytes_garbage": _set_graph("skinning", b"\x08\x01garbage" * 50),
        "graph_bytes_one_byte": _set_graph("skinning", b"\x00"),
    }
    graph_edits.update({"graph_" + name: _set_graph("nrdeform", blob) for name, blob in _foreign_graphs().items()})
    for name, edit in graph_edits.items():
        out[name] = f(name + ".usdz")
        _restage(out[name], f("work_" + name), edit)
    for d in os.listdir(root):
        if d.startswith("work_"):
            shutil.rmtree(f(d))
    return out


def _type(name):
    from pxr import Sdf
    return Sdf.ValueTypeNames.Find(name)


def _singular(v):
    from pxr import Gf
    return [Gf.Matrix4d(0.0)] + list(v)[1:]


def _attr_fn(path, name, fn):
    def edit(stage, layer):
        a = stage.GetPrimAtPath(path).GetAttribute(name)
        a.Set(fn(a.Get()))
    return edit


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("attack_assets"))
    crafted = _build(os.path.join(root, "in"))
    outdir = os.path.join(root, "out")
    os.mkdir(outdir)
    cases = []
    for name, avatar in crafted.items():
        watch = [p for p in (avatar, MOTION) if os.path.isfile(p) and not os.path.islink(p)]
        cases.append({"id": name, "cli": "dwg.runtime.play:main", "folder": root, "watch": watch,
                      "argv": [avatar, MOTION, "-o", os.path.join(outdir, name + ".mp4"), "--quiet",
                               "--size", "32", "--max-frames", "2"]})
    return crafted, run_cases(cases)


def test_every_crafted_package_is_refused_in_one_line(results):
    crafted, res = results
    assert len(crafted) >= 100
    failures = {}
    for name in crafted:
        try:
            check(res[name], "dwg-play")
        except AssertionError as e:
            failures[name] = str(e)[:300]
    assert not failures, failures


def test_refusals_name_the_problem(results):
    _, res = results
    expect = {"duplicate_stage": "twice", "duplicate_entry": "twice", "overlapping": "overlaps",
              "many_entries_10MB": "entries, more than", "sublayer_fifo": "sublayer, reference or payload",
              "reference_fifo": "sublayer, reference or payload", "payload_file": "sublayer, reference or payload",
              "asset_fifo": "outside the package", "asset_array_outside": "outside the package",
              "clips": "clips", "dev_zero": "not a regular file", "fifo": "not a regular file",
              "bind_singular": "singular", "no_free_gaussians": "no free Gaussians",
              "graph_two_outputs": "outputs", "graph_wrong_shapes": "output 0", "graph_int_input": "onnxruntime failed",
              "graph_rank3_input": "onnxruntime failed", "graph_int_outputs": "float32",
              "trailing_sep": "separator", "stage_not_first": "does not start with the avatar stage",
              "no_graphs": "Graphs", "graph_nrdeform_missing": "no such graph",
              "graph_unknown_name": "unknown to this dwg", "graph_interface_newer": "newer",
              "graph_interface_older": "older", "graph_interface_zero": "positive int", "graph_interface_string": "expected an int",
              "graph_onnx_missing": "dwg:onnx", "graph_onnx_ints_300": "expected uchar[]", "graph_onnx_floats": "expected uchar[]",
              "graph_huge_allocation": "Graphs/nrdeform.dwg:onnx",
              "graph_swapped": "differ from this player's", "graph_renamed_input": "differ from this player's",
              "graph_bytes_garbage": "cannot load the graph"}
    wrong = {k: res[k]["stderr"] for k, v in expect.items() if v not in res[k]["stderr"]}
    assert not wrong, wrong

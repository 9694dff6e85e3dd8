"""Standard 3DGS PLY files, read and written (numpy only): the one home of the layout.

The property order of Inria's 3D Gaussian Splatting code (``save_ply`` / ``load_ply`` in
graphdeco-inria/gaussian-splatting, scene/gaussian_model.py), binary little endian:

x y z nx ny nz f_dc_0..2 f_rest_0..(3 (K - 1) - 1) (channel-major: all red coefficients, then green,
then blue) opacity (logit) scale_0..2 (log) rot_0..3 (wxyz, not necessarily unit).

The SH degree d (0..3) follows from the f_rest count 3 ((d + 1)^2 - 1). Inria's loader asserts 45
f_rest properties for its default degree 3, so :func:`write_ply` pads to degree 3 unless told
otherwise. :func:`read_ply` takes any property order and float/double/integer properties (other
viewers write them), reads the vertex element with one structured dtype built from the header,
and checks its size against the file before allocating anything.
"""
from __future__ import annotations

import os

import numpy as np

from dwg.runtime.gaussians import GaussianCloud, pad_sh
from dwg.usd import atomic_output
from dwg.usd.errors import DwgError

MAX_HEADER = 1 << 16
PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
             "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
             "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
REQUIRED = (["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity"] + [f"scale_{i}" for i in range(3)]
            + [f"rot_{i}" for i in range(4)])


class PlyError(DwgError):
    """A PLY file is malformed or cannot be written (the message names the file, the field and the fix)."""


def property_names(sh_degree: int) -> list[str]:
    """The vertex properties of a degree-``sh_degree`` 3DGS PLY, in Inria's order."""
    rest = 3 * ((sh_degree + 1) ** 2 - 1)
    return (["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(rest)]
            + ["opacity", "scale_0", "scale_1", "scale_2"] + [f"rot_{i}" for i in range(4)])


def write_ply(path, positions, quats, scales, opacities, sh, *, field="output path", inputs=(),
              sh_degree: int | None = 3, error: type = None) -> None:
    """positions (N,3), quats (N,4) wxyz, scales (N,3) linear, opacities (N,) linear, sh (N,K,3).

    ``sh_degree``: the degree written (zeros above the data's own; default 3, what Inria's loader
    expects; None: the data's degree). Flat Gaussians (scale 0) are written as log(1e-8) and opacity
    is clipped to (1e-6, 1 - 1e-6) so that the log and logit stay finite. ``field``/``inputs``/``error``:
    as :func:`dwg.usd.atomic_output` (error defaults to :class:`PlyError`)."""
    sh = np.asarray(sh, np.float32)
    n = sh.shape[0]
    if sh_degree is not None:
        sh = pad_sh(sh, int(sh_degree))
    k = sh.shape[1]
    rest = np.transpose(sh[:, 1:, :], (0, 2, 1)).reshape(n, 3 * (k - 1))  # channel-major
    op = np.clip(np.asarray(opacities, np.float64), 1e-6, 1 - 1e-6)
    cols = [positions, np.zeros((n, 3)), sh[:, 0, :], rest, np.log(op / (1 - op))[:, None],
            np.log(np.maximum(scales, 1e-8)), quats]
    data = np.concatenate([np.asarray(c, np.float64).reshape(n, -1) for c in cols], 1).astype("<f4")
    names = property_names(int(round(np.sqrt(k))) - 1)
    header = "ply\nformat binary_little_endian 1.0\n" + f"element vertex {n}\n"
    header += "".join(f"property float {p}\n" for p in names) + "end_header\n"
    with atomic_output(path, field=field, inputs=inputs, suffix=".ply", error=error or PlyError) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(data.tobytes())


def write_cloud(path, cloud: GaussianCloud, **kwargs) -> None:
    """:func:`write_ply` of a :class:`GaussianCloud`."""
    write_ply(path, cloud.means, cloud.quats, cloud.scales, cloud.opacities, cloud.sh, **kwargs)


def _header(path):
    fix = "pass a binary 3DGS .ply (Inria layout)"
    with open(path, "rb") as f:
        head = f.read(MAX_HEADER)
    if not head.startswith(b"ply\n") and not head.startswith(b"ply\r\n"):
        raise PlyError.at(path, "magic", "not a PLY file", fix)
    end = head.find(b"end_header\n")
    if end < 0:
        raise PlyError.at(path, "header", f"no end_header within {MAX_HEADER} bytes", fix)
    lines = head[:end].decode("ascii", "replace").splitlines()
    offset = end + len(b"end_header\n")
    fmt, elements = None, []
    for line in lines[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format":
            fmt = w[1] if len(w) > 1 else ""
        elif w[0] == "element" and len(w) == 3:
            try:
                count = int(w[2])
            except ValueError:
                count = -1
            if count < 0:
                raise PlyError.at(path, f"element {w[1]}", f"count {w[2]!r} is not a whole number", fix)
            elements.append((w[1], count, []))
        elif w[0] == "property" and elements:
            if w[1] == "list":
                elements[-1][2].append((w[-1], None))
            elif len(w) == 3 and w[1] in PLY_TYPES:
                elements[-1][2].append((w[2], PLY_TYPES[w[1]]))
            else:
                raise PlyError.at(path, "header", f"property line {line!r} is not understood", fix)
        else:
            raise PlyError.at(path, "header", f"line {line!r} is not understood", fix)
    if fmt not in ("binary_little_endian", "binary_big_endian"):
        raise PlyError.at(path, "format", f"{fmt!r} is not read (only binary PLY)", "convert the file to binary PLY")
    return fmt, elements, offset


def read_ply(path) -> GaussianCloud:
    """A 3DGS PLY as a :class:`GaussianCloud` (opacities sigmoid-ed, scales exp-ed, quats normalised)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise PlyError.at(path, "file", "does not exist", "pass a 3DGS .ply scene")
    fmt, elements, offset = _header(path)
    if not elements or elements[0][0] != "vertex":
        raise PlyError.at(path, "element vertex", "must come first", "pass a 3DGS .ply (one vertex element)")
    _, n, props = elements[0]
    names = [p for p, _ in props]
    if any(t is None for _, t in props):
        raise PlyError.at(path, "element vertex", "has list properties", "pass a 3DGS .ply (scalar properties)")
    missing = [p for p in REQUIRED if p not in names]
    if missing:
        raise PlyError.at(path, f"property {missing[0]}", "missing", "pass a 3DGS .ply with "
                          "x y z f_dc_0..2 opacity scale_0..2 rot_0..3 (Inria's layout)")
    rest = sorted((p for p in names if p.startswith("f_rest_")), key=lambda p: int(p[7:]) if p[7:].isdigit() else -1)
    degree = {0: 0, 9: 1, 24: 2, 45: 3}.get(len(rest))
    if degree is None or rest != [f"f_rest_{i}" for i in range(len(rest))]:
        raise PlyError.at(path, "f_rest", f"{len(rest)} properties fit no SH degree", "pass 0, 9, 24 or 45 "
                          "f_rest_i properties numbered from 0 (SH degree 0..3)")
    order = "<" if fmt == "binary_little_endian" else ">"
    dtype = np.dtype([(p, order + t) for p, t in props])
    need = offset + n * dtype.itemsize
    size = os.path.getsize(path)
    if size < need:
        raise PlyError.at(path, "element vertex", f"{n} vertices need {need} bytes but the file has {size}",
                          "the file is truncated; export it again")
    v = np.fromfile(path, dtype=dtype, count=n, offset=offset)

    def cols(ps):
        return np.stack([v[p].astype(np.float64) for p in ps], 1) if ps else np.zeros((n, 0))

    means, dc, op = cols(["x", "y", "z"]), cols([f"f_dc_{i}" for i in range(3)]), cols(["opacity"])[:, 0]
    f_rest = cols(rest).reshape(n, 3, -1).transpose(0, 2, 1)  # channel-major -> (N, K-1, 3)
    log_scales, quats = cols([f"scale_{i}" for i in range(3)]), cols([f"rot_{i}" for i in range(4)])
    for name, a in (("x y z", means), ("f_dc/f_rest", dc), ("f_rest", f_rest), ("opacity", op),
                    ("scale", log_scales), ("rot", quats)):
        bad = ~np.isfinite(a.reshape(n, -1)).all(1)
        if bad.any():
            raise PlyError.at(path, name, f"vertex {int(np.argmax(bad))} holds NaN or inf ({int(bad.sum())} "
                              "vertices in all)", "remove those Gaussians from the scene")
    norm = np.linalg.norm(quats, axis=1, keepdims=True)
    quats = np.where(norm > 0, quats / np.where(norm > 0, norm, 1.0), [1.0, 0.0, 0.0, 0.0])
    return GaussianCloud(means=means.astype(np.float32), quats=quats.astype(np.float32),
                         scales=np.exp(np.minimum(log_scales, 80.0)).astype(np.float32),
                         opacities=(1.0 / (1.0 + np.exp(-op))).astype(np.float32),
                         sh=np.concatenate([dc[:, None, :], f_rest], 1).astype(np.float32))

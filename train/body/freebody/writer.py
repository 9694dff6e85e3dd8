"""Deterministic writers: rebuilds of the free body are bit-for-bit identical."""
from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
import zipfile

import numpy as np

from .recipe import OUTPUT_FILES, ZIP_DATE


def _npy_bytes(a):
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(a, order="C", copy=True), allow_pickle=False)
    return buf.getvalue()


def write_npz(path, arrays):
    """npz with fixed member dates and order, so rebuilds are bit-for-bit identical."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with zipfile.ZipFile(tmp, "w") as z:
        for key, a in arrays.items():
            info = zipfile.ZipInfo(f"{key}.npy", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            z.writestr(info, _npy_bytes(a), compresslevel=9)
    tmp.replace(path)


def write_outputs(out_dir, arrays, seg, flame_ids):
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_npz(out_dir / OUTPUT_FILES[0], arrays)
    tmp = out_dir / (OUTPUT_FILES[1] + ".tmp")
    tmp.write_text(json.dumps(seg, separators=(",", ":")) + "\n")
    tmp.replace(out_dir / OUTPUT_FILES[1])
    tmp = out_dir / (OUTPUT_FILES[2] + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(_npy_bytes(flame_ids))
    tmp.replace(out_dir / OUTPUT_FILES[2])


def sha256s(folder):
    return {n: hashlib.sha256((Path(folder) / n).read_bytes()).hexdigest() for n in OUTPUT_FILES}

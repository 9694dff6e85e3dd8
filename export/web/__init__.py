"""``dwg-export --web DIR``: a self-contained static folder that plays an avatar in a WebGL2 page.

    DIR/index.html      the page (controls, canvas)
    DIR/player.js       the page: WebGL2 splatting, controls, the window.dwg hook
    DIR/skin.js         skinning, SH colour, depth sort, NRDeform calls (Engine); no third-party code
    DIR/worker.js       the Web Worker that runs skin.js's Engine off the page's thread
    DIR/nrdeform.onnx   with --nrdeform: the avatar's NRDeform graph; DIR/vendor/ onnxruntime-web
    DIR/avatar.json     manifest: counts, skeleton parents, canonical bounds, page fps, the arrays
                        of avatar.bin (name -> dtype, shape, byte offset) and the motions
    DIR/avatar.bin      the avatar's arrays, little-endian, each 4-byte aligned
    DIR/motions/*.bin   one per motion, float32 (F, 55*3 + 3 + E): the 55 SMPL-X joint rotations
                        (axis-angle, the skinning graph's order), transl, expression; resampled
                        to the page's frame rate with ``dwg.runtime.motion.resample``

The page skins every frame the way the ``skinning`` graph does (``dwg.export.skinning``: forward
kinematics in double, free Gaussians by their top-K joint influences with Shepperd's quaternion of
the blended linear part, mesh-bound Gaussians at their barycentrics on the skinned, expression-
blended part triangles, turning with the triangle frame times their local rotation) and splats
with ``dwg.runtime.splat``'s conventions, colour from SH of degree 0-3 towards the camera centre.
With ``--nrdeform`` the folder also holds the avatar's NRDeform graph and onnxruntime-web's WASM
build (``dwg.export.web.vendor``) and the page offers a toggle that runs it every frame. The
per-frame work runs in a Web Worker (``skin.js``'s Engine in ``worker.js``).

Arrays are float16 where the render parity with ``dwg.runtime`` holds (tests/test_web.py: 64-76 dB
on the sample); positions, skin weights, part vertices and the skeleton stay float32: in float16
they saved 0.3 MB of 3.4 and cost 5-7 dB (a 33-level worst pixel), being metres a metre from the
origin and weights that multiply whole transforms.
"""
from __future__ import annotations

import json
import os
import re
from importlib import resources

import numpy as np

from dwg.runtime.avatar import dense_weights, motion_params, static_feeds
from dwg.runtime.graphs import PARAM_SIZES
from dwg.runtime.motion import load_motion, resample
from dwg.runtime.play import sample_paths
from dwg.usd import AssetError, AvatarAsset, read_avatar
from dwg.usd.files import atomic_output_dir, check_output

PAGE_FPS = 30.0
MANIFEST = "avatar.json"
STATIC_FILES = ("index.html", "player.js", "skin.js", "worker.js")
WEB_FORMAT = 2  # bumped with every change of the folder layout that player.js reads


def _top_k(dense: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Dense (V, J) skin weights -> (V, K) joint indices (uint8) and weights, K = most non-zeros in a row."""
    k = max(1, int((dense > 0).sum(1).max()))
    idx = np.argsort(-dense, axis=1, kind="stable")[:, :k]
    return idx.astype(np.uint8), np.take_along_axis(dense, idx, 1).astype(np.float32)


def web_arrays(asset: AvatarAsset) -> tuple[dict, dict, dict]:
    """The page's arrays, metadata and graphs from an avatar (the one place that reads the asset).

    Returns (arrays, meta, graphs): arrays name -> numpy array in its stored dtype; meta small JSON
    values; graphs name -> ONNX bytes the page may run (``nrdeform``: canonical free positions
    (N, 3) as ``deform_features`` + body_pose (1, 63) -> offsets, ``dwg.runtime.graphs.NRDEFORM_INPUTS``).
    Colours are stored as the SH coefficients (N, (degree + 1)^2, 3), DC first; the page evaluates
    them every frame towards the camera centre with dwg.runtime's max(0, 0.5 + SH).
    """
    free = (asset.free.positions, asset.free.orientations, asset.free.scales, asset.free.opacities, asset.free.sh)
    bound = (asset.bound.positions, asset.bound.orientations, asset.bound.scales, asset.bound.opacities,
             asset.bound.sh)
    parents, sh_degree, prompt = asset.skeleton.parents, int(asset.sh_degree), asset.prompt
    J = len(parents)
    if J > 255:
        raise AssetError(f"Skeleton.joints: {J} joints do not fit the page's uint8 joint indices; use <= 255")
    feeds = static_feeds(asset)
    free_idx, free_w = _top_k(dense_weights(asset.free.joint_indices, asset.free.joint_weights, J))
    part_idx, part_w = _top_k(feeds["part_weights"])
    f16 = np.float16
    arrays = {
        "rest_joints": feeds["rest_joints"],
        "bind_inverse": feeds["bind_inverse"].reshape(J, 16),
        "free_positions": free[0].astype(np.float32),
        "free_rotations": free[1].astype(f16),
        "free_scales": free[2].astype(f16),
        "free_opacities": free[3].astype(f16),
        "free_sh": free[4].astype(f16),
        "free_joint_indices": free_idx,
        "free_joint_weights": free_w,
        "part_points": feeds["part_points"],
        "part_exprdirs": feeds["part_exprdirs"].astype(f16),
        "part_joint_indices": part_idx,
        "part_joint_weights": part_w,
        "bound_triangles": feeds["bound_triangles"].astype(np.uint32),
        "bound_triangle_index": feeds["bound_triangle_index"].astype(np.uint32),
        "bound_barycentrics": feeds["bound_barycentrics"].astype(f16),
        "bound_local_rotations": feeds["bound_local_rotations"].astype(f16),
        "bound_scales": bound[2].astype(f16),
        "bound_opacities": bound[3].astype(f16),
        "bound_sh": bound[4].astype(f16),
    }
    lo, hi = free[0].min(0), free[0].max(0)
    meta = {"joints": J, "parents": [int(p) for p in parents], "num_free": int(free[0].shape[0]),
            "num_bound": int(bound[0].shape[0]), "num_expression": int(feeds["part_exprdirs"].shape[0]),
            "bounds": [lo.tolist(), hi.tolist()], "prompt": prompt, "sh_degree": sh_degree}
    graphs = {"nrdeform": bytes(asset.graphs["nrdeform"].onnx)}
    return arrays, meta, graphs


def motion_rows(motion, asset: AvatarAsset, num_expression: int) -> np.ndarray:
    """(F, 55*3 + 3 + E) float32 rows: joint rotations in the graph's order, transl, expression
    (as ``dwg-play`` feeds the skinning graph: ``dwg.runtime.avatar.motion_params``)."""
    p = motion_params(asset, motion, 0, motion.num_frames, num_expression)
    return np.ascontiguousarray(np.concatenate([p[n] for n, _ in PARAM_SIZES] + [p["transl"], p["expression"]], 1),
                                np.float32)


def _pack(arrays: dict) -> tuple[bytes, dict]:
    blob, table = bytearray(), {}
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        blob += b"\0" * (-len(blob) % 4)
        table[name] = {"dtype": a.dtype.name, "shape": list(a.shape), "offset": len(blob)}
        blob += a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
    return bytes(blob), table


def _motion_name(path: str, taken: set) -> str:
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", os.path.splitext(os.path.basename(path))[0]) or "motion"
    name, i = base, 2
    while name in taken:
        name, i = f"{base}_{i}", i + 1
    taken.add(name)
    return name


def _is_web_folder(folder: str) -> bool:
    """A folder this exporter wrote earlier (it holds the manifest), which may be replaced."""
    return os.path.isfile(os.path.join(folder, MANIFEST))


def _check_page_graph(path, graph: bytes) -> None:
    """The page feeds the NRDeform graph NRDEFORM_INPUTS only; refuse a graph that takes others."""
    import onnxruntime as ort

    from dwg.runtime.graphs import NRDEFORM_INPUTS
    names = tuple(i.name for i in ort.InferenceSession(graph, providers=["CPUExecutionProvider"]).get_inputs())
    if names != NRDEFORM_INPUTS:
        raise AssetError(f"{path}: dwg:graphs:nrdeform takes {', '.join(names)}; the web page feeds "
                         f"{', '.join(NRDEFORM_INPUTS)} only; export without --nrdeform")


def export_web(out_dir, avatar_path, motion_paths=(), fps: float = PAGE_FPS, motion_fps=None,
               nrdeform: bool = False) -> str:
    """Write the web folder for ``avatar_path`` and ``motion_paths`` (the sample motion when empty).

    ``nrdeform``: also write the avatar's NRDeform graph (``nrdeform.onnx``) and onnxruntime-web
    (``vendor/``, ``dwg.export.web.vendor``), so the page offers an NRDeform toggle (off at start).

    The folder is built under a temporary name beside ``out_dir`` and renamed into place; an earlier
    folder written by this function is replaced, anything else is refused. Returns the folder.
    """
    if not motion_paths:
        motion_paths = [sample_paths()[1]]
    if not np.isfinite(fps) or fps <= 0:
        raise AssetError(f"--fps: {fps} must be a positive number of frames per second")
    inputs = [avatar_path, *motion_paths]
    target = os.path.abspath(out_dir)
    check_output(target, field="--web", inputs=inputs, folder=True, error=AssetError, replaceable=_is_web_folder)
    asset = read_avatar(avatar_path)
    arrays, meta, graphs = web_arrays(asset)
    if nrdeform:
        if "field" in asset.graphs:  # the page feeds positions as features: true of template avatars only
            raise AssetError(f"{avatar_path}: dwg:graphs:field: the web page cannot run a trained avatar's "
                             f"NRDeform (its features come from the field graph); export without --nrdeform")
        _check_page_graph(avatar_path, graphs["nrdeform"])
    motions, rows, taken = [], [], set()
    for p in motion_paths:
        m = resample(load_motion(p, fps=motion_fps), fps)
        r = motion_rows(m, asset, meta["num_expression"])
        name = _motion_name(p, taken)
        motions.append({"name": name, "file": f"motions/{name}.bin", "frames": int(r.shape[0]), "columns": int(r.shape[1])})
        rows.append(r)
    blob, table = _pack(arrays)
    manifest = dict(meta, format=WEB_FORMAT, fps=float(fps), arrays=table, motions=motions, nrdeform=None)
    with atomic_output_dir(target, field="--web", inputs=inputs, error=AssetError,
                           replaceable=_is_web_folder) as tmp:
        static = resources.files("dwg.export.web") / "static"
        for f in STATIC_FILES:
            with open(os.path.join(tmp, f), "wb") as out:
                out.write((static / f).read_bytes())
        with open(os.path.join(tmp, "avatar.bin"), "wb") as out:
            out.write(blob)
        os.makedirs(os.path.join(tmp, "motions"))
        for m, r in zip(motions, rows):
            with open(os.path.join(tmp, m["file"]), "wb") as out:
                out.write(r.astype("<f4").tobytes())
        if nrdeform:
            from dwg.export.web.vendor import vendor_onnxruntime
            with open(os.path.join(tmp, "nrdeform.onnx"), "wb") as out:
                out.write(graphs["nrdeform"])
            manifest["nrdeform"] = {"graph": "nrdeform.onnx", "runtime": vendor_onnxruntime(tmp)}
        with open(os.path.join(tmp, MANIFEST), "w") as out:
            json.dump(manifest, out, indent=1)
    return target


def make_server(folder, port: int = 8000, host: str = "127.0.0.1"):
    """An HTTP server for ``folder`` on ``host:port`` (0: any free port); call ``serve_forever``."""
    import functools
    import http.server

    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    handler = functools.partial(Quiet, directory=os.fspath(folder))
    return http.server.ThreadingHTTPServer((host, port), handler)

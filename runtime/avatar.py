"""A loaded avatar on the CPU: read the .usdz, run its ONNX graphs, render with ``dwg.runtime.splat``.

    from dwg.runtime import Avatar
    from dwg.runtime.motion import load_motion
    avatar = Avatar.load("avatar.usdz")
    posed = avatar.pose(avatar.motion_params(load_motion("walk.npz"), 0, 8))
    rgb = avatar.render(posed, 0, avatar.front_camera(512))   # (512, 512, 3) uint8

The graphs' interface is ``dwg.runtime.graphs`` (the names ``dwg.export.skinning`` exports); their
static inputs are built here from the asset's arrays (one home: the USD stage), once, at load time.
"""
from __future__ import annotations

import functools
import os
import time
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass

import numpy as np

from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.graphs import (BOUND_STATIC_INPUTS, GRAPH_INPUTS, GRAPH_OUTPUTS, PARAM_SIZES, STATIC_INPUTS,
                                check_graphs)
from dwg.runtime.pipeline import at_once
from dwg.runtime.rotations import quat_from_rotmat, quat_to_rotmat, triangle_frames
from dwg.runtime.splat import splat, to_rgb8
from dwg.usd import AssetError, AvatarAsset, PartMesh, read_avatar


def dense_weights(idx: np.ndarray, w: np.ndarray, J: int) -> np.ndarray:
    """Sparse skin weights (V, K) joint indices and weights -> dense (V, J) float32."""
    out = np.zeros((idx.shape[0], J), np.float32)
    np.add.at(out, (np.repeat(np.arange(idx.shape[0]), idx.shape[1]), idx.ravel()), w.ravel())
    return out


def sparse_correctives(posedirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose correctives (V, 3, C) -> the sparse form an asset stores: the indices (n,) int32 of the
    vertices that have any, and their (n, 3, C) blend shapes."""
    keep = np.flatnonzero(np.abs(posedirs).reshape(len(posedirs), -1).max(1, initial=0) > 0).astype(np.int32)
    return keep, posedirs[keep]


def corrective_feeds(meshes, C: int, dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Sparse pose correctives of meshes, concatenated, as the skinning graph takes them (and
    ``dwg.train.avatar.posing.pose_correctives``): meshes are (vertex count, corrective vertices (n,),
    their correctives (n, 3, C)); returns posedirs (C, 3 (n + 1)) with block 0 zero, and per vertex
    (V,) int64 the block that holds its correctives (0: none)."""
    blocks, index, off = [np.zeros((C, 1, 3), dtype)], [], 0
    for num_vertices, vertices, correctives in meshes:
        idx = np.zeros(num_vertices, np.int64)
        n = len(vertices)
        if n:
            idx[vertices] = off + 1 + np.arange(n)
            blocks.append(np.ascontiguousarray(np.transpose(correctives, (2, 0, 1)), dtype))  # (C, n, 3)
            off += n
        index.append(idx)
    return np.concatenate(blocks, 1).reshape(C, -1), np.concatenate(index)


def _widened(a: np.ndarray, k: int) -> np.ndarray:
    """Blend shapes (E, V, 3) zero-padded to the graph's width k."""
    return a if a.shape[0] == k else np.concatenate([a, np.zeros((k - a.shape[0],) + a.shape[1:], np.float32)])


def _mesh_feeds(parts, S: int, E: int, J: int) -> dict:
    """points, dense weights, expression / shape offsets and pose correctives of ``parts`` concatenated."""
    posedirs, index = corrective_feeds([(len(p.points), p.corrective_vertices, p.correctives) for p in parts],
                                       9 * (J - 1))
    return {
        "points": np.concatenate([p.points for p in parts]).astype(np.float32),
        "weights": np.concatenate([dense_weights(p.joint_indices, p.joint_weights, J) for p in parts]),
        "exprdirs": np.ascontiguousarray(_widened(np.concatenate([p.expression_offsets for p in parts], 1), E),
                                         np.float32),
        "shapedirs": np.ascontiguousarray(_widened(np.concatenate([p.shape_offsets for p in parts], 1), S),
                                          np.float32),
        "posedirs": posedirs, "posedir_index": index,
    }


def _widths(asset: AvatarAsset) -> tuple[int, int, int]:
    """(J, E, S): joints, and the graphs' expression and shape widths (at least one: a zero blend
    shape changes nothing)."""
    return len(asset.skeleton.joint_names), max(1, len(asset.expression_names)), max(1, len(asset.shape_names))


def static_feeds(asset: AvatarAsset) -> dict:
    """The skinning graph's per-avatar inputs (``STATIC_INPUTS``) and the mesh-bound Gaussians' ones
    of the bound_skinning graph (``BOUND_STATIC_INPUTS``, all M of them: ``bound_blocks`` cuts them
    into blocks), derived from the asset's arrays (float32 / int64).

    An asset without a Body part gets a stand-in triangle at the origin that nothing is bound to."""
    J, E, S = _widths(asset)
    pts, tris = asset.part_triangles()
    body = asset.body
    parts = _mesh_feeds([p for p in asset.parts if p is not body], S, E, J)
    if body is None:
        body = PartMesh("Body", np.zeros((3, 3), np.float32), np.array([[0, 1, 2]], np.int32),
                        np.zeros((3, 1), np.int32), np.ones((3, 1), np.float32), np.zeros((0, 3, 3), np.float32))
    bodyf = _mesh_feeds([body], S, E, J)
    used, tri_index = np.unique(asset.bound.triangles, return_inverse=True)
    canon = triangle_frames(pts[tris[asset.bound.triangles]].astype(np.float64))
    local = np.swapaxes(canon, -1, -2) @ quat_to_rotmat(asset.bound.orientations.astype(np.float64))
    jsd = asset.skeleton.joint_shapedirs
    return {
        "rest_joints": asset.skeleton.rest_joints.astype(np.float32),
        "joint_shapedirs": np.ascontiguousarray(np.concatenate(
            [jsd, np.zeros((J, 3, S - jsd.shape[2]), np.float32)], 2), np.float32),
        "bind_inverse": np.linalg.inv(asset.skeleton.bind_transforms).astype(np.float32),
        "keypoints": asset.skeleton.keypoints.astype(np.float32),
        "keypoint_weights": dense_weights(asset.skeleton.keypoint_joint_indices,
                                          asset.skeleton.keypoint_joint_weights, J),
        **{f"part_{k}": v for k, v in parts.items()},
        "bound_triangles": tris[used].astype(np.int64),
        "bound_triangle_index": tri_index.reshape(-1).astype(np.int64),
        "bound_barycentrics": asset.bound.barycentrics.astype(np.float32),
        "bound_local_rotations": quat_from_rotmat(local).astype(np.float32),
        **{f"body_{k}": v for k, v in bodyf.items()},
    }


def _without_body(feeds: dict) -> dict:
    """``static_feeds`` with a body mesh of no vertices: the skinning graph then poses no body (its
    other outputs are computed apart from it)."""
    out = dict(feeds)
    for k, v in feeds.items():
        if k in ("body_exprdirs", "body_shapedirs"):  # (E, V, 3)
            out[k] = v[:, :0]
        elif k == "body_posedirs":  # (C, 3 (n + 1)): block 0, the zero one, is kept
            out[k] = v[:, :3]
        elif k.startswith("body_"):  # points, weights, posedir_index: V first
            out[k] = v[:0]
    return out


def free_shapedirs(asset: AvatarAsset, S: int | None = None) -> np.ndarray:
    """(S, N, 3) float32: the body's shape directions at each free Gaussian's binding point (the
    barycentric blend of its triangle's corners; zeros without a body mesh), S the graph's width."""
    S = _widths(asset)[2] if S is None else S
    N, body = asset.num_free, asset.body
    if body is None:
        return np.zeros((S, N, 3), np.float32)
    dirs = np.ascontiguousarray(_widened(body.shape_offsets, S), np.float32)
    # Corner by corner into one array (a fresh (S, N, 3, 3) block of corners cost a 300k avatar's
    # load ~0.2 s, mostly page faults).
    corners = body.faces[asset.free.body_triangles]  # (N, 3)
    bary = asset.free.body_barycentrics.astype(np.float32)
    out, term = np.empty((S, N, 3), np.float32), np.empty((S, N, 3), np.float32)
    for k in range(3):
        np.take(dirs, corners[:, k], axis=1, out=term if k else out)
        if k:
            term *= bary[:, k, None]
            out += term
        else:
            out *= bary[:, 0, None]
    return out


def skinning_order(weights: np.ndarray) -> np.ndarray:
    """(N,) the order to store free Gaussians in, given their skin weights (N, J): by strongest joint,
    then second strongest (stable), so that a block of consecutive Gaussians (``free_blocks``) uses a
    few joints. Exporters and Stage II store them so; the player takes any order.

    100k free Gaussians of the free body's template in blocks of 8192: ~27 joints a block as sampled
    over the surface, ~10 in this order."""
    strongest = np.argsort(-np.asarray(weights), axis=1, kind="stable")[:, :2]
    return np.lexsort((strongest[:, 1], strongest[:, 0]))


@dataclass
class FreeBlock:
    """Free Gaussians lo..hi as the free_skinning graph takes them: the joints their weights use
    (at least two), their weights on those joints (n, J') and their shape directions (S, n, 3)."""

    lo: int
    hi: int
    joints: np.ndarray
    weights: np.ndarray
    shapedirs: np.ndarray


def _block_cuts(n: int, size: int) -> list[tuple[int, int]]:
    """(lo, hi) of n items in blocks of ``size``, the last up to twice that (none when n is 0)."""
    cuts = list(range(0, n, size))[:max(1, n // size)] + [n]
    return list(zip(cuts[:-1], cuts[1:]))


def free_blocks(asset: AvatarAsset, size: int) -> list[FreeBlock]:
    """The asset's free Gaussians cut into blocks of ``size`` (the last up to twice that), each with
    only the joints its weights use: a block reads those few weight columns instead of 55."""
    idx, w, dirs = asset.free.joint_indices, asset.free.joint_weights, free_shapedirs(asset)
    J = len(asset.skeleton.joint_names)
    out = []
    for lo, hi in _block_cuts(asset.num_free, size):
        bi, bw = idx[lo:hi], w[lo:hi]
        used = np.zeros(J, bool)
        used[bi[bw != 0]] = True
        used[np.flatnonzero(~used)[:max(0, 2 - used.sum())]] = True  # the graph takes two joints or more
        joints = np.flatnonzero(used)
        column = np.where(bw != 0, (np.cumsum(used) - 1)[bi], 0)  # each influence's column (zeros: any)
        rows = np.repeat(np.arange(hi - lo), bi.shape[1])
        weights = np.bincount(rows * len(joints) + column.ravel(), bw.ravel().astype(np.float64),
                              (hi - lo) * len(joints)).astype(np.float32).reshape(hi - lo, len(joints))
        out.append(FreeBlock(lo, hi, joints.astype(np.int64), weights, np.ascontiguousarray(dirs[:, lo:hi])))
    return out


@dataclass
class BoundBlock:
    """Mesh-bound Gaussians lo..hi as the bound_skinning graph takes them: the run of triangles
    first..last - 1 that holds theirs, and their ``BOUND_STATIC_INPUTS`` (triangle ids into that run)."""

    lo: int
    hi: int
    first: int
    last: int
    feeds: dict

    def inputs(self, table: np.ndarray, transl: np.ndarray) -> dict:
        """The bound_skinning graph's inputs for this block: the skinning graph's triangle frames
        ``table`` (F, T, 13), of which it takes its run, and ``transl`` (F, 3)."""
        return dict(self.feeds, bound_triangle_frames=np.ascontiguousarray(table[:, self.first:self.last]),
                    transl=transl)


def bound_blocks(feeds: dict, size: int) -> list[BoundBlock]:
    """The mesh-bound Gaussians of ``static_feeds`` cut into blocks of ``size`` (the last up to twice
    that), each with the run of triangles it uses: Gaussians stored triangle by triangle (as the
    exporters write them) make short runs, so a block gathers from a few hundred frames in cache."""
    index = feeds["bound_triangle_index"]
    out = []
    for lo, hi in _block_cuts(len(index), size):
        first, last = int(index[lo:hi].min()), int(index[lo:hi].max()) + 1
        block = {k: feeds[k][lo:hi] for k in BOUND_STATIC_INPUTS}
        block["bound_triangle_index"] = block["bound_triangle_index"] - first
        out.append(BoundBlock(lo, hi, first, last, block))
    return out


def hand_mean(asset: AvatarAsset):
    """(left (45,), right (45,)) hand mean that "relative" hand poses are added to: zero on the
    free body; None on an SMPL-X avatar, whose hand mean the asset does not carry."""
    return (np.zeros(45), np.zeros(45)) if asset.body_model_is_free else None


def motion_params(asset: AvatarAsset, motion, start: int, stop: int | None, num_expression: int) -> dict:
    """Frames [start, stop) of ``motion`` as the skinning graph's parameters for ``asset``: expression
    cut to ``num_expression``, the root of a converted (e.g. Z-up) motion turned about the asset's
    rest pelvis, relative hands on the asset's hand mean.

    Motions carry SMPL-X/FLAME expression coefficients (TalkSHOW, AMASS stage-ii, Motion-X): on an
    SMPL-X avatar they weight its expression blend shapes, on the free body (whose blend shapes are
    ARKit facial actions, with no published linear map from FLAME) they are not applied; the jaw
    and eye rotations still are (:func:`expression_note` says so)."""
    p = motion.params(start, stop, num_expression, rest_pelvis=asset.skeleton.rest_joints[0],
                      hand_mean=hand_mean(asset))
    if asset.body_model_is_free:
        p["expression"] = np.zeros_like(p["expression"])
    return p


def expression_note(asset: AvatarAsset, motion) -> str | None:
    """The line a player says when ``motion``'s expression coefficients cannot drive ``asset``."""
    if asset.body_model_is_free and motion.expression.size and np.abs(motion.expression).max() > 0:
        return (f"expression: the motion's {motion.expression.shape[1]} FLAME expression coefficients have no "
                "meaning on the free body's ARKit blend shapes and are not applied; jaw and eyes still play "
                "(an SMPL-X avatar shows them)")
    return None


@dataclass
class PosedGaussians:
    """F posed frames of one avatar, free Gaussians first, then mesh-bound ones (G = N + M).

    means (F, G, 3), quats (F, G, 4) wxyz, scales (F, G, 3) linear, opacities (G,), colors (G, C, 3)
    SH (DC first), sh_degree, joints (F, 144, 3) in SMPL-X output order, body_vertices (F, Vb, 3)
    float32 the posed template body mesh (triangles: ``Avatar.body_faces``), None when the asset
    carries no body mesh.
    """

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    sh_degree: int
    joints: np.ndarray
    body_vertices: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return int(self.means.shape[0])


# Fewest Gaussians per part when the field graph's work is shared out between cores.
_FIELD_PART = 4096
# Gaussian-frames per call of a trained NRDeform graph, and the fewest Gaussians a call takes (Avatar._deform).
_DEFORM_ROWS = 4096
_DEFORM_MIN_BLOCK = 256
# Free Gaussians per call of the free_skinning graph (free_blocks): their ~40 intermediate rows stay
# in cache. 100k free Gaussians, one thread, against all in one call with dense weights: 11.8 -> 7.3
# ms a frame at one frame a call, -> 5.6 at four (blocks of 8192). Blocks of 4096 against 8192
# (8.0 joints a block against 9.8): free graph alone, four frames a call, one thread, 4.09 / 4.31
# ms a frame; Avatar.pose with 2 workers, interleaved, 8 frames (dwg-play's chunk) 5.57 / 5.87 and
# 5.60 / 5.95, one frame 13.65 / 13.34 and 12.98 / 12.05. Fixed, so that a frame's numbers do not
# depend on how many frames a call poses.
_FREE_BLOCK = 4096
# Mesh-bound Gaussians per call of the bound_skinning graph (bound_blocks), fixed for the same reason.
# 61k bound Gaussians, one thread, CPU ms a frame, against all in one call: 2.47 -> 2.08 (8192) and
# 2.16 (4096) at one frame a call; 2.49 -> 1.80 and 1.61 at four.
_BOUND_BLOCK = 4096


def _cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def session_options(ort, threads: int | None = None):
    """Session options of the avatar's graphs: ``threads`` intra-op threads (onnxruntime's default,
    one per core, when None), pool threads that do not spin."""
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = int(threads)
    opts.log_severity_level = 3
    # onnxruntime's pool threads spin after each run by default: on a 2-core machine they took
    # the core the splatter's threads (and the encoder) needed next. benchmarks/play.py-style
    # runs, spinning vs not interleaved in one process: 7 of 8 pairs faster without, up to 1.4x.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts


def _one_thread(ort):
    """Session options of a one-thread session: onnxruntime computes on the calling thread."""
    one = ort.SessionOptions()
    one.intra_op_num_threads = 1
    one.log_severity_level = 3
    return one


def _open_session(ort, onnx: bytes, opts, path: str, name: str):
    try:
        return ort.InferenceSession(bytes(onnx), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise AssetError(f"{path}: Graphs/{name}.dwg:onnx: onnxruntime cannot load the graph "
                         f"({str(e).splitlines()[0][:160]}); re-export the avatar") from None


class Avatar:
    """An avatar ready to pose and render. ``timings`` accumulates seconds per stage."""

    def __init__(self, asset: AvatarAsset, path: str = "<avatar>", threads: int | None = None):
        import onnxruntime as ort

        self.asset = asset
        self.path = path
        opts = session_options(ort, threads)
        self.sessions = {}
        check_graphs(asset.graphs, path)
        self.trained = "field" in asset.graphs  # Stage II trained its NRDeform (else the identity)
        # Frames pose in groups at once, one per core (``_one_thread_sessions``); the field's parts likewise.
        self.frame_workers = max(1, int(threads) if threads else _cores())
        self._pool = None  # frame_workers - 1 threads for the calls run at once, opened on first use
        self._group_sessions = {}  # name -> one-thread session, opened on first use (_one_thread_sessions)
        # The skinning graphs' static inputs are built on a worker while the sessions open (300k
        # Gaussians: ~0.3 s each, mostly page faults and onnxruntime's graph setup, which overlap).
        def load():
            feeds = static_feeds(asset)
            return ({k: feeds[k] for k in STATIC_INPUTS}, free_blocks(asset, _FREE_BLOCK),
                    bound_blocks(feeds, _BOUND_BLOCK))

        feeds = self._workers().submit(load) if self.frame_workers > 1 else None
        try:
            self._open_sessions(ort, opts)
            self._canon_free = (asset.free.positions.astype(np.float32), asset.free.orientations.astype(np.float32),
                                asset.free.scales.astype(np.float32))
            self.deform_features = self._deform_features()  # its second part waits for the feeds' worker
            self.feeds, self._free_blocks, self._bound_blocks = load() if feeds is None else feeds.result()
        except np.linalg.LinAlgError:
            raise AssetError(f"{path}: Skeleton.bindTransforms: a bind matrix is singular; "
                             "re-export the avatar") from None
        finally:
            if feeds is not None and not feeds.cancel():
                wait([feeds])  # a failed load returns once its worker is idle again
        self._feeds_without_body = _without_body(self.feeds)
        self.num_expression = int(self.feeds["part_exprdirs"].shape[0])
        self.num_shapes = len(asset.shape_names)
        # (Fb, 3) int32 triangles of the posed body mesh (PosedGaussians.body_vertices), None without one.
        self.body_faces = None if asset.body is None else asset.body.faces.astype(np.int32)
        self.opacities = np.concatenate([asset.free.opacities, asset.bound.opacities]).astype(np.float32)
        self.colors = np.concatenate([asset.free.sh, asset.bound.sh]).astype(np.float32)
        self._bound_scales = asset.bound.scales.astype(np.float32)
        # A template's NRDeform returns zero offsets (checked once here), so posing skips it.
        self._identity_deform = not self.trained and self._returns_zeros()
        # The graphs the blocks of Gaussians run (after the skinning graph).
        self._block_graphs = ("free_skinning", "bound_skinning") + (() if self._identity_deform else ("nrdeform",))
        # Canonical box of the free Gaussians (lo, hi) (3,) each: the cameras frame it every frame.
        self.bounds = (asset.free.positions.min(0), asset.free.positions.max(0))
        self.timings = {"deformation": 0.0, "skinning": 0.0, "splat": 0.0}

    def _open_sessions(self, ort, opts) -> None:
        """One session per graph of the asset, each checked against this player's interface."""
        path = self.path
        for name in GRAPH_INPUTS:
            if name not in self.asset.graphs:  # the optional field graph of trained avatars
                continue
            # The field graph runs once, at load, in parts at once on one-thread runs (_deform_features).
            self.sessions[name] = sess = _open_session(ort, self.asset.graphs[name].onnx,
                                                       _one_thread(ort) if name == "field" else opts, path, name)
            got = tuple(i.name for i in sess.get_inputs())
            if got != GRAPH_INPUTS[name]:
                raise AssetError(f"{path}: Graphs/{name}.dwg:onnx: inputs {got} differ from this player's "
                                 f"{GRAPH_INPUTS[name]}; re-export the avatar with this dwg")
            if len(sess.get_outputs()) != len(GRAPH_OUTPUTS[name]):
                raise AssetError(f"{path}: Graphs/{name}.dwg:onnx: {len(sess.get_outputs())} outputs, this player "
                                 f"reads {len(GRAPH_OUTPUTS[name])}; re-export the avatar with this dwg")

    def _deform_features(self) -> np.ndarray:
        """NRDeform's per-Gaussian static input, once per avatar: the field graph's features at the
        canonical free positions (trained avatars), else the positions themselves (identity deform)."""
        pos = self._canon_free[0]
        if not self.trained:
            return pos
        # One part per core, on one session (onnxruntime runs a session from several threads at once).
        # 300k Gaussians, 2 cores: 0.78-0.86 s in two one-thread runs, 1.04-1.29 s in one two-thread
        # run (its GatherElements, most of the graph, runs on one thread).
        parts = np.array_split(pos, self.frame_workers if len(pos) >= _FIELD_PART * self.frame_workers else 1)
        calls = [functools.partial(self._run, "field", {"positions": p}, ((len(p), None), (len(p), 3), (len(p),)))
                 for p in parts]
        outs = at_once(self._workers() if len(calls) > 1 else None, calls)
        return outs[0][0] if len(outs) == 1 else np.concatenate([o[0] for o in outs])

    @classmethod
    def load(cls, path, threads: int | None = None) -> "Avatar":
        """Read and validate the package at ``path`` and open its graphs from the packed bytes."""
        return cls(read_avatar(path), str(path), threads)

    @property
    def hand_mean(self):
        """See :func:`hand_mean`."""
        return hand_mean(self.asset)

    def motion_params(self, motion, start: int = 0, stop: int | None = None) -> dict:
        """Frames [start, stop) of ``motion`` as this avatar's :meth:`pose` input (:func:`motion_params`)."""
        return motion_params(self.asset, motion, start, stop, self.num_expression)

    @property
    def num_gaussians(self) -> int:
        return self.asset.num_free + self.asset.num_bound

    def _run(self, name: str, feeds: dict, shapes: tuple, sessions: dict | None = None) -> list:
        """Run one graph (of ``sessions``, default ``self.sessions``); a foreign graph's failure
        (dtype, shape, rank, allocation) or outputs of the wrong shape are an AssetError naming the
        graph. ``shapes``: expected shape per output (None for a free dimension)."""
        try:
            outs = (self.sessions if sessions is None else sessions)[name].run(None, feeds)
        except MemoryError:
            raise AssetError(f"{self.path}: Graphs/{name}.dwg:onnx: not enough memory to run the graph; "
                             "pose fewer frames at a time (--chunk)") from None
        except Exception as e:  # onnxruntime's own exception types (InvalidArgument, Fail, ...)
            raise AssetError(f"{self.path}: Graphs/{name}.dwg:onnx: onnxruntime failed "
                             f"({' '.join(str(e).split())[:200]}); re-export the avatar") from None
        for i, (o, want) in enumerate(zip(outs, shapes)):
            o = np.asarray(o)
            if o.ndim != len(want) or any(w is not None and w != g for w, g in zip(want, o.shape)) \
                    or o.dtype != np.float32:
                raise AssetError(f"{self.path}: Graphs/{name}.dwg:onnx: output {i} is {o.dtype} {o.shape}, "
                                 f"expected float32 {want}; re-export the avatar")
        return outs

    def pose(self, params: dict, betas=None, body: bool = True) -> PosedGaussians:
        """Pose F frames. ``params``: the SMPL-X arrays of :meth:`Motion.params` ((F, n) float32 each;
        missing ones are zeros, expression is padded or cut to ``num_expression``). ``betas``: shape
        coefficients (B,) for every frame or (F, B) per frame, B <= ``num_shapes``, added to the
        avatar's own shape (zeros, the default, change nothing): the body mesh, the mesh-bound and
        the free Gaussians (through their binding points on the body) and the joints follow it.
        ``body=False``: the posed body mesh is not computed (``body_vertices`` None), and nothing
        else changes; rendering does not need it (100k free + 61k bound Gaussians, one thread:
        ~1 ms a frame less)."""
        F = None
        for n, w in PARAM_SIZES + (("transl", 3),):
            if n in params:
                F = np.asarray(params[n]).shape[0]
                break
        if not F:
            raise ValueError("Avatar.pose: params hold no frames; pass at least global_orient (F, 3)")
        x = {}
        for n, w in PARAM_SIZES + (("transl", 3), ("expression", self.num_expression)):
            a = np.asarray(params.get(n, np.zeros((F, w))), np.float32)
            if n == "expression":
                a = np.concatenate([a.reshape(F, -1), np.zeros((F, w), np.float32)], 1)[:, :w]
            if a.shape != (F, w) or not np.isfinite(a).all():
                raise ValueError(f"Avatar.pose: params[{n!r}] must be finite with shape ({F}, {w}), got {a.shape}")
            x[n] = np.ascontiguousarray(a)
        x["betas"] = self._betas(betas, F)

        N, M = self.asset.num_free, self.asset.num_bound
        means = np.empty((F, N + M, 3), np.float32)
        quats = np.empty((F, N + M, 4), np.float32)
        scales = np.empty((F, N + M, 3), np.float32)
        # Groups of two frames or more: onnxruntime computes a one-frame batch in another order (the
        # numbers of a larger batch to float32 rounding; up to 8e-6 in a quaternion).
        groups = np.array_split(np.arange(F), max(1, min(F // 2, self.frame_workers)))
        pool, sessions = ((None, self.sessions) if len(groups) == 1
                          else (self._workers(), self._one_thread_sessions("skinning", *self._block_graphs)))
        feeds = self.feeds if body else self._feeds_without_body

        def group(frames):
            s = slice(int(frames[0]), int(frames[-1]) + 1)
            return self._pose_frames({k: v[s] for k, v in x.items()}, sessions, means[s], quats[s], scales[s],
                                     feeds, spread=len(groups) == 1)

        t0 = time.perf_counter()
        calls = [functools.partial(group, g) for g in groups]
        parts = at_once(pool, calls)  # one group: on this thread, no pool
        # Wall time, shared out between the stages as the groups' summed stage times are.
        wall = time.perf_counter() - t0
        deform_s, skin_s = sum(p[2] for p in parts), sum(p[3] for p in parts)
        self.timings["deformation"] += wall * deform_s / max(deform_s + skin_s, 1e-12)
        self.timings["skinning"] += wall * skin_s / max(deform_s + skin_s, 1e-12)
        joints, body_vertices = (np.concatenate([p[k] for p in parts]) for k in (0, 1))
        return PosedGaussians(means=means, quats=quats, scales=scales, opacities=self.opacities,
                              colors=self.colors, sh_degree=self.asset.sh_degree, joints=joints,
                              body_vertices=None if self.body_faces is None or not body else body_vertices)

    def _one_thread_sessions(self, *names) -> dict:
        """One-thread sessions of the per-frame graphs ``names``, for posing frame groups (or one
        frame's blocks of Gaussians) at once, one per core.

        Frames are independent, so groups give the numbers of one call; onnxruntime spread one
        call's ~100 small elementwise ops poorly over its threads. 100k free + 61k bound, 8 frames,
        2 cores: 12.4-13.0 ms a frame in one 2-thread call, 7.0-7.9 in two 1-thread calls of 4.
        Each opens on first use, so a load pays nothing for them."""
        missing = [n for n in names if n not in self._group_sessions]
        if missing:
            import onnxruntime as ort

            for name in missing:
                self._group_sessions[name] = _open_session(ort, self.asset.graphs[name].onnx, _one_thread(ort),
                                                           self.path, name)
        return self._group_sessions

    def _workers(self) -> ThreadPoolExecutor:
        """The pool (frame_workers - 1 threads) of the calls ``at_once`` runs beside this thread."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self.frame_workers - 1, thread_name_prefix="dwg-pose")
        return self._pool

    def _returns_zeros(self) -> bool:
        """Whether the nrdeform graph gives zero offsets for every free Gaussian in the rest pose and
        in a random one (a template's identity graph does)."""
        pose = np.random.default_rng(0).normal(0.0, 0.5, (2, 63)).astype(np.float32)
        pose[0] = 0
        N = self.asset.num_free
        outs = self._run("nrdeform", {"deform_features": self.deform_features, "body_pose": pose},
                         ((2, N, 3), (2, N, 3), (2, N, 4)))
        return all(not np.any(o) for o in outs)

    def _pose_frames(self, x: dict, sessions: dict, means, quats, scales, feeds: dict, spread: bool = False):
        """Frames of ``x`` (the graphs' inputs, checked) through ``sessions``' graphs, with the static
        ``feeds``, into means, quats, scales (F, N + M, ...); returns (joints, body vertices,
        deformation seconds, skinning seconds).
        ``spread``: the blocks of free and of mesh-bound Gaussians are shared out between the workers
        (the frames are one group)."""
        F, N = x["body_pose"].shape[0], self.asset.num_free
        t0 = time.perf_counter()
        table, joints, body, transforms = self._run(
            "skinning", dict(feeds, **x), ((F, None, 13), (F, None, 3), (F, None, 3), (F, None, 12)), sessions)
        scales[:, N:] = self._bound_scales
        skin_s = time.perf_counter() - t0
        free, bound = self._free_blocks, self._bound_blocks
        run = functools.partial(self._pose_blocks, x=x, transforms=transforms, table=table, means=means, quats=quats,
                                scales=scales)
        if spread and self.frame_workers > 1 and len(free) + len(bound) > 1:
            one = self._one_thread_sessions(*self._block_graphs)
            # Each worker a like share of each kind (a free block costs about twice a bound one).
            shares = zip(np.array_split(np.arange(len(free)), self.frame_workers),
                         np.array_split(np.arange(len(bound)), self.frame_workers))
            parts = at_once(self._workers(), [functools.partial(run, [free[i] for i in f], [bound[i] for i in b],
                                                                sessions=one) for f, b in shares])
        else:
            parts = [run(free, bound, sessions=sessions)]
        return joints, body, sum(p[0] for p in parts), skin_s + sum(p[1] for p in parts)

    def _pose_blocks(self, free, bound, sessions: dict, x: dict, transforms, table, means, quats,
                     scales) -> tuple[float, float]:
        """Free Gaussians of the blocks ``free``: deformed (into scales), then skinned (into means and
        quats); mesh-bound ones of the blocks ``bound`` placed on their triangles' frames ``table``;
        returns (deformation seconds, skinning seconds)."""
        F, N = transforms.shape[0], self.asset.num_free
        deform_s = skin_s = 0.0
        for b in free:
            t0 = time.perf_counter()
            pos, quat = self._deform(b.lo, b.hi, sessions, x["body_pose"], scales)
            t1 = time.perf_counter()
            n = b.hi - b.lo
            fp, fq = self._run("free_skinning", {
                "skinning_transforms": np.take(transforms, b.joints, axis=1), "transl": x["transl"],
                "betas": x["betas"], "free_positions": pos, "free_rotations": quat, "free_weights": b.weights,
                "free_shapedirs": b.shapedirs}, ((F, n, 3), (F, n, 4)), sessions)
            means[:, b.lo:b.hi], quats[:, b.lo:b.hi] = fp, fq
            deform_s, skin_s = deform_s + t1 - t0, skin_s + time.perf_counter() - t1
        t0 = time.perf_counter()
        for b in bound:
            m = b.hi - b.lo
            bp, bq = self._run("bound_skinning", b.inputs(table, x["transl"]), ((F, m, 3), (F, m, 4)), sessions)
            means[:, N + b.lo:N + b.hi], quats[:, N + b.lo:N + b.hi] = bp, bq
        return deform_s, skin_s + time.perf_counter() - t0

    def _deform(self, lo: int, hi: int, sessions: dict, body_pose, scales) -> tuple[np.ndarray, np.ndarray]:
        """Free Gaussians lo..hi deformed by ``sessions``' nrdeform graph: returns their positions (F, n, 3)
        and rotations (F, n, 4) (offsets added to the canonical ones, rotations normalised) and writes
        their scales into ``scales``. A template's identity graph is not run (``_identity_deform``).

        A trained NRDeform runs over blocks of about _DEFORM_ROWS Gaussian-frames, each through all
        its layers while its activations (4096 x 64 floats) stay in cache; over all 100k at once each
        layer streamed 25 MB through memory (one thread, 100k Gaussians, CPU ms per frame: one frame
        a call 53 -> 34, four 50 -> 34)."""
        F = body_pose.shape[0]
        pos, quat, scale = (a[lo:hi] for a in self._canon_free)
        if self._identity_deform:
            scales[:, lo:hi] = scale
            return np.repeat(pos[None], F, 0), np.repeat(quat[None], F, 0)
        from dwg.runtime._deform_kernels import apply_offsets

        free_pos = np.empty((F, hi - lo, 3), np.float32)
        free_quat = np.empty((F, hi - lo, 4), np.float32)
        block = max(_DEFORM_MIN_BLOCK, _DEFORM_ROWS // F) if self.trained else max(hi - lo, 1)
        for a in range(0, hi - lo, block):
            b = min(hi - lo, a + block)
            dpos, dscale, dquat = self._run("nrdeform", {"deform_features": self.deform_features[lo + a:lo + b],
                                                         "body_pose": body_pose},
                                            ((F, b - a, 3), (F, b - a, 3), (F, b - a, 4)), sessions)
            apply_offsets(pos, quat, scale, dpos, dscale, dquat, a, free_pos, free_quat, scales, lo)
        return free_pos, free_quat

    def _betas(self, betas, F: int) -> np.ndarray:
        """``betas`` as the graph's (F, width) input, zero-padded; ValueError naming the problem."""
        width = self.feeds["part_shapedirs"].shape[0]
        out = np.zeros((F, width), np.float32)
        if betas is None:
            return out
        b = np.asarray(betas, np.float32)
        b = np.broadcast_to(b, (F,) + b.shape) if b.ndim == 1 else b
        if b.ndim != 2 or b.shape[0] != F or not np.isfinite(b).all():
            raise ValueError(f"Avatar.pose: betas must be finite, (B,) or ({F}, B), got shape {np.shape(betas)}")
        if b.shape[1] > self.num_shapes:
            raise ValueError(f"Avatar.pose: {b.shape[1]} betas given, the avatar carries {self.num_shapes} "
                             "shape blend shapes; pass at most that many")
        out[:, :b.shape[1]] = b
        return out

    def render(self, posed: PosedGaussians, frame: int, camera: Camera, background=(1.0, 1.0, 1.0),
               image: np.ndarray | None = None) -> np.ndarray:
        """One frame as (H, W, 3) uint8 RGB; ``image`` (H, W, 3) float in [0, 1] composites behind it."""
        rgba = self.render_rgba(posed, frame, camera, np.zeros(3) if image is not None else background)
        t0 = time.perf_counter()
        rgb8 = to_rgb8(rgba, image)
        self.timings["splat"] += time.perf_counter() - t0
        return rgb8

    def render_rgba(self, posed: PosedGaussians, frame: int, camera: Camera, background=(0.0, 0.0, 0.0)) -> np.ndarray:
        """One frame as the splatter's (H, W, 4) float32 RGBA: on black, RGB is premultiplied by alpha
        (for callers that composite or keep the alpha themselves)."""
        t0 = time.perf_counter()
        rgba = splat(posed.means[frame], posed.quats[frame], posed.scales[frame], posed.opacities, posed.colors,
                     camera.viewmat, camera.K, camera.width, camera.height,
                     background=np.asarray(background, np.float64), sh_degree=posed.sh_degree)
        self.timings["splat"] += time.perf_counter() - t0
        return rgba

    def front_camera(self, size: int, fovy_deg: float = 30.0) -> Camera:
        """A camera on +Z looking at the canonical body's centre, framing its height."""
        lo, hi = self.bounds
        centre = 0.5 * (lo + hi)
        dist = 0.6 * (hi[1] - lo[1]) / np.tan(np.radians(fovy_deg) / 2) + 0.5
        return Camera(look_at(centre + np.array([0.0, 0.0, dist]), centre), intrinsics(fovy_deg, size, size), size, size)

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

import time
from dataclasses import dataclass

import numpy as np

from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.graphs import GRAPH_INPUTS, PARAM_SIZES
from dwg.runtime.rotations import quat_from_rotmat, quat_to_rotmat, triangle_frames
from dwg.runtime.splat import splat
from dwg.usd import AssetError, AvatarAsset, read_avatar


def _dense(idx: np.ndarray, w: np.ndarray, J: int) -> np.ndarray:
    out = np.zeros((idx.shape[0], J), np.float32)
    np.add.at(out, (np.repeat(np.arange(idx.shape[0]), idx.shape[1]), idx.ravel()), w.ravel())
    return out


def static_feeds(asset: AvatarAsset) -> dict:
    """The skinning graph's per-avatar inputs, derived from the asset's arrays (float32 / int64)."""
    J = len(asset.skeleton.joint_names)
    pts, tris = asset.part_triangles()
    weights = np.concatenate([_dense(p.joint_indices, p.joint_weights, J) for p in asset.parts])
    exprdirs = np.concatenate([p.expression_offsets for p in asset.parts], axis=1)
    if exprdirs.shape[0] == 0:  # the graph takes at least one expression; a zero one changes nothing
        exprdirs = np.zeros((1, pts.shape[0], 3), np.float32)
    used, tri_index = np.unique(asset.bound.triangles, return_inverse=True)
    canon = triangle_frames(pts[tris[asset.bound.triangles]].astype(np.float64))
    local = np.swapaxes(canon, -1, -2) @ quat_to_rotmat(asset.bound.orientations.astype(np.float64))
    return {
        "free_weights": _dense(asset.free.joint_indices, asset.free.joint_weights, J),
        "rest_joints": asset.skeleton.rest_joints.astype(np.float32),
        "bind_inverse": np.linalg.inv(asset.skeleton.bind_transforms).astype(np.float32),
        "keypoints": asset.skeleton.keypoints.astype(np.float32),
        "keypoint_weights": _dense(asset.skeleton.keypoint_joint_indices, asset.skeleton.keypoint_joint_weights, J),
        "part_points": pts.astype(np.float32),
        "part_weights": weights,
        "part_exprdirs": np.ascontiguousarray(exprdirs, np.float32),
        "bound_triangles": tris[used].astype(np.int64),
        "bound_triangle_index": tri_index.reshape(-1).astype(np.int64),
        "bound_barycentrics": asset.bound.barycentrics.astype(np.float32),
        "bound_local_rotations": quat_from_rotmat(local).astype(np.float32),
    }


def hand_mean(asset: AvatarAsset):
    """(left (45,), right (45,)) hand mean that "relative" hand poses are added to: zero on the
    free body; None on an SMPL-X avatar, whose hand mean the asset does not carry."""
    return (np.zeros(45), np.zeros(45)) if asset.body_model_is_free else None


def motion_params(asset: AvatarAsset, motion, start: int, stop: int | None, num_expression: int) -> dict:
    """Frames [start, stop) of ``motion`` as the skinning graph's parameters for ``asset``: expression
    cut to ``num_expression``, the root of a converted (e.g. Z-up) motion turned about the asset's
    rest pelvis, relative hands on the asset's hand mean."""
    return motion.params(start, stop, num_expression, rest_pelvis=asset.skeleton.rest_joints[0],
                         hand_mean=hand_mean(asset))


@dataclass
class PosedGaussians:
    """F posed frames of one avatar, free Gaussians first, then mesh-bound ones (G = N + M).

    means (F, G, 3), quats (F, G, 4) wxyz, scales (F, G, 3) linear, opacities (G,), colors (G, C, 3)
    SH (DC first), sh_degree, joints (F, 144, 3) in SMPL-X output order.
    """

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    sh_degree: int
    joints: np.ndarray

    @property
    def num_frames(self) -> int:
        return int(self.means.shape[0])


class Avatar:
    """An avatar ready to pose and render. ``timings`` accumulates seconds per stage."""

    def __init__(self, asset: AvatarAsset, path: str = "<avatar>", threads: int | None = None):
        import onnxruntime as ort

        self.asset = asset
        self.path = path
        opts = ort.SessionOptions()
        if threads:
            opts.intra_op_num_threads = int(threads)
        opts.log_severity_level = 3
        self.sessions = {}
        for name in GRAPH_INPUTS:
            if name not in asset.graphs:  # the optional field graph of trained avatars
                continue
            try:
                self.sessions[name] = ort.InferenceSession(bytes(asset.graphs[name]), opts,
                                                           providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise AssetError(f"{path}: dwg:graphs:{name}: onnxruntime cannot load the graph "
                                 f"({str(e).splitlines()[0][:160]}); re-export the avatar") from None
        for name, sess in self.sessions.items():
            got = tuple(i.name for i in sess.get_inputs())
            if got != GRAPH_INPUTS[name]:
                raise AssetError(f"{path}: dwg:graphs:{name}: inputs {got} differ from this player's "
                                 f"{GRAPH_INPUTS[name]}; re-export the avatar with this dwg")
        self.feeds = static_feeds(asset)
        self.num_expression = int(self.feeds["part_exprdirs"].shape[0])
        self.opacities = np.concatenate([asset.free.opacities, asset.bound.opacities]).astype(np.float32)
        self.colors = np.concatenate([asset.free.sh, asset.bound.sh]).astype(np.float32)
        self._canon_free = (asset.free.positions.astype(np.float32), asset.free.orientations.astype(np.float32),
                            asset.free.scales.astype(np.float32))
        self._bound_scales = asset.bound.scales.astype(np.float32)
        self.deform_features = self._deform_features()
        # Canonical box of the free Gaussians (lo, hi) (3,) each: the cameras frame it every frame.
        self.bounds = (asset.free.positions.min(0), asset.free.positions.max(0))
        self.timings = {"deformation": 0.0, "skinning": 0.0, "splat": 0.0}

    def _deform_features(self) -> np.ndarray:
        """NRDeform's per-Gaussian static input, once per avatar: the field graph's features at the
        canonical free positions (trained avatars), else the positions themselves (identity deform)."""
        pos = self._canon_free[0]
        if "field" not in self.sessions:
            return pos
        return self.sessions["field"].run(["deform_features"], {"positions": pos})[0]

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

    def pose(self, params: dict) -> PosedGaussians:
        """Pose F frames. ``params``: the SMPL-X arrays of :meth:`Motion.params` ((F, n) float32 each;
        missing ones are zeros, expression is padded or cut to ``num_expression``)."""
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

        t0 = time.perf_counter()
        pos, quat, scale = self._canon_free
        dpos, dscale, dquat = self.sessions["nrdeform"].run(None, {"deform_features": self.deform_features,
                                                                   "body_pose": x["body_pose"]})
        free_pos = pos[None] + dpos
        q = quat[None] + dquat
        free_quat = q / np.linalg.norm(q, axis=-1, keepdims=True)
        free_scale = np.maximum(scale[None] + dscale, 0.0)
        t1 = time.perf_counter()
        feeds = dict(self.feeds, **x, free_positions=np.ascontiguousarray(free_pos, np.float32),
                     free_rotations=np.ascontiguousarray(free_quat, np.float32))
        fp, fq, bp, bq, joints = self.sessions["skinning"].run(None, feeds)
        t2 = time.perf_counter()
        self.timings["deformation"] += t1 - t0
        self.timings["skinning"] += t2 - t1
        bscale = np.broadcast_to(self._bound_scales, (F,) + self._bound_scales.shape)
        return PosedGaussians(means=np.concatenate([fp, bp], 1), quats=np.concatenate([fq, bq], 1),
                              scales=np.concatenate([free_scale, bscale], 1), opacities=self.opacities,
                              colors=self.colors, sh_degree=self.asset.sh_degree, joints=joints)

    def render(self, posed: PosedGaussians, frame: int, camera: Camera, background=(1.0, 1.0, 1.0),
               image: np.ndarray | None = None) -> np.ndarray:
        """One frame as (H, W, 3) uint8 RGB; ``image`` (H, W, 3) float in [0, 1] composites behind it."""
        t0 = time.perf_counter()
        rgba = splat(posed.means[frame], posed.quats[frame], posed.scales[frame], posed.opacities, posed.colors,
                     camera.viewmat, camera.K, camera.width, camera.height,
                     background=np.zeros(3) if image is not None else np.asarray(background, np.float64),
                     sh_degree=posed.sh_degree)
        rgb = rgba[..., :3]
        if image is not None:
            rgb = rgb + (1.0 - rgba[..., 3:4]) * image
        self.timings["splat"] += time.perf_counter() - t0
        return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def front_camera(self, size: int, fovy_deg: float = 30.0) -> Camera:
        """A camera on +Z looking at the canonical body's centre, framing its height."""
        lo, hi = self.bounds
        centre = 0.5 * (lo + hi)
        dist = 0.6 * (hi[1] - lo[1]) / np.tan(np.radians(fovy_deg) / 2) + 0.5
        return Camera(look_at(centre + np.array([0.0, 0.0, dist]), centre), intrinsics(fovy_deg, size, size), size, size)

"""A loaded avatar on the CPU: read the .usdz, run its ONNX graphs, render with ``dwg.runtime.splat``.

    from dwg.runtime import Avatar, load_motion
    avatar = Avatar.load("avatar.usdz")
    motion = load_motion("walk.npz")
    posed = avatar.pose(motion.params(0, 8, avatar.num_expression, rest_pelvis=avatar.asset.rest_joints[0]))
    rgb = avatar.render(posed, 0, avatar.front_camera(512))   # (512, 512, 3) uint8

The graphs' interface (names below) is the one ``dwg.export.skinning`` exports; the static inputs
are built here from the asset's arrays (one home: the USD stage), once, at load time.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.motion import PARAM_SIZES
from dwg.runtime.splatting import quat_to_rotmat, splat
from dwg.usd import AssetError, AvatarAsset, read_avatar

PARAM_INPUTS = tuple(n for n, _ in PARAM_SIZES) + ("expression", "transl")
STATIC_INPUTS = ("free_weights", "rest_joints", "bind_inverse", "keypoints", "keypoint_weights", "part_points",
                 "part_weights", "part_exprdirs", "bound_triangles", "bound_triangle_index", "bound_barycentrics",
                 "bound_local_rotations")
SKINNING_INPUTS = PARAM_INPUTS + ("free_positions", "free_rotations") + STATIC_INPUTS
SKINNING_OUTPUTS = ("posed_free_positions", "posed_free_rotations", "posed_bound_positions",
                    "posed_bound_rotations", "joints")
NRDEFORM_INPUTS = ("positions", "body_pose")
NRDEFORM_OUTPUTS = ("position_offsets", "scale_offsets", "rotation_offsets")


def quat_from_rotmat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> unit wxyz quaternions (the numpy twin of the graph's construction)."""
    m = np.asarray(m, np.float64)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    t = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    cands = np.stack([
        np.stack([t[..., 0], m21 - m12, m02 - m20, m10 - m01], -1),
        np.stack([m21 - m12, t[..., 1], m10 + m01, m02 + m20], -1),
        np.stack([m02 - m20, m10 + m01, t[..., 2], m21 + m12], -1),
        np.stack([m10 - m01, m02 + m20, m21 + m12, t[..., 3]], -1)], -2)
    q = np.take_along_axis(cands, np.argmax(t, -1)[..., None, None], -2)[..., 0, :]
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def triangle_frames(corners: np.ndarray) -> np.ndarray:
    """(..., 3 corners, 3) -> (..., 3, 3) frames, columns e1 (along v0->v1), e2, normal."""
    a, b = corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :]
    e1 = a / np.maximum(np.sqrt((a * a).sum(-1, keepdims=True)), 1e-20)
    n = np.cross(a, b)
    n = n / np.maximum(np.sqrt((n * n).sum(-1, keepdims=True)), 1e-20)
    return np.stack([e1, np.cross(n, e1), n], -1)


def _dense(idx: np.ndarray, w: np.ndarray, J: int) -> np.ndarray:
    out = np.zeros((idx.shape[0], J), np.float32)
    np.add.at(out, (np.repeat(np.arange(idx.shape[0]), idx.shape[1]), idx.ravel()), w.ravel())
    return out


def static_feeds(asset: AvatarAsset) -> dict:
    """The skinning graph's per-avatar inputs, derived from the asset's arrays (float32 / int64)."""
    J = len(asset.joint_names)
    pts, tris = asset.part_triangles()
    weights = np.concatenate([_dense(p.joint_indices, p.joint_weights, J) for p in asset.parts])
    exprdirs = np.concatenate([p.expression_offsets for p in asset.parts], axis=1)
    if exprdirs.shape[0] == 0:  # the graph takes at least one expression; a zero one changes nothing
        exprdirs = np.zeros((1, pts.shape[0], 3), np.float32)
    used, tri_index = np.unique(asset.bound_triangles, return_inverse=True)
    canon = triangle_frames(pts[tris[asset.bound_triangles]].astype(np.float64))
    local = np.swapaxes(canon, -1, -2) @ quat_to_rotmat(asset.bound_orientations.astype(np.float64))
    return {
        "free_weights": _dense(asset.free_joint_indices, asset.free_joint_weights, J),
        "rest_joints": asset.rest_joints.astype(np.float32),
        "bind_inverse": np.linalg.inv(asset.bind_transforms).astype(np.float32),
        "keypoints": asset.keypoints.astype(np.float32),
        "keypoint_weights": _dense(asset.keypoint_joint_indices, asset.keypoint_joint_weights, J),
        "part_points": pts.astype(np.float32),
        "part_weights": weights,
        "part_exprdirs": np.ascontiguousarray(exprdirs, np.float32),
        "bound_triangles": tris[used].astype(np.int64),
        "bound_triangle_index": tri_index.reshape(-1).astype(np.int64),
        "bound_barycentrics": asset.bound_barycentrics.astype(np.float32),
        "bound_local_rotations": quat_from_rotmat(local).astype(np.float32),
    }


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
        for name in ("skinning", "nrdeform"):
            try:
                self.sessions[name] = ort.InferenceSession(bytes(asset.graphs[name]), opts,
                                                           providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise AssetError(f"{path}: dwg:graphs:{name}: onnxruntime cannot load the graph "
                                 f"({str(e).splitlines()[0][:160]}); re-export the avatar") from None
        want = {"skinning": SKINNING_INPUTS, "nrdeform": NRDEFORM_INPUTS}
        for name, sess in self.sessions.items():
            got = tuple(i.name for i in sess.get_inputs())
            if got != want[name]:
                raise AssetError(f"{path}: dwg:graphs:{name}: inputs {got} differ from this player's "
                                 f"{want[name]}; re-export the avatar with this dwg")
        self.feeds = static_feeds(asset)
        self.num_expression = int(self.feeds["part_exprdirs"].shape[0])
        self.opacities = np.concatenate([asset.free_opacities, asset.bound_opacities]).astype(np.float32)
        self.colors = np.concatenate([asset.free_sh, asset.bound_sh]).astype(np.float32)
        self._canon_free = (asset.free_positions.astype(np.float32), asset.free_orientations.astype(np.float32),
                            asset.free_scales.astype(np.float32))
        self._bound_scales = asset.bound_scales.astype(np.float32)
        # Canonical box of the free Gaussians (lo, hi) (3,) each: the cameras frame it every frame.
        self.bounds = (asset.free_positions.min(0), asset.free_positions.max(0))
        self.timings = {"deformation": 0.0, "skinning": 0.0, "splat": 0.0}

    @classmethod
    def load(cls, path, threads: int | None = None) -> "Avatar":
        """Read and validate the package at ``path`` and open its graphs from the packed bytes."""
        return cls(read_avatar(path), str(path), threads)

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
        dpos, dscale, dquat = self.sessions["nrdeform"].run(None, {"positions": pos, "body_pose": x["body_pose"]})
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

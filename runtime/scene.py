"""Avatars in a 3DGS scene: several avatars, each with its own motion and placement, rendered with
the scene's Gaussians in one depth-sorted splat (so they occlude the scene, each other, and are
occluded by scene Gaussians in front of them), the scene's SH colours evaluated per view.

    from dwg.runtime.ply import read_ply
    from dwg.runtime.scene import Placement, Scene, scene_cameras
    scene = Scene(read_ply("garden.ply").transformed(UP_ROTATIONS["-y"], scale=0.3))
    scene.add(Avatar.load("a.usdz"), resample(load_motion("walk.npz"), 30), Placement((0, 0, 1), yaw_deg=90))
    scene.add(Avatar.load("b.usdz"), resample(load_motion("dance.pkl"), 30), Placement((1, 0, 0)))
    scene.ground()                                     # feet on the floor under each avatar
    stats = scene.play(scene_cameras(scene, "orbit", 512), sinks=[Mp4Writer("out.mp4", 512, 512, 30)])

This is how the DreamWaltz-G authors compose scenes (one rasterisation of the concatenated arrays);
they place avatars by scale and translation only and use the scene's DC colour; here a placement
also turns the avatar about the vertical (yaw), the scene's SH is evaluated per view (the avatar's
coefficients are padded with zeros to the scene's degree) and :meth:`Scene.ground` stands the
avatars on the floor.

A placement maps the avatar's world (where its motion puts it) to the scene: x -> scale R_y(yaw) x
+ translation. Clips of different lengths play together; a shorter one holds its last frame. The
``cameras`` argument is as in :mod:`dwg.runtime.player`, except that a callable gets the placed
joints of every avatar, (A, 144, 3).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Iterable, Iterator

import numpy as np

from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.gaussians import GaussianCloud, pad_sh, quat_multiply, rotate_sh
from dwg.runtime.player import _END, WHITE, _background_source, _camera_source, _image, to_sinks
from dwg.runtime.rotations import quat_from_rotmat
from dwg.runtime.splat import splat, to_rgb8
from dwg.usd.errors import DwgError

STAGES = ("pose", "merge", "splat")


class SceneError(DwgError):
    """A scene cannot be composed as asked (the message names the avatar or option and the fix)."""


@dataclass
class Placement:
    """translation (3,) metres in the scene, yaw_deg about +Y, scale (uniform, > 0)."""

    translation: tuple = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0
    scale: float = 1.0

    @property
    def rotation(self) -> np.ndarray:
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) points of the avatar's world -> the scene (float32)."""
        R = (float(self.scale) * self.rotation).astype(np.float32)
        return (points @ R.T + np.asarray(self.translation, np.float32)).astype(np.float32)


@dataclass
class _Member:
    avatar: object
    params: dict
    num_frames: int
    placement: Placement
    offset: int = 0
    quat: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0], np.float32))


class Scene:
    """Scene Gaussians (a :class:`GaussianCloud`, or None for avatars alone) plus posed avatars -> frames.

    ``timings`` accumulates seconds per stage: "pose" (the avatars' graphs), "merge" (placing the
    posed Gaussians into the merged arrays), "splat"."""

    def __init__(self, cloud: GaussianCloud | None = None):
        self.cloud = cloud
        self.members: list[_Member] = []
        self.timings = {k: 0.0 for k in STAGES}
        self._merged = None

    def add(self, avatar, motion, placement: Placement | None = None) -> int:
        """Add ``avatar`` playing ``motion`` (already at the output frame rate); returns its index."""
        placement = placement or Placement()
        if not float(placement.scale) > 0 or not np.isfinite(placement.scale):
            raise SceneError(f"avatar {len(self.members)}: placement scale {placement.scale!r} must be positive")
        t = np.asarray(placement.translation, np.float64)
        if t.shape != (3,) or not np.isfinite(t).all() or not np.isfinite(placement.yaw_deg):
            raise SceneError(f"avatar {len(self.members)}: placement {placement!r} needs a finite x, y, z and yaw")
        params = avatar.motion_params(motion, 0, None)
        self.members.append(_Member(avatar, params, int(motion.num_frames), placement))
        self._merged = None
        return len(self.members) - 1

    @property
    def num_frames(self) -> int:
        """The longest clip's frame count."""
        return max((m.num_frames for m in self.members), default=0)

    # ------------------------------------------------------------------ posing and merging

    def pose(self, index: int, frames: np.ndarray):
        """Avatar ``index`` posed at ``frames`` (indices; a short clip holds its last frame), in its own world."""
        m = self.members[index]
        idx = np.minimum(np.asarray(frames), m.num_frames - 1)
        t = time.perf_counter()
        posed = m.avatar.pose({k: v[idx] for k, v in m.params.items()}, body=False)  # the scene reads no body mesh
        self.timings["pose"] += time.perf_counter() - t
        return posed

    def _build(self):
        """The merged arrays: the scene first, then each avatar's slot; colours and opacities fixed."""
        if not self.members and self.cloud is None:
            raise SceneError("scene: nothing to render; add an avatar or give scene Gaussians")
        degree = max([self.cloud.sh_degree if self.cloud is not None else 0]
                     + [int(m.avatar.asset.sh_degree) for m in self.members])
        parts = [] if self.cloud is None else [self.cloud]
        offset = len(self.cloud) if self.cloud is not None else 0
        sh, opac = [], []
        if self.cloud is not None:
            sh.append(pad_sh(self.cloud.sh, degree))
            opac.append(self.cloud.opacities)
        for m in self.members:
            m.offset = offset
            offset += m.avatar.num_gaussians
            R = m.placement.rotation
            m.quat = quat_from_rotmat(R).astype(np.float32)
            sh.append(pad_sh(rotate_sh(m.avatar.colors, R), degree))
            opac.append(m.avatar.opacities)
        n = offset
        means = np.zeros((n, 3), np.float32)
        quats = np.zeros((n, 4), np.float32)
        quats[:, 0] = 1
        scales = np.zeros((n, 3), np.float32)
        if parts:
            c = parts[0]
            k = len(c)
            means[:k], quats[:k], scales[:k] = c.means, c.quats, c.scales
        self._merged = dict(means=means, quats=quats, scales=scales, opacities=np.concatenate(opac).astype(np.float32),
                            colors=np.ascontiguousarray(np.concatenate(sh), np.float32), sh_degree=degree)
        return self._merged

    def merged(self):
        """The merged arrays (means, quats, scales, opacities, colors, sh_degree) as a dict."""
        return self._merged if self._merged is not None else self._build()

    def place(self, index: int, posed, f: int):
        """Write frame ``f`` of avatar ``index``'s posed Gaussians into the merged arrays; return its placed joints."""
        t = time.perf_counter()
        g = self.merged()
        m = self.members[index]
        p = m.placement
        s = slice(m.offset, m.offset + m.avatar.num_gaussians)
        g["means"][s] = p.apply(posed.means[f])
        g["quats"][s] = quat_multiply(m.quat, posed.quats[f])
        g["scales"][s] = posed.scales[f] * np.float32(p.scale)
        joints = p.apply(posed.joints[f])
        self.timings["merge"] += time.perf_counter() - t
        return joints

    def render(self, camera: Camera, background=WHITE, image=None) -> np.ndarray:
        """The merged arrays as they stand, one splat, as (H, W, 3) uint8."""
        g = self.merged()
        t = time.perf_counter()
        rgba = splat(g["means"], g["quats"], g["scales"], g["opacities"], g["colors"], camera.viewmat, camera.K,
                     camera.width, camera.height,
                     background=np.zeros(3) if image is not None else np.asarray(background, np.float64),
                     sh_degree=g["sh_degree"])
        rgb8 = to_rgb8(rgba, image)
        self.timings["splat"] += time.perf_counter() - t
        return rgb8

    # ------------------------------------------------------------------ frames

    def render_frames(self, cameras, backgrounds=WHITE, *, chunk: int = 8, max_frames: int | None = None,
                      num_frames: int | None = None) -> Iterator[np.ndarray]:
        """Yield the frames (H, W, 3) uint8 (arguments as :func:`dwg.runtime.player.render_frames`);
        ``num_frames``: how many (default the longest clip; a camera path's length, say)."""
        n = num_frames or (self.num_frames if self.members else 1)
        if max_frames is not None:
            if int(max_frames) != max_frames or max_frames < 1:
                raise ValueError(f"max_frames: {max_frames!r} must be a positive whole number of frames (or None)")
            n = min(n, int(max_frames))
        if int(chunk) != chunk or chunk < 1:
            raise ValueError(f"chunk: {chunk!r} must be a positive whole number of frames")
        camera_at = _camera_source(cameras, n)
        colour, images = _background_source(backgrounds, n)
        self.merged()
        return self._frames(n, int(chunk), camera_at, colour, images)

    def _frames(self, n, chunk, camera_at, colour, images):
        for start in range(0, n, chunk):
            frames = np.arange(start, min(n, start + chunk))
            posed = [self.pose(i, frames) for i in range(len(self.members))]
            for f in range(len(frames)):
                joints = np.stack([self.place(i, p, f) for i, p in enumerate(posed)]) if posed else np.zeros((0, 144, 3))
                cam = camera_at(start + f, joints)
                img = None if images is None else _image(next(images, _END), start + f, n, cam)
                yield self.render(cam, colour, img)

    def play(self, cameras, backgrounds=WHITE, sinks: Iterable = (), *, chunk: int = 8,
             max_frames: int | None = None, num_frames: int | None = None, on_frame=None) -> dict:
        """Frames into every sink (as :func:`dwg.runtime.player.play`); returns seconds per stage
        ("pose", "merge", "splat", "encode") and "frames"."""
        before = dict(self.timings)
        encode, frames = to_sinks(lambda: self.render_frames(cameras, backgrounds, chunk=chunk, max_frames=max_frames,
                                                             num_frames=num_frames), sinks, on_frame)
        stats = {k: self.timings[k] - before[k] for k in STAGES}
        stats.update(encode=encode, frames=frames)
        return stats

    # ------------------------------------------------------------------ the floor

    def ground(self, radius: float = 0.5, indices=None) -> list[float]:
        """Stand each avatar (all, or ``indices``) on the scene's floor below it: its lowest point at
        the first frame (0.5th percentile of its Gaussians' heights) goes to :func:`floor_height`
        under its pelvis (the lowest dense layer of the scene in that column, however high the
        placement put the avatar). Returns the vertical shift applied to each."""
        if self.cloud is None:
            raise SceneError("--ground auto: there is no scene to stand on; pass --scene")
        shifts = []
        for i in (range(len(self.members)) if indices is None else indices):
            m = self.members[i]
            posed = self.pose(i, np.arange(1))
            pts = m.placement.apply(posed.means[0])
            pelvis = m.placement.apply(posed.joints[0, 0])
            low = float(np.percentile(pts[:, 1], 0.5))
            floor = floor_height(self.cloud, pelvis[0], pelvis[2], radius * float(m.placement.scale),
                                 who=f"avatar {i}")
            t = np.asarray(m.placement.translation, np.float64).copy()
            t[1] += floor - low
            m.placement = Placement(tuple(t), m.placement.yaw_deg, m.placement.scale)
            shifts.append(floor - low)
        return shifts

    # ------------------------------------------------------------------ framing

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) of the placed avatars' Gaussians at the first frame (the scene's box when there are none)."""
        if not self.members:
            return self.cloud.means.min(0).astype(np.float64), self.cloud.means.max(0).astype(np.float64)
        pts = [self.members[i].placement.apply(self.pose(i, np.arange(1)).means[0]) for i in range(len(self.members))]
        pts = np.concatenate(pts)
        return np.percentile(pts, 0.5, axis=0), np.percentile(pts, 99.5, axis=0)


def floor_height(cloud: GaussianCloud, x: float, z: float, radius: float = 0.5, below: float | None = None,
                 who: str = "avatar", bin_size: float = 0.02) -> float:
    """The height of the scene's floor at (x, z): the lowest dense layer of the (reasonably opaque)
    scene Gaussians within ``radius`` in the ground plane and below ``below`` (e.g. the pelvis).

    Heights are binned (``bin_size`` metres); the floor is the lowest bin holding at least a third
    of the fullest bin's count, refined to the median height within one bin of it. Stray floaters
    under the floor are too sparse to count, and a ceiling or a table top above is not the lowest.
    """
    m = cloud.means
    sel = ((m[:, 0] - x) ** 2 + (m[:, 2] - z) ** 2 <= radius * radius) & (cloud.opacities > 0.1)
    if below is not None:
        sel &= m[:, 1] < below
    h = m[sel, 1].astype(np.float64)
    if h.size < 10:
        raise SceneError(f"--ground auto: {who}: only {h.size} scene Gaussians within {radius:.2f} m "
                         f"of x={x:.2f}, z={z:.2f}; place it over the floor with --place (check --scene-up)")
    edges = np.arange(h.min(), h.max() + 2 * bin_size, bin_size)
    counts, edges = np.histogram(h, bins=edges)
    dense = np.flatnonzero(counts >= max(3, counts.max() / 3.0))
    lo = edges[dense[0]]
    layer = h[(h >= lo - bin_size) & (h < lo + 2 * bin_size)]
    return float(np.median(layer))


def scene_cameras(scene: Scene, kind: str, size: int, num_frames: int | None = None, fovy_deg: float = 40.0):
    """front | orbit | follow cameras framing the scene's avatars (the ``cameras`` argument of
    :meth:`Scene.render_frames`). front: a fixed camera on +Z of the avatars' first-frame box, a
    little above it; orbit: one turn about the vertical through the box centre over ``num_frames``;
    follow: the front camera moved with the mean of the avatars' pelvises."""
    lo, hi = scene.bounds()
    centre = 0.5 * (lo + hi)
    ext = hi - lo
    dist = 0.6 * max(ext[0], ext[1]) / np.tan(0.5 * np.radians(fovy_deg)) + 0.5 * ext[2]
    lift = np.array([0.0, 0.15 * dist, 0.0])
    K = intrinsics(fovy_deg, size, size)
    if kind == "front":
        eye = centre + lift + np.array([0.0, 0.0, dist])
        cam = Camera(look_at(eye, centre), K, size, size)
        return lambda frame, joints: cam
    if kind == "orbit":
        n = max(1, num_frames or scene.num_frames)

        def orbit(frame, joints):
            a = 2 * np.pi * frame / n
            return Camera(look_at(centre + lift + dist * np.array([np.sin(a), 0.0, np.cos(a)]), centre), K, size, size)
        return orbit
    if kind == "follow":
        start = None

        def follow(frame, joints):
            nonlocal start
            p = joints[:, 0].astype(np.float64).mean(0) if len(joints) else centre
            start = p if start is None else start
            tgt = centre + np.array([p[0] - start[0], 0.0, p[2] - start[2]])
            return Camera(look_at(tgt + lift + np.array([0.0, 0.0, dist]), tgt), K, size, size)
        return follow
    raise SceneError(f"--camera: {kind!r} is not a scene camera; use front, orbit, follow, face or a camera_path.json")

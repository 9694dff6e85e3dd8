"""Pinhole cameras shared by the trainer and the player (numpy only).

Conventions (the same ones the Gaussian rasterisers take):

- World: y up, metres, the body faces +Z, the body's left is +X.
- ``viewmat`` (4, 4) maps world to camera with OpenCV axes: x right, y down, z forward.
- ``K`` (3, 3) pinhole intrinsics; pixel (row i, column j) has its centre at
  (u, v) = (j + 0.5, i + 0.5), so with cx = W / 2 the principal point sits on the
  corner between the four central pixels (the Inria 3DGS rasteriser's pixel grid).
- Spherical placement (the DreamWaltz-G authors' camera sampling): polar elevation ``th`` (0 = straight overhead,
  90 = horizontal, 180 = from below) and azimuth ``ph`` (0 = on +Z, looking at the
  body's front; 90 = on +X, looking at the body's left side), camera at
  (r sin th sin ph, r cos th, r sin th cos ph) + target.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwg.usd.errors import DwgError


class CameraError(DwgError):
    """A camera argument is malformed (the message names the field and the fix)."""


@dataclass
class Camera:
    """A pinhole camera.

    viewmat: (4, 4) float64 world -> camera (OpenCV axes).
    K: (3, 3) float64 intrinsics.
    width, height: image size in pixels.
    """

    viewmat: np.ndarray
    K: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        self.viewmat = np.asarray(self.viewmat, dtype=np.float64)
        self.K = np.asarray(self.K, dtype=np.float64)
        if self.viewmat.shape != (4, 4):
            raise CameraError(f"Camera.viewmat: expected shape (4, 4), got {self.viewmat.shape}")
        if self.K.shape != (3, 3):
            raise CameraError(f"Camera.K: expected shape (3, 3), got {self.K.shape}")
        self.width, self.height = int(self.width), int(self.height)
        if self.width <= 0 or self.height <= 0:
            raise CameraError(f"Camera.width/height: must be positive, got {self.width}x{self.height}")

    @property
    def R(self) -> np.ndarray:
        """(3, 3) world -> camera rotation."""
        return self.viewmat[:3, :3]

    @property
    def t(self) -> np.ndarray:
        """(3,) world -> camera translation."""
        return self.viewmat[:3, 3]

    @property
    def centre(self) -> np.ndarray:
        """(3,) camera centre in world coordinates: -R^T t."""
        return -self.R.T @ self.t

    @property
    def fovy_deg(self) -> float:
        """Vertical field of view in degrees."""
        return float(np.degrees(2.0 * np.arctan(0.5 * self.height / self.K[1, 1])))

    def world_to_camera(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N, 3) camera-space points."""
        points = np.asarray(points, dtype=np.float64)
        return points @ self.R.T + self.t

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels.

        points: (N, 3) world coordinates.
        Returns uv (N, 2) with u = fx x / z + cx (column axis) and v = fy y / z + cy
        (row axis), pixel centres at (j + 0.5, i + 0.5); and depth (N,) = camera z.
        Points with depth <= 0 are behind the camera: their uv is meaningless (inf/NaN
        is avoided, callers must test depth).
        """
        pc = self.world_to_camera(points)
        depth = pc[:, 2]
        # Guard the division only; callers mask by depth.
        z = np.where(np.abs(depth) > 1e-12, depth, 1e-12)
        x = pc[:, :2] / z[:, None]
        uv = x @ self.K[:2, :2].T + self.K[:2, 2]
        return uv, depth

    def rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through every pixel centre.

        Returns origins (H, W, 3) (all the camera centre) and unit directions (H, W, 3),
        so a ray parameter t is a distance in metres.
        """
        j, i = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pix = np.stack([j, i, np.ones_like(j)], axis=-1)  # (H, W, 3) homogeneous pixels
        d_cam = pix @ np.linalg.inv(self.K).T
        d_world = d_cam @ self.R  # R^T d for row vectors
        d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
        origins = np.broadcast_to(self.centre, d_world.shape).copy()
        return origins, d_world


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World -> camera (4, 4) for a camera at ``eye`` looking at ``target`` (OpenCV axes).

    The camera's y (down) axis is as close to -up as the view direction allows. When the
    view direction is parallel to ``up`` (straight over- or underhead) the axis a front
    camera pitched by 90 degrees would have (-Z looking down, +Z looking up) stands in for up.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    forward = target - eye
    norm = np.linalg.norm(forward)
    if norm < 1e-12:
        raise CameraError("look_at: eye and target coincide; move the eye away from the target")
    forward /= norm
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:
        right = np.cross(forward, np.array([0.0, 0.0, 1.0]) * np.sign(forward @ up))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    viewmat = np.eye(4)
    viewmat[:3, :3] = np.stack([right, down, forward])
    viewmat[:3, 3] = -viewmat[:3, :3] @ eye
    return viewmat


def intrinsics(fovy_deg: float, width: int, height: int) -> np.ndarray:
    """(3, 3) K with square pixels, vertical field of view ``fovy_deg``, cx = W/2, cy = H/2."""
    if not 0.0 < fovy_deg < 180.0:
        raise CameraError(f"intrinsics: fovy_deg must lie in (0, 180), got {fovy_deg}")
    f = 0.5 * height / np.tan(0.5 * np.radians(fovy_deg))
    return np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])


def spherical_position(radius: float, azimuth_deg: float, elevation_deg: float, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(3,) camera position (r sin th sin ph, r cos th, r sin th cos ph) + target (module docstring)."""
    th, ph = np.radians(elevation_deg), np.radians(azimuth_deg)
    offset = radius * np.array([np.sin(th) * np.sin(ph), np.cos(th), np.sin(th) * np.cos(ph)])
    return offset + np.asarray(target, dtype=np.float64)


def spherical_camera(radius: float, azimuth_deg: float, elevation_deg: float, fovy_deg: float,
                     target=(0.0, 0.0, 0.0), width: int = 512, height: int = 512) -> Camera:
    """A camera on the sphere around ``target`` looking at it (conventions in the module docstring)."""
    eye = spherical_position(radius, azimuth_deg, elevation_deg, target)
    return Camera(look_at(eye, target), intrinsics(fovy_deg, width, height), width, height)


def orbit_cameras(n: int = 60, radius: float = 2.4, elevation_deg: float = 80.0, fovy_deg: float = 55.0,
                  target=(0.0, 0.0, 0.0), width: int = 512, height: int = 512) -> list[Camera]:
    """``n`` cameras evenly spaced in azimuth from 0 (front), the authors' evaluation orbit
    (radius 2.4 m, elevation 80, fov 55, 60 frames)."""
    return [spherical_camera(radius, 360.0 * k / n, elevation_deg, fovy_deg, target, width, height)
            for k in range(n)]

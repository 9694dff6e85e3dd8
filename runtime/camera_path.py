"""Camera paths in nerfstudio's ``camera_path.json`` format (what its viewer's render panel writes and
``ns-render camera-path`` reads; nerfstudio/scripts/render.py ``get_path_from_json``):

    {"render_height": H, "render_width": W, "fps": 30, "seconds": 4,
     "camera_path": [{"camera_to_world": [16 numbers, row-major 4x4], "fov": 50, "aspect": 1.33}, ...]}

``camera_to_world`` has OpenGL camera axes (x right, y up, looking down -z); ``fov`` is the vertical
field of view in degrees, focal = (H / 2) / tan(fov / 2), principal point at the image centre.
The path is in the scene file's own frame: :func:`read_camera_path` moves it with the same
rotation and scale that bring the scene to dwg's world (metres, Y up), and returns OpenCV
world-to-camera cameras, the splatter's convention.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from dwg.runtime.cameras import Camera
from dwg.usd.errors import DwgError

MAX_BYTES = 64 << 20
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips y and z: OpenGL camera axes -> OpenCV


class CameraPathError(DwgError):
    """A camera path file is malformed (the message names the file, the field and the fix)."""


@dataclass
class CameraPath:
    """cameras: one per frame; fps: the path's frame rate; seconds: its duration as the file says."""

    cameras: list
    fps: float
    seconds: float


def camera_from_c2w_gl(c2w, fovy_deg: float, width: int, height: int, rotation=None, scale: float = 1.0) -> Camera:
    """A Camera from an OpenGL camera-to-world (4, 4) in a frame that x -> scale * rotation @ x maps to ours."""
    R = np.eye(3) if rotation is None else np.asarray(rotation, np.float64)
    c2w = np.asarray(c2w, np.float64) @ GL_TO_CV
    world = np.eye(4)
    world[:3, :3] = R @ c2w[:3, :3]
    world[:3, 3] = float(scale) * (R @ c2w[:3, 3])
    f = 0.5 * height / np.tan(0.5 * np.radians(fovy_deg))
    K = np.array([[f, 0.0, 0.5 * width], [0.0, f, 0.5 * height], [0.0, 0.0, 1.0]])
    return Camera(np.linalg.inv(world), K, width, height)


def _number(path, d, key, positive=True):
    v = d.get(key) if isinstance(d, dict) else None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or (positive and v <= 0):
        raise CameraPathError.at(path, key, f"{v!r} is not a positive number", "write the file with nerfstudio's "
                                 "render panel (or give render_width, render_height, fps and a fov per camera)")
    return float(v)


def read_camera_path(path, rotation=None, scale: float = 1.0) -> CameraPath:
    """Read a nerfstudio camera_path.json; ``rotation`` (3, 3) and ``scale``: the scene's transform."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise CameraPathError.at(path, "file", "does not exist", "pass a nerfstudio camera_path.json")
    if os.path.getsize(path) > MAX_BYTES:
        raise CameraPathError.at(path, "file", f"is over {MAX_BYTES >> 20} MiB", "pass a camera_path.json")
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:
        raise CameraPathError.at(path, "file", f"is not JSON ({str(e)[:80]})", "pass a camera_path.json") from None
    if not isinstance(d, dict):
        raise CameraPathError.at(path, "file", "holds no JSON object", "pass a nerfstudio camera_path.json")
    if d.get("camera_type", "perspective") != "perspective":
        raise CameraPathError.at(path, "camera_type", f"{d.get('camera_type')!r} is not played",
                                 "render a perspective camera path")
    W, H = (int(_number(path, d, k)) for k in ("render_width", "render_height"))
    if W % 2 or H % 2 or W > 8192 or H > 8192:
        raise CameraPathError.at(path, "render_width/render_height", f"{W}x{H} must be even and at most 8192",
                                 "set an even render size in the file")
    fps = _number(path, d, "fps")
    seconds = float(d["seconds"]) if isinstance(d.get("seconds"), (int, float)) else 0.0
    items = d.get("camera_path")
    if not isinstance(items, list) or not items:
        raise CameraPathError.at(path, "camera_path", "missing or empty", "give one camera per frame")
    cams = []
    for i, c in enumerate(items):
        field = f"camera_path[{i}]"
        m = c.get("camera_to_world") if isinstance(c, dict) else None
        try:
            m = np.asarray(m, np.float64).reshape(4, 4)
        except (TypeError, ValueError):
            m = None
        if m is None or not np.isfinite(m).all():
            raise CameraPathError.at(path, f"{field}.camera_to_world", "is not 16 finite numbers",
                                     "give a row-major 4x4 camera-to-world matrix")
        Rc = m[:3, :3]
        if not np.allclose(Rc @ Rc.T, np.eye(3), atol=1e-3) or np.linalg.det(Rc) < 0:
            raise CameraPathError.at(path, f"{field}.camera_to_world", "its rotation part is not a rotation",
                                     "give an orthonormal camera-to-world matrix")
        fov = _number(path, c, "fov")
        if fov >= 180:
            raise CameraPathError.at(path, f"{field}.fov", f"{fov} must be below 180 degrees", "give a vertical fov")
        cams.append(camera_from_c2w_gl(m, fov, W, H, rotation, scale))
    return CameraPath(cams, fps, seconds)

"""Training camera sampler and view-dependent prompts (paper, Camera Sampling; ranges and prompts from
the authors' code).

Every training step draws one camera on a sphere around the avatar (conventions in
``dwg.runtime.cameras``): with probability 0.8 it frames the whole body, otherwise it
zooms onto the face. Numpy only, so the sampler is reproducible from a ``np.random.Generator``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwg.runtime.cameras import Camera, CameraError, spherical_camera

# Body-18 slots used to place the look-at point (OpenPose body-18 order).
_R_SHOULDER, _L_SHOULDER, _R_ANKLE, _L_ANKLE, _R_EAR, _L_EAR = 2, 5, 10, 13, 16, 17


@dataclass
class CameraSamplerConfig:
    """Ranges are closed-open [lo, hi) uniform draws; angles in degrees, lengths in metres."""

    face_prob: float = 0.2
    # Body focus: the whole avatar from anywhere around it.
    azimuth_range: tuple[float, float] = (0.0, 360.0)
    elevation_range: tuple[float, float] = (60.0, 120.0)
    radius_range: tuple[float, float] = (1.0, 2.0)
    fovy_range: tuple[float, float] = (40.0, 70.0)
    # Face focus: look at the ears' midpoint from the front half.
    face_azimuth_range: tuple[float, float] = (-90.0, 90.0)
    face_elevation_range: tuple[float, float] = (75.0, 105.0)
    face_radius_range: tuple[float, float] = (0.5, 1.0)
    face_fovy_range: tuple[float, float] = (40.0, 70.0)
    # Horizontal (x and z) look-at jitter, U(-j, j) per axis. The paper reports that
    # horizontal jitter helps the feet but gives no amount; 0.1 m keeps the body in frame
    # at the smallest radius and fov. The face target gets much less so the face stays centred.
    target_jitter: float = 0.1
    face_target_jitter: float = 0.02

    def __post_init__(self):
        if not 0.0 <= self.face_prob <= 1.0:
            raise CameraError(f"CameraSamplerConfig.face_prob: must lie in [0, 1], got {self.face_prob}")
        for name in ("azimuth_range", "elevation_range", "radius_range", "fovy_range", "face_azimuth_range",
                     "face_elevation_range", "face_radius_range", "face_fovy_range"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                raise CameraError(f"CameraSamplerConfig.{name}: expected (lo, hi) with lo <= hi, got {(lo, hi)}")


def landmarks_from_body18(body18: np.ndarray) -> dict:
    """Look-at landmarks from posed OpenPose body-18 keypoints (18, 3) in world coordinates.

    Returns {'ankle_y': mean ankle height, 'shoulder_y': mean shoulder height,
    'ears_mid': (3,) midpoint of the ears}.
    """
    body18 = np.asarray(body18, dtype=np.float64)
    if body18.shape != (18, 3):
        raise CameraError(f"landmarks_from_body18: body18 must have shape (18, 3), got {body18.shape}")
    return {
        "ankle_y": 0.5 * (body18[_R_ANKLE, 1] + body18[_L_ANKLE, 1]),
        "shoulder_y": 0.5 * (body18[_R_SHOULDER, 1] + body18[_L_SHOULDER, 1]),
        "ears_mid": 0.5 * (body18[_R_EAR] + body18[_L_EAR]),
    }


def sample_camera(rng: np.random.Generator, cfg: CameraSamplerConfig, body_landmarks: dict,
                  width: int = 512, height: int = 512) -> tuple[Camera, dict]:
    """Draw one training camera.

    body_landmarks: {'ankle_y', 'shoulder_y', 'ears_mid' (3,)} (see ``landmarks_from_body18``);
      an optional 'centre_xz' (2,) is the body's horizontal centre (default the origin).
    Returns the camera and info {'azimuth', 'elevation', 'radius', 'fovy' (degrees / metres),
    'focus': 'body' | 'face', 'target' (3,)}; azimuth is reported in [0, 360).
    """
    def uniform(r):
        return float(rng.uniform(r[0], r[1]))

    if rng.random() < cfg.face_prob:
        focus = "face"
        azimuth = uniform(cfg.face_azimuth_range)
        elevation = uniform(cfg.face_elevation_range)
        radius = uniform(cfg.face_radius_range)
        fovy = uniform(cfg.face_fovy_range)
        target = np.asarray(body_landmarks["ears_mid"], dtype=np.float64).copy()
        jitter = cfg.face_target_jitter
    else:
        focus = "body"
        azimuth = uniform(cfg.azimuth_range)
        elevation = uniform(cfg.elevation_range)
        radius = uniform(cfg.radius_range)
        fovy = uniform(cfg.fovy_range)
        lo, hi = sorted((float(body_landmarks["ankle_y"]), float(body_landmarks["shoulder_y"])))
        cx, cz = body_landmarks.get("centre_xz", (0.0, 0.0))
        target = np.array([cx, rng.uniform(lo, hi), cz], dtype=np.float64)
        jitter = cfg.target_jitter
    target[[0, 2]] += rng.uniform(-jitter, jitter, size=2)
    azimuth %= 360.0
    cam = spherical_camera(radius, azimuth, elevation, fovy, target, width, height)
    info = {"azimuth": azimuth, "elevation": elevation, "radius": radius, "fovy": fovy,
            "focus": focus, "target": target}
    return cam, info


def view_direction(azimuth_deg: float, elevation_deg: float) -> str:
    """'overhead' | 'bottom' | 'front' | 'left side' | 'right side' | 'back' (the authors' view-dependent prompts).

    Elevation decides first (polar: < 60 overhead, > 120 bottom). Azimuth sectors are
    [315, 45) front, [45, 135) left side, [135, 225) back, [225, 315) right side: a camera
    at azimuth 90 sits on +X, the body's left, so it sees the left side.
    """
    if elevation_deg < 60.0:
        return "overhead"
    if elevation_deg > 120.0:
        return "bottom"
    a = azimuth_deg % 360.0
    if a >= 315.0 or a < 45.0:
        return "front"
    if a < 135.0:
        return "left side"
    if a < 225.0:
        return "back"
    return "right side"


def view_prompt(prompt: str, azimuth_deg: float, elevation_deg: float) -> str:
    """'<direction> view of <prompt>', e.g. 'back view of a man in a suit'."""
    return f"{view_direction(azimuth_deg, elevation_deg)} view of {prompt}"

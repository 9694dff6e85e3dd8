import numpy as np
import pytest

from dwg.runtime.cameras import (Camera, CameraError, intrinsics, look_at, orbit_cameras, spherical_camera,
                                 spherical_position)
from dwg.train.cameras import (CameraSamplerConfig, landmarks_from_body18, sample_camera, view_direction,
                               view_prompt)


def test_look_at_is_rigid_and_sees_target_on_axis():
    rng = np.random.default_rng(0)
    for _ in range(50):
        eye, target = rng.normal(size=3) * 2, rng.normal(size=3) * 0.3
        V = look_at(eye, target)
        R = V[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        cam = Camera(V, intrinsics(50.0, 64, 48), 64, 48)
        np.testing.assert_allclose(cam.centre, eye, atol=1e-12)
        pc = cam.world_to_camera(target[None])[0]
        np.testing.assert_allclose(pc[:2], 0.0, atol=1e-12)
        assert pc[2] == pytest.approx(np.linalg.norm(target - eye))
        # The world up vector appears pointing up in the image (negative camera y).
        assert (R @ np.array([0.0, 1.0, 0.0]))[1] < 0


def test_front_camera_axes():
    # Camera on +Z looking at the body's front: the body's left (+X) is on the image right.
    V = look_at([0, 0, 3], [0, 0, 0])
    np.testing.assert_allclose(V[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    # Straight overhead / underhead stay finite and upright for a viewer in front.
    down = look_at([0, 3, 0], [0, 0, 0])
    np.testing.assert_allclose(down[:3, :3] @ [0, 0, -1.0], [0, -1, 0], atol=1e-12)
    up = look_at([0, -3, 0], [0, 0, 0])
    np.testing.assert_allclose(up[:3, :3] @ [0, 0, 1.0], [0, -1, 0], atol=1e-12)


def test_project_pixel_centre_convention_and_rays_round_trip():
    W, H = 40, 30
    cam = spherical_camera(2.0, 30.0, 80.0, 50.0, (0.1, 0.2, -0.1), W, H)
    assert cam.fovy_deg == pytest.approx(50.0)
    K = cam.K
    assert (K[0, 2], K[1, 2]) == (W / 2, H / 2)
    origins, dirs = cam.rays()
    assert origins.shape == dirs.shape == (H, W, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(origins, np.broadcast_to(cam.centre, origins.shape))
    # A point 1.7 m along the ray of pixel (row i, col j) projects to (j + 0.5, i + 0.5).
    pts = (origins + 1.7 * dirs).reshape(-1, 3)
    uv, depth = cam.project(pts)
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    np.testing.assert_allclose(uv, np.stack([j + 0.5, i + 0.5], -1).reshape(-1, 2), atol=1e-9)
    assert np.all(depth > 0)
    # The principal axis hits the corner between the four central pixels.
    uv0, d0 = cam.project(np.asarray(cam.centre + 1.0 * cam.R[2])[None])
    np.testing.assert_allclose(uv0[0], [W / 2, H / 2], atol=1e-12)
    assert d0[0] == pytest.approx(1.0)
    # Behind the camera: negative depth.
    _, db = cam.project(np.asarray(cam.centre - cam.R[2])[None])
    assert db[0] < 0


def test_spherical_convention():
    t = np.array([0.0, 0.3, 0.0])
    np.testing.assert_allclose(spherical_position(2.0, 0.0, 90.0, t), [0, 0.3, 2.0], atol=1e-12)
    np.testing.assert_allclose(spherical_position(2.0, 90.0, 90.0, t), [2.0, 0.3, 0], atol=1e-12)  # body's left
    np.testing.assert_allclose(spherical_position(2.0, 180.0, 90.0, t), [0, 0.3, -2.0], atol=1e-12)
    np.testing.assert_allclose(spherical_position(2.0, 0.0, 0.0, t), [0, 2.3, 0], atol=1e-12)  # overhead
    # Elevation 80 is a little above the horizon.
    assert spherical_position(1.0, 0.0, 80.0)[1] == pytest.approx(np.cos(np.radians(80.0)))


def test_orbit_cameras():
    target = np.array([0.0, -0.3, 0.0])
    cams = orbit_cameras(target=target, width=64, height=64)
    assert len(cams) == 60
    for k, cam in enumerate(cams):
        assert np.linalg.norm(cam.centre - target) == pytest.approx(2.4)
        assert cam.fovy_deg == pytest.approx(55.0)
        off = cam.centre - target
        assert np.degrees(np.arccos(off[1] / 2.4)) == pytest.approx(80.0)
        assert np.degrees(np.arctan2(off[0], off[2])) % 360 == pytest.approx(6.0 * k, abs=1e-9)
        uv, _ = cam.project(target[None])
        np.testing.assert_allclose(uv[0], [32.0, 32.0], atol=1e-9)


def test_camera_validation():
    with pytest.raises(CameraError, match="viewmat"):
        Camera(np.eye(3), np.eye(3), 4, 4)
    with pytest.raises(CameraError, match="fovy"):
        intrinsics(0.0, 4, 4)
    with pytest.raises(CameraError, match="face_prob"):
        CameraSamplerConfig(face_prob=1.5)


LANDMARKS = {"ankle_y": -1.1, "shoulder_y": 0.2, "ears_mid": np.array([0.0, 0.35, 0.02])}


def test_sampled_cameras_stay_in_their_ranges():
    cfg = CameraSamplerConfig()
    rng = np.random.default_rng(1)
    n = 4000
    infos = [sample_camera(rng, cfg, LANDMARKS, 32, 32) for _ in range(n)]
    faces = [(c, i) for c, i in infos if i["focus"] == "face"]
    bodies = [(c, i) for c, i in infos if i["focus"] == "body"]
    # Binomial(4000, 0.2): sd 25, so +-100 is a 4-sigma band.
    assert abs(len(faces) - 0.2 * n) < 100
    assert len(faces) + len(bodies) == n

    def check(cam, info, az_ok, el, rad, fov):
        assert az_ok(info["azimuth"]) and 0 <= info["azimuth"] < 360
        assert el[0] <= info["elevation"] <= el[1]
        assert rad[0] <= info["radius"] <= rad[1]
        assert fov[0] <= info["fovy"] <= fov[1]
        assert cam.fovy_deg == pytest.approx(info["fovy"])
        off = cam.centre - info["target"]
        assert np.linalg.norm(off) == pytest.approx(info["radius"])
        assert np.degrees(np.arccos(off[1] / info["radius"])) == pytest.approx(info["elevation"])
        assert np.degrees(np.arctan2(off[0], off[2])) % 360 == pytest.approx(info["azimuth"], abs=1e-6)
        uv, _ = cam.project(info["target"][None])
        np.testing.assert_allclose(uv[0], [16.0, 16.0], atol=1e-9)

    for cam, info in bodies:
        check(cam, info, lambda a: True, (60, 120), (1, 2), (40, 70))
        t = info["target"]
        assert -1.1 <= t[1] <= 0.2
        assert abs(t[0]) <= cfg.target_jitter and abs(t[2]) <= cfg.target_jitter
    for cam, info in faces:
        check(cam, info, lambda a: a <= 90 or a >= 270, (75, 105), (0.5, 1), (40, 70))
        d = info["target"] - LANDMARKS["ears_mid"]
        assert d[1] == 0 and np.all(np.abs(d) <= cfg.face_target_jitter)
    # The draws fill their ranges (not stuck at one value).
    az = np.array([i["azimuth"] for _, i in bodies])
    assert az.min() < 10 and az.max() > 350
    ty = np.array([i["target"][1] for _, i in bodies])
    assert ty.min() < -1.0 and ty.max() > 0.1
    # Same seed, same cameras.
    a = sample_camera(np.random.default_rng(7), cfg, LANDMARKS)[0]
    b = sample_camera(np.random.default_rng(7), cfg, LANDMARKS)[0]
    np.testing.assert_array_equal(a.viewmat, b.viewmat)


def test_landmarks_from_body18():
    body = np.zeros((18, 3))
    body[[2, 5], 1] = [0.20, 0.22]
    body[[10, 13], 1] = [-1.0, -1.2]
    body[16] = [-0.08, 0.3, 0.0]
    body[17] = [0.08, 0.4, 0.0]
    lm = landmarks_from_body18(body)
    assert lm["shoulder_y"] == pytest.approx(0.21)
    assert lm["ankle_y"] == pytest.approx(-1.1)
    np.testing.assert_allclose(lm["ears_mid"], [0, 0.35, 0])


@pytest.mark.parametrize("az, el, expected", [
    (0.0, 90, "front"), (44.999, 90, "front"), (45.0, 90, "left side"), (134.999, 90, "left side"),
    (135.0, 90, "back"), (224.999, 90, "back"), (225.0, 90, "right side"), (314.999, 90, "right side"),
    (315.0, 90, "front"), (359.9, 90, "front"), (360.0, 90, "front"), (-30.0, 90, "front"),
    (-90.0, 90, "right side"),
    (90.0, 59.999, "overhead"), (90.0, 60.0, "left side"), (180.0, 120.0, "back"), (0.0, 120.001, "bottom"),
])
def test_view_direction_table(az, el, expected):
    assert view_direction(az, el) == expected


def test_view_prompt_agrees_with_geometry():
    assert view_prompt("a knight", 180.0, 90.0) == "back view of a knight"
    # The camera that the table calls "left side" is on the body's left (+X), and the
    # "right side" camera on -X; "front" on +Z, where the body faces.
    for az, name, axis in [(90.0, "left side", [1, 0, 0]), (270.0, "right side", [-1, 0, 0]),
                           (0.0, "front", [0, 0, 1]), (180.0, "back", [0, 0, -1])]:
        assert view_direction(az, 90.0) == name
        cam = spherical_camera(2.0, az, 90.0, 50.0)
        np.testing.assert_allclose(cam.centre / 2.0, axis, atol=1e-12)

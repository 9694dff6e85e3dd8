"""Avatars in 3DGS scenes: PLY scenes, one depth-sorted splat, camera paths, the floor, dwg-play --scene."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from dwg.runtime.avatar import Avatar
from dwg.runtime.camera_path import CameraPathError, read_camera_path
from dwg.runtime.gaussians import GaussianCloud, rotate_sh, sh_rotation
from dwg.runtime.motion import load_motion, resample
from dwg.runtime.play import main, sample_paths
from dwg.runtime.ply import PlyError, read_ply, write_cloud
from dwg.runtime.readers.world import UP_ROTATIONS
from dwg.runtime.scene import Placement, Scene, SceneError, floor_height
from dwg.runtime.splat import eval_sh, splat


def cloud(means, rgb, scale=0.02, degree=0, opacity=0.95, rng=None):
    n = len(means)
    sh = np.zeros((n, (degree + 1) ** 2, 3), np.float32)
    sh[:, 0] = (np.asarray(rgb, np.float32) - 0.5) / 0.28209479177387814
    if degree and rng is not None:
        sh[:, 1:] = rng.normal(0, 0.2, sh[:, 1:].shape)
    return GaussianCloud(np.asarray(means, np.float32), np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
                         np.full((n, 3), scale, np.float32), np.full(n, opacity, np.float32), sh)


def concat(*cs):
    return GaussianCloud(*(np.concatenate([getattr(c, k) for c in cs]) for k in
                           ("means", "quats", "scales", "opacities", "sh")))


def grid(x, y, z, n):
    """n x n points over the ranges given as (lo, hi) pairs, or a constant."""
    a, b = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    pick = [iter([a.ravel(), b.ravel()])]
    cols = [np.full(n * n, v, np.float64) if np.isscalar(v) else v[0] + (v[1] - v[0]) * next(pick[0])
            for v in (x, y, z)]
    return np.stack(cols, 1)


@pytest.fixture(scope="module")
def avatar():
    return Avatar.load(sample_paths()[0])


@pytest.fixture(scope="module")
def motion():
    return resample(load_motion(sample_paths()[1]), 30.0)


def test_avatar_occludes_the_scene_and_is_occluded_by_it_in_one_splat(avatar, motion):
    wall = cloud(grid((-1.5, 1.5), (-1.5, 1.0), -1.0, 60), (0.1, 0.2, 0.9), scale=0.04)   # behind the avatar
    post = cloud(grid((-0.08, 0.08), (-1.4, 0.8), 0.6, 30), (0.1, 0.9, 0.1), scale=0.012)  # in front of it
    scene = Scene(concat(wall, post))
    placement = Placement((0.0, 0.0, 0.0), yaw_deg=10.0, scale=1.0)
    scene.add(avatar, motion, placement)
    cam = avatar.front_camera(96)
    frame = next(scene.render_frames([cam], max_frames=1))

    # The same frame as one splat of the merged arrays, placed here by hand.
    posed = avatar.pose(avatar.motion_params(motion, 0, 1))
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    qy = np.array([np.cos(np.radians(5.0)), 0.0, np.sin(np.radians(5.0)), 0.0])
    w, x, y, z = qy
    q = posed.quats[0].astype(np.float64)
    quats = np.stack([w * q[:, 0] - y * q[:, 2], w * q[:, 1] + y * q[:, 3], w * q[:, 2] + y * q[:, 0],
                      w * q[:, 3] - y * q[:, 1]], 1)
    sc = scene.cloud
    args = [np.concatenate([sc.means, posed.means[0] @ R.T]), np.concatenate([sc.quats, quats]),
            np.concatenate([sc.scales, posed.scales[0]]), np.concatenate([sc.opacities, avatar.opacities]),
            np.concatenate([sc.sh, avatar.colors])]
    ref = splat(*args, cam.viewmat, cam.K, 96, 96, background=np.ones(3))
    ref8 = (np.clip(ref[..., :3], 0, 1) * 255 + 0.5).astype(np.uint8)
    assert np.abs(frame.astype(int) - ref8).max() <= 1

    # Where the avatar is opaque the wall does not show; where the post is in front, the post does.
    alone = splat(posed.means[0] @ R.T, quats, posed.scales[0], avatar.opacities, avatar.colors,
                  cam.viewmat, cam.K, 96, 96, background=np.ones(3))
    p = post
    post_alone = splat(p.means, p.quats, p.scales, p.opacities, p.sh, cam.viewmat, cam.K, 96, 96)
    body, in_front, clear = alone[..., 3] > 0.995, post_alone[..., 3] > 0.995, post_alone[..., 3] < 0.01
    assert (body & clear).sum() > 300 and (body & in_front).sum() > 30
    seen = frame[body & clear].astype(float)
    want = (np.clip(alone[..., :3], 0, 1) * 255)[body & clear]
    assert np.abs(seen - want).mean() < 2.0
    assert np.all(frame[body & in_front][:, 1] > 200) and np.all(frame[body & in_front][:, 0] < 60)


def test_ply_round_trip_of_an_sh_degree_3_scene(tmp_path):
    rng = np.random.default_rng(0)
    n = 200
    q = rng.normal(size=(n, 4))
    c = GaussianCloud(rng.normal(size=(n, 3)).astype(np.float32), (q / np.linalg.norm(q, axis=1, keepdims=True)
                      ).astype(np.float32), rng.uniform(0.001, 0.3, (n, 3)).astype(np.float32),
                      rng.uniform(0.01, 0.99, n).astype(np.float32), rng.normal(size=(n, 16, 3)).astype(np.float32))
    write_cloud(tmp_path / "s.ply", c)
    back = read_ply(tmp_path / "s.ply")
    assert back.sh_degree == 3
    for k, tol in (("means", 0), ("quats", 1e-6), ("scales", 1e-6), ("opacities", 1e-6), ("sh", 0)):
        assert np.allclose(getattr(back, k), getattr(c, k), rtol=1e-5, atol=tol), k
    # Inria's layout: 45 f_rest, channel-major (all red coefficients first).
    raw = open(tmp_path / "s.ply", "rb").read()
    header = raw[:raw.index(b"end_header\n")].decode().splitlines()
    props = [h.split()[-1] for h in header if h.startswith("property")]
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] and props[-8:-4] == [
        "opacity", "scale_0", "scale_1", "scale_2"] and len(props) == 62
    v = np.frombuffer(raw[raw.index(b"end_header\n") + 11:], "<f4").reshape(n, 62)
    assert np.allclose(v[:, 9], c.sh[:, 1, 0]) and np.allclose(v[:, 9 + 15], c.sh[:, 1, 1])
    assert np.allclose(v[:, 54], np.log(c.opacities / (1 - c.opacities)), atol=1e-4)
    # A degree-1 file keeps degree 1 when asked; a truncated file is refused before reading.
    write_cloud(tmp_path / "d1.ply", GaussianCloud(c.means, c.quats, c.scales, c.opacities, c.sh[:, :4]),
                sh_degree=None)
    assert read_ply(tmp_path / "d1.ply").sh_degree == 1
    (tmp_path / "cut.ply").write_bytes(raw[:-10])
    with pytest.raises(PlyError, match="truncated"):
        read_ply(tmp_path / "cut.ply")


@pytest.mark.parametrize("R", [UP_ROTATIONS["-y"], UP_ROTATIONS["z"],
                               np.array([[0.36, 0.48, -0.8], [-0.8, 0.6, 0.0], [0.48, 0.64, 0.6]])])
def test_rotated_scene_shows_each_gaussian_the_same_colour_from_the_rotated_view(R):
    rng = np.random.default_rng(1)
    sh = rng.normal(size=(40, 16, 3)).astype(np.float32)
    d = rng.normal(size=(40, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    assert np.allclose(eval_sh(rotate_sh(sh, R), d @ R.T, 3), eval_sh(sh, d, 3), atol=1e-4)
    if np.allclose(R, UP_ROTATIONS["-y"]):  # 180 deg about X: each coefficient keeps or flips its sign
        M = sh_rotation(R, 3)
        assert np.allclose(M, np.diag(np.round(np.diag(M))), atol=1e-9)


def test_camera_path_json_matches_a_hand_computed_camera(tmp_path):
    c2w = np.eye(4)
    c2w[:3, 3] = [1.0, 2.0, 3.0]  # OpenGL: looking down -z, y up
    d = {"camera_type": "perspective", "render_height": 480, "render_width": 640, "fps": 24, "seconds": 2,
         "camera_path": [{"camera_to_world": c2w.ravel().tolist(), "fov": 60, "aspect": 4 / 3}]}
    (tmp_path / "p.json").write_text(json.dumps(d))
    path = read_camera_path(tmp_path / "p.json")
    cam = path.cameras[0]
    assert (cam.width, cam.height, path.fps) == (640, 480, 24.0)
    want = np.array([[1, 0, 0, -1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]], float)
    assert np.allclose(cam.viewmat, want)
    f = 240 / np.tan(np.radians(30))
    assert np.allclose(cam.K, [[f, 0, 320], [0, f, 240], [0, 0, 1]])
    uv, z = cam.project(np.array([[1.0, 2.0, 0.0], [1.0, 3.0, 0.0]]))
    assert np.allclose(uv[0], [320, 240]) and np.allclose(z, 3) and uv[1, 1] < 240  # up is up in the picture
    # Moved with the scene: the -Y-up file turned Y up and scaled by 2.
    moved = read_camera_path(tmp_path / "p.json", UP_ROTATIONS["-y"], 2.0).cameras[0]
    assert np.allclose(moved.centre, [2.0, -4.0, -6.0])
    d["camera_path"][0]["fov"] = "wide"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(CameraPathError, match=r"bad.json: fov: 'wide' is not a positive number"):
        read_camera_path(tmp_path / "bad.json")


def test_ground_auto_stands_the_avatar_on_a_synthetic_floor(avatar, motion):
    rng = np.random.default_rng(2)
    floor = cloud(np.c_[rng.uniform(-2, 2, 6000), 0.7 + rng.normal(0, 0.004, 6000), rng.uniform(-2, 2, 6000)],
                  (0.5, 0.5, 0.5))
    ceiling = cloud(np.c_[rng.uniform(-2, 2, 9000), np.full(9000, 3.0), rng.uniform(-2, 2, 9000)], (1, 1, 1))
    floaters = cloud(np.c_[rng.uniform(-2, 2, 40), rng.uniform(-1.5, 0.5, 40), rng.uniform(-2, 2, 40)], (0, 0, 0))
    assert abs(floor_height(concat(floor, ceiling, floaters), 0.3, -0.2) - 0.7) < 0.005
    scene = Scene(concat(floor, ceiling, floaters))
    scene.add(avatar, motion, Placement((0.3, 5.0, -0.2), 45.0, 1.1))
    scene.add(avatar, motion, Placement((-1.0, -3.0, 0.5)))
    scene.ground()
    for i in range(2):
        pts = scene.members[i].placement.apply(scene.pose(i, np.arange(1)).means[0])
        assert abs(np.percentile(pts[:, 1], 0.5) - 0.7) < 0.01
    lonely = Scene(floor)
    lonely.add(avatar, motion, Placement((9.0, 0.0, 9.0)))
    with pytest.raises(SceneError, match="avatar 0: only 0 scene Gaussians"):
        lonely.ground()


def test_dwg_play_scene_with_two_avatars_and_a_camera_path(tmp_path, capsys):
    rng = np.random.default_rng(3)
    n = 3000
    # A COLMAP-style scene: -Y up (its floor at y = +0.8 in the file), in half-metre units.
    c = cloud(np.c_[rng.uniform(-4, 4, n), np.full(n, 0.8), rng.uniform(-4, 4, n)], (0.6, 0.5, 0.4), scale=0.05,
              degree=3, rng=rng)
    write_cloud(tmp_path / "scene.ply", c)
    a, m = sample_paths()
    c2w = np.eye(4)
    c2w[:3, 3] = [0.0, -2.0, -8.0]  # in the file's frame: above the floor (-y), on -z ...
    c2w[:3, :3] = UP_ROTATIONS["-y"]  # ... looking along +z after the flip: towards the avatars
    (tmp_path / "path.json").write_text(json.dumps({
        "render_height": 48, "render_width": 64, "fps": 10, "seconds": 0.3,
        "camera_path": [{"camera_to_world": c2w.ravel().tolist(), "fov": 50}] * 3}))
    out = tmp_path / "out.mp4"
    rc = main(["--scene", str(tmp_path / "scene.ply"), "--scene-scale", "0.5", "--avatar", a, m, "--place",
               "-0.5,0,0,20", "--avatar", a, m, "--place", "0.6,0,0.3,-20,0.9", "--ground", "auto",
               "--camera", str(tmp_path / "path.json"), "--png-dir", str(tmp_path / "png"), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    frames = sorted(os.listdir(tmp_path / "png"))
    assert len(frames) == 3
    import cv2
    img = cv2.imread(str(tmp_path / "png" / frames[0]))
    assert img.shape == (48, 64, 3)
    # The old positional form still plays; bad scene options are one line and exit 2, nothing written.
    assert main([a, m, "-o", str(out), "--size", "32", "--max-frames", "1", "--quiet", "--camera", "face"]) == 0
    assert out.exists()
    capsys.readouterr()
    for bad, msg in ((["--place", "1,2"], "--place: '1,2' is not x,y,z"),
                     (["--scene-scale", "-1"], "--scene-scale: -1.0 must be a positive number"),
                     (["--scene", str(tmp_path / "none.ply")], "none.ply: file: does not exist")):
        argv = ["--avatar", a, m, "-o", str(tmp_path / "bad.mp4"), "--quiet"] + bad
        if "--scene" not in bad:
            argv += ["--scene", str(tmp_path / "scene.ply")]
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and msg in err[0], err
        assert not (tmp_path / "bad.mp4").exists()


def test_people_plays_every_person_of_a_3dpw_sequence(tmp_path, monkeypatch):
    import pickle

    F = 3
    poses = [np.zeros((F, 72)), np.zeros((F, 72))]
    poses[1][:, 3 * 4] = 0.8
    d = {"poses": poses, "trans": [np.tile([0.0, 0.0, 0.0], (F, 1)), np.tile([1.0, 0.0, 0.0], (F, 1))],
         "betas": [np.zeros(10), np.zeros(10)], "cam_poses": np.tile(np.eye(4), (F, 1, 1))}
    with open(tmp_path / "seq.pkl", "wb") as f:
        pickle.dump(d, f, protocol=2)
    added = []
    real_add = Scene.add
    monkeypatch.setattr(Scene, "add", lambda self, av, mo, pl=None: added.append(mo) or real_add(self, av, mo, pl))
    a = sample_paths()[0]
    assert main(["--avatar", a, str(tmp_path / "seq.pkl"), "--people", "--size", "32", "--png-dir",
                 str(tmp_path / "png"), "--quiet"]) == 0
    assert len(added) == 2 and np.allclose(added[1].body_pose[:, 9], 0.8) and not added[0].body_pose.any()
    assert len(os.listdir(tmp_path / "png")) == F

"""Reenactment end to end on a synthetic scene the test builds: a textured background video, a
source avatar rendered into it along a moving track with a known camera (static and moving), that
track written in every supported format, reenacted with another avatar through the API (frames
before any lossy encode) and through dwg-reenact (frame count, rate, audio). Also the COCO RLE
decoder, the silhouette rasteriser against a brute-force reference, and bad input."""
import dataclasses
import itertools
import json
import os
from fractions import Fraction

import numpy as np
import pytest

from dwg.runtime.avatar import Avatar
from dwg.runtime.cameras import Camera
from dwg.runtime.reenact import (Track, decode_rle, load_track, rasterize_silhouette, read_rle_masks, reenact,
                                 save_track, track_motion)
from dwg.runtime.reenact.cli import main as reenact_main
from dwg.usd import BODY_PART, read_avatar, write_avatar

W, H, N = 64, 48, 10
FPS = Fraction(25)
K0 = np.array([[60.0, 0.0, 0.42 * W], [0.0, 60.0, 0.56 * H], [0.0, 0.0, 1.0]])  # off-centre principal point


def _rot(v):
    import cv2
    return cv2.Rodrigues(np.asarray(v, np.float64))[0]


@pytest.fixture(scope="module")
def assets():
    """(source, new): the sample thinned to every 5th Gaussian; the source recoloured orange, the new
    avatar blue-green and without its left half (x > 0.05), so part of the source stays uncovered."""
    from dwg.runtime.play import sample_paths
    a = read_avatar(sample_paths()[0])
    take = lambda g, idx: dataclasses.replace(g, **{f.name: getattr(g, f.name)[idx] for f in dataclasses.fields(g)})
    a = dataclasses.replace(a, free=take(a.free, slice(0, None, 5)), bound=take(a.bound, slice(0, None, 5)))

    def colour(g, rgb):
        sh = g.sh.copy()
        sh[:, 0] = (np.asarray(rgb, np.float32) - 0.5) / 0.28209479  # SH DC of a flat colour
        return dataclasses.replace(g, sh=sh)

    src = dataclasses.replace(a, free=colour(a.free, (0.95, 0.55, 0.1)), bound=colour(a.bound, (0.95, 0.55, 0.1)))
    keep = a.free.positions[:, 0] <= 0.05
    new = dataclasses.replace(a, free=colour(take(a.free, keep), (0.1, 0.6, 0.9)), bound=colour(a.bound, (0.1, 0.6, 0.9)))
    return src, new


@pytest.fixture(scope="module")
def avatars(assets):
    return Avatar(assets[0]), Avatar(assets[1])


def _texture(shift=0):
    yy, xx = np.mgrid[0:H, 0:W]
    xx = xx + shift
    return np.stack([(xx * 9) % 200 + 30, (yy * 7 + xx * 3) % 180 + 40, ((xx // 4 + yy // 4) % 2) * 120 + 60],
                    -1).astype(np.uint8)


def _scene_track(moving, frames=None):
    """A camera-frame track (world = the camera, identity extrinsics when static): the body upright
    in the picture (R_x(180): y down), walking sideways and turning; hands rest, no expression."""
    frames = np.arange(N) if frames is None else np.asarray(frames)
    T = len(frames)
    t = frames / (N - 1)
    go = np.stack([_rot([np.pi, 0, 0]) @ _rot([0, 0.6 * (ti - 0.5), 0]) for ti in t])
    import cv2
    go_aa = np.stack([cv2.Rodrigues(r)[0].reshape(3) for r in go])
    body = np.zeros((T, 63))
    body[:, 16 * 3 + 2] = -1.0 + 0.5 * t       # shoulders down from the T-pose
    body[:, 15 * 3 + 2] = 1.0 - 0.5 * t
    transl = np.stack([-0.9 + 1.8 * t, np.full(T, 0.4), np.full(T, 4.0)], 1)
    vm = np.tile(np.eye(4), (T, 1, 1))
    if moving:  # the camera pans right: the world moves left in the picture
        vm[:, 0, 3] = -0.3 * t
    z = np.zeros((T, 45))
    return Track(frame=frames, valid=np.ones(T, bool), K=np.tile(K0, (T, 1, 1)), viewmat=vm,
                 global_orient=go_aa, body_pose=body, left_hand_pose=z, right_hand_pose=z, jaw_pose=np.zeros((T, 3)),
                 transl=transl, expression=np.zeros((T, 0)), betas=np.zeros((T, 10)), hands="flat",
                 fps=float(FPS), source="scene")


def _backgrounds(moving):
    return [_texture(int(round(-0.3 * (i / (N - 1)) * K0[0, 0] / 4.0))) if moving else _texture() for i in range(N)]


def _render(avatar, track, bgs=None):
    """Direct render of ``avatar`` posed by each track entry through its camera: (rgba list, frames over bgs)."""
    posed = avatar.pose(avatar.motion_params(track_motion(track, np.arange(track.num_entries)), 0, None))
    rgbas = [avatar.render_rgba(posed, k, track.camera(k, W, H)) for k in range(track.num_entries)]
    outs = None
    if bgs is not None:
        outs = [avatar.render(posed, k, track.camera(k, W, H), image=bgs[k].astype(np.float32) / 255.0)
                for k in range(track.num_entries)]
    return rgbas, outs


@pytest.fixture(scope="module")
def scenes(avatars):
    """{moving: (track, true backgrounds, source video frames, source alpha)}."""
    src = avatars[0]
    out = {}
    for moving in (False, True):
        tr = _scene_track(moving)
        bgs = _backgrounds(moving)
        rgba, frames = _render(src, tr, bgs)
        out[moving] = tr, bgs, frames, [r[..., 3] for r in rgba]
    return out


def _psnr(a, b, where):
    err = (a.astype(np.float64) - b.astype(np.float64))[where]
    return 10 * np.log10(255.0 ** 2 / max(np.mean(err ** 2), 1e-12))


# --------------------------------------------------------------------------- track files of each tool

def _write_formats(root, tr):
    """The scene track as each tool writes it: {name: path}."""
    import cv2
    os.makedirs(root, exist_ok=True)
    paths = {}
    paths["npz"] = os.path.join(root, "track.npz")
    save_track(tr, paths["npz"])
    anns = []
    for k in range(tr.num_entries):
        anns.append({"smplx_params": {"root_orient": tr.global_orient[k].tolist(), "pose_body": tr.body_pose[k].tolist(),
                                      "pose_hand": [0.0] * 90, "pose_jaw": [0.0] * 3, "face_expr": [0.0] * 50,
                                      "face_shape": [0.0] * 100, "trans": tr.transl[k].tolist(), "betas": [0.0] * 10},
                     "cam_params": {"cam_R": tr.viewmat[k, :3, :3].tolist(), "cam_T": tr.viewmat[k, :3, 3].tolist(),
                                    "intrins": [tr.K[k, 0, 0], tr.K[k, 1, 1], tr.K[k, 0, 2], tr.K[k, 1, 2]]}})
    paths["motionx"] = os.path.join(root, "motion.json")
    with open(paths["motionx"], "w") as f:
        json.dump({"annotations": anns}, f)
    if np.allclose(tr.viewmat, np.eye(4)):  # camera-frame tools
        d = os.path.join(root, "smplerx")
        os.makedirs(os.path.join(d, "smplx"))
        os.makedirs(os.path.join(d, "meta"))
        for k, fr in enumerate(tr.frame):
            name = f"{fr + 1:05d}_0"
            np.savez(os.path.join(d, "smplx", name + ".npz"), global_orient=tr.global_orient[k][None],
                     body_pose=tr.body_pose[k].reshape(21, 3), left_hand_pose=np.zeros((15, 3)),
                     right_hand_pose=np.zeros((15, 3)), jaw_pose=np.zeros((1, 3)), betas=np.zeros((1, 10)),
                     expression=np.zeros((1, 10)), transl=tr.transl[k][None])
            with open(os.path.join(d, "meta", name + ".json"), "w") as f:
                json.dump({"focal": [tr.K[k, 0, 0], tr.K[k, 1, 1]], "princpt": [tr.K[k, 0, 2], tr.K[k, 1, 2]],
                           "bbox": [10.0 + k, 5.0, 20.0, 40.0]}, f)
        paths["smplerx"] = d
        d = os.path.join(root, "tram")
        os.makedirs(os.path.join(d, "hps"))
        T = tr.num_entries
        rot = np.tile(np.eye(3), (T, 24, 1, 1))
        rot[:, 0] = [cv2.Rodrigues(v.astype(np.float64))[0] for v in tr.global_orient]
        for j in range(21):
            rot[:, j + 1] = [cv2.Rodrigues(v.astype(np.float64))[0] for v in tr.body_pose[:, 3 * j:3 * j + 3]]
        np.save(os.path.join(d, "hps", "hps_track_0.npy"),
                {"pred_rotmat": rot, "pred_shape": np.zeros((T, 10)), "pred_trans": tr.transl[:, None],
                 "frame": tr.frame}, allow_pickle=True)
        np.save(os.path.join(d, "camera.npy"), {"img_focal": tr.K[0, 0, 0], "img_center": tr.K[0, :2, 2],
                                                "world_cam_R": np.tile(np.eye(3), (N, 1, 1)),
                                                "world_cam_T": np.zeros((N, 3))}, allow_pickle=True)
        paths["tram"] = d
    return paths


def _check_same_track(a, b, name):
    np.testing.assert_array_equal(a.frame, b.frame, err_msg=name)
    np.testing.assert_allclose(a.K, b.K, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(a.viewmat, b.viewmat, atol=1e-9, err_msg=name)
    for n in ("global_orient", "body_pose"):  # as rotations: axis-angle near pi has two spellings
        ra = np.stack([_rot(v) for v in getattr(a, n).reshape(-1, 3)])
        rb = np.stack([_rot(v) for v in getattr(b, n).reshape(-1, 3)])
        np.testing.assert_allclose(ra, rb, atol=2e-5, err_msg=f"{name} {n}")
    for n in ("transl", "left_hand_pose", "jaw_pose"):
        np.testing.assert_allclose(getattr(a, n), getattr(b, n), atol=2e-5, err_msg=f"{name} {n}")


def test_every_track_format_gives_the_scene_track(tmp_path):
    tr = _scene_track(False)
    for name, p in _write_formats(str(tmp_path), tr).items():
        got = load_track(p)
        _check_same_track(tr, got, name)
        assert got.is_static_camera(), name
    tm = _scene_track(True)
    for name, p in _write_formats(str(tmp_path / "m"), tm).items():
        _check_same_track(tm, load_track(p), name)
        assert not load_track(p).is_static_camera()


def test_tram_pelvis_correction_keeps_the_smpl_root_in_place(avatars, tmp_path, monkeypatch):
    """transl_x = transl_smpl + pelvis_smpl(betas) - pelvis_x: the posed avatar's pelvis lands where the
    SMPL pelvis was (pred_trans + pelvis_smpl(pred_shape) of that frame) with the SMPL model at hand;
    without it the SMPL root translation is the SMPL-X transl as is, said in a note."""
    from dwg.runtime.readers.smpl import NO_SMPL_MODEL_NOTE, SMPL_MODEL_ENV
    from dwg.runtime.reenact import read_track_npz, save_track
    avatar = avatars[1]
    tr = _scene_track(False, frames=[1, 2, 5])
    T = tr.num_entries
    rng = np.random.default_rng(5)
    d = tmp_path / "tram"
    _write_formats(str(tmp_path / "all"), tr)
    os.rename(tmp_path / "all" / "tram", d)
    hps = d / "hps" / "hps_track_0.npy"
    from dwg.runtime.readers.safepickle import load_pickled_npy
    h = load_pickled_npy(hps)
    betas = rng.normal(size=(T, 10))  # a distinctive shape per frame
    h["pred_shape"] = betas
    np.save(hps, h, allow_pickle=True)
    # a synthetic SMPL model in the layout $DWG_SMPL_MODEL names: the pelvis regressed from vertices 0..2
    V = 30
    jreg = rng.random((24, V))
    jreg[0] = 0.0
    jreg[0, :3] = 1 / 3
    model = {"v_template": rng.normal(size=(V, 3)), "shapedirs": rng.normal(size=(V, 3, 10)) * 0.05, "J_regressor": jreg}
    np.savez(tmp_path / "smpl.npz", **model)
    pelvis = (model["v_template"][:3][None] + np.einsum("vck,tk->tvc", model["shapedirs"][:3], betas)).mean(1)
    assert np.ptp(pelvis, 0).max() > 0.01  # the frames' pelvises differ: per-frame betas matter

    def root(track):
        posed = avatar.pose(avatar.motion_params(track_motion(track, np.arange(track.num_entries)), 0, None))
        return posed.joints[:, 0]

    monkeypatch.setenv(SMPL_MODEL_ENV, str(tmp_path / "smpl.npz"))
    got = load_track(d)
    assert NO_SMPL_MODEL_NOTE not in got.notes
    np.testing.assert_allclose(got.pelvis_transform, -np.eye(3))
    np.testing.assert_allclose(got.transl, tr.transl + pelvis, atol=1e-5)
    np.testing.assert_allclose(root(got), tr.transl + pelvis, atol=1e-4)
    save_track(got, tmp_path / "t.npz")  # the dwg track file keeps it
    np.testing.assert_allclose(root(read_track_npz(tmp_path / "t.npz")), tr.transl + pelvis, atol=1e-4)

    monkeypatch.delenv(SMPL_MODEL_ENV)
    got = load_track(d)
    assert NO_SMPL_MODEL_NOTE in got.notes and not got.pelvis_transform.any()
    J0 = avatar.asset.skeleton.rest_joints[0]
    np.testing.assert_allclose(root(got), tr.transl + J0, atol=1e-4)


# --------------------------------------------------------------------------- the done-when numbers

def _source_silhouette(src, tr):
    """The tracked person's own body (the source avatar posed by the track), as a silhouette callable:
    what the template body mesh stands in for in a real video."""
    rgba, _ = _render(src, tr)
    return lambda e, cam: rgba[e][..., 3] > 0.02


@pytest.mark.parametrize("moving", [False, True], ids=["static", "moving"])
def test_reenacted_frames_match_a_direct_render_and_restore_the_background(avatars, scenes, moving, tmp_path):
    src, new = avatars
    tr0, bgs, frames, src_alpha = scenes[moving]
    paths = _write_formats(str(tmp_path), tr0)
    direct_rgba, direct = _render(new, tr0, bgs)
    for name, p in paths.items():
        tr = load_track(p)
        out = list(reenact(new, tr, (lambda: iter(frames)) if not moving else iter(frames), (W, H), num_frames=N,
                           silhouette=_source_silhouette(src, tr)))
        assert len(out) == N
        for k in range(N):
            a = direct_rgba[k][..., 3]
            cover = a > 0.5
            assert cover.sum() > 20
            # moving camera: behind the half-transparent edge sits per-frame inpainting, not the true
            # background (34-39 dB measured on this scene); static: the restored background is exact
            assert _psnr(out[k], direct[k], cover) >= (30.0 if moving else 40.0), (name, k)
            stood = (src_alpha[k] > 0.5) & (a < 0.01)
            assert stood.sum() > 10
            err = np.abs(out[k].astype(np.float64) - bgs[k])[stood].mean()
            if not moving:
                assert err <= 3.0, (name, k, err)
            else:  # per-frame inpainting smears the texture (no error bound); the person is gone
                orange = (np.abs(out[k].astype(np.float64) - [242, 140, 25]) < 40).all(-1)[stood].mean()
                was = (np.abs(frames[k].astype(np.float64) - [242, 140, 25]) < 40).all(-1)[stood].mean()
                assert was > 0.5 and orange < 0.05, (name, k, was, orange)


def test_gaps_show_the_background_and_the_fallback_silhouette_removes_the_person(avatars, scenes, assets):
    """A track missing frames 3 and 4 and an avatar without a body mesh: the fallback mask (its own
    posed Gaussians, dilated) still hides the source where the new avatar covers it, and the gap
    frames are the clean background."""
    src, _ = avatars
    tr_full, bgs, frames, src_alpha = scenes[False]
    keep = [0, 1, 2, 5, 6, 7, 8, 9]
    tr = _scene_track(False, frames=keep)
    a0 = assets[0]  # the sample carries the template body mesh (format 2): take it out
    free = dataclasses.replace(a0.free, sh=-a0.free.sh, body_triangles=np.zeros(0, np.int32),
                               body_barycentrics=np.zeros((0, 3), np.float32))
    other = Avatar(dataclasses.replace(a0, free=free, parts=tuple(p for p in a0.parts if p.name != BODY_PART)))
    assert other.body_faces is None
    notes = []
    out = list(reenact(other, tr, lambda: iter(frames), (W, H), num_frames=N, notes=notes))
    assert any("no template body mesh" in n for n in notes)
    for k in (3, 4):
        assert np.abs(out[k].astype(np.float64) - bgs[k]).mean() <= 3.0
    rgba, direct = _render(other, tr, [bgs[k] for k in keep])
    for i, k in enumerate(keep):
        cover = rgba[i][..., 3] > 0.5
        assert _psnr(out[k], direct[i], cover) >= 40.0, k


def test_cli_keeps_frame_count_rate_and_audio_and_writes_a_layer(assets, scenes, tmp_path):
    import av

    from tests.test_reenact import _source_clip
    tr, bgs, frames, _ = scenes[False]
    video, clean = tmp_path / "video.mp4", tmp_path / "clean.mp4"
    _source_clip(video, n=N, rate=FPS, size=(W - 1, H - 1), frame=lambda i: frames[i][:H - 1, :W - 1])
    _source_clip(clean, n=N, rate=FPS, size=(W - 1, H - 1), frame=lambda i: bgs[i][:H - 1, :W - 1])
    avatar = tmp_path / "new.usdz"
    write_avatar(assets[1], avatar)
    track = tmp_path / "t.npz"
    tr_small = dataclasses.replace(tr, K=tr.K.copy(), notes=[])
    save_track(tr_small, track)
    for extra in ([], ["--background", str(clean)]):
        out = tmp_path / f"out{len(extra)}.mp4"
        layer = tmp_path / f"layer{len(extra)}"
        assert reenact_main([str(avatar), str(video), str(track), "-o", str(out), "--layer", str(layer), "--quiet"]
                            + extra) == 0
        with av.open(str(out)) as c:
            v = c.streams.video[0]
            assert v.average_rate == FPS
            assert (v.codec_context.width, v.codec_context.height) == (W, H)  # 63x47 padded
            assert sum(1 for p in c.demux(v) if p.size) == N
            assert len(c.streams.audio) == 1
        assert len(os.listdir(layer)) == N
    # decode and encode on their own threads (the default) write the frames one thread writes
    one = tmp_path / "one.mp4"
    assert reenact_main([str(avatar), str(video), str(track), "-o", str(one), "--background", str(clean), "--quiet",
                         "--ahead", "0", "--layer", str(tmp_path / "layer_one")]) == 0
    import cv2
    names = sorted(os.listdir(tmp_path / "layer2"))
    assert names == sorted(os.listdir(tmp_path / "layer_one")) and len(names) == N
    for name in names:
        a, b = (cv2.imread(str(tmp_path / f / name), cv2.IMREAD_UNCHANGED) for f in ("layer2", "layer_one"))
        assert a.shape == (H - 1, W - 1, 4) and a[..., 3].any()  # the avatar is in every frame
        np.testing.assert_array_equal(a, b)

    def decoded(p):
        with av.open(str(p)) as c:
            return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]
    threaded, single = decoded(tmp_path / "out2.mp4"), decoded(one)
    assert len(threaded) == len(single) == N
    for a, b in zip(threaded, single):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------- bad input

def _cli(tmp_path, *args):
    return reenact_main([str(a) for a in args] + ["--quiet"])


@pytest.fixture(scope="module")
def cli_inputs(assets, scenes, tmp_path_factory):
    from tests.test_reenact import _source_clip
    d = tmp_path_factory.mktemp("cli")
    tr, bgs, frames, _ = scenes[False]
    _source_clip(d / "video.mp4", n=N, rate=FPS, size=(W, H), frame=lambda i: frames[i])
    write_avatar(assets[1], d / "new.usdz")
    return d, tr


def _bad(capsys, code, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    for w in words:
        assert w in err[0], err[0]


def test_a_clean_plate_that_breaks_off_midway_is_one_line_and_leaves_nothing(cli_inputs, tmp_path, capsys):
    """The decode thread's error reaches the command line in order: the frames before it were
    encoded, then the output is removed."""
    from dwg.runtime.reenact import VideoReader
    from dwg.runtime.video import Mp4Writer
    d, tr = cli_inputs
    save_track(dataclasses.replace(tr, notes=[]), tmp_path / "t.npz")
    clean = tmp_path / "clean.mp4"
    rng = np.random.default_rng(0)
    with Mp4Writer(clean, W, H, float(FPS)) as w:  # its index comes first: the header still says N frames
        for _ in range(N):
            w.write(rng.integers(0, 256, (H, W, 3)).astype(np.uint8))
    blob = clean.read_bytes()
    clean.write_bytes(blob[: len(blob) // 2])
    with VideoReader(clean) as r:
        assert r.num_frames == N and 0 < sum(1 for _ in r) < N
    out = tmp_path / "o.mp4"
    _bad(capsys, _cli(tmp_path, d / "new.usdz", d / "video.mp4", tmp_path / "t.npz", "-o", out, "--background", clean),
         "clean.mp4", "--background", "decoded only")
    assert not out.exists() and sorted(os.listdir(tmp_path)) == ["clean.mp4", "t.npz"]


def test_bad_inputs_are_one_line_and_leave_nothing(cli_inputs, tmp_path, capsys):
    d, tr = cli_inputs
    av_, video = d / "new.usdz", d / "video.mp4"
    out = tmp_path / "o.mp4"
    long = dataclasses.replace(tr, frame=np.arange(N) + 3, notes=[])
    save_track(long, tmp_path / "long.npz")
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "long.npz", "-o", out), "long.npz", "frame", "reaches video frame")
    # --start/--end say which frames the track covers: track frame k = video frame S + k
    short = dataclasses.replace(tr, frame=np.arange(5), K=tr.K[:5], viewmat=tr.viewmat[:5], valid=tr.valid[:5],
                                **{n: getattr(tr, n)[:5] for n in ("global_orient", "body_pose", "left_hand_pose",
                                   "right_hand_pose", "jaw_pose", "transl", "expression", "betas")}, notes=[])
    short.length = 5
    save_track(short, tmp_path / "short.npz")
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "short.npz", "-o", out), "short.npz", "frames", "5 frames long")
    assert _cli(tmp_path, av_, video, tmp_path / "short.npz", "-o", out, "--start", 2, "--end", 7) == 0
    import av
    with av.open(str(out)) as c:
        assert sum(1 for p in c.demux(c.streams.video[0]) if p.size) == 5
    os.unlink(out)
    # missing key, singular and non-finite cameras
    np.savez(tmp_path / "nokey.npz", dwg_track_version=np.int64(1), frame=np.arange(3))
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "nokey.npz", "-o", out), "nokey.npz", "valid: missing")
    sing = dataclasses.replace(tr, notes=[])
    sing.viewmat = sing.viewmat.copy()
    with np.load(tmp_path / "long.npz") as z:
        raw = dict(z)
    raw["viewmat"] = tr.viewmat.copy()
    raw["viewmat"][2, :3, :3] = 0
    np.savez(tmp_path / "sing.npz", **raw)
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "sing.npz", "-o", out), "sing.npz", "viewmat")
    raw["viewmat"] = tr.viewmat
    raw["K"] = tr.K.copy()
    raw["K"][1, 0, 0] = np.inf
    np.savez(tmp_path / "inf.npz", **raw)
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "inf.npz", "-o", out), "inf.npz", "K")
    # unreadable video, masks of another size
    save_track(tr, tmp_path / "t.npz")
    (tmp_path / "junk.mp4").write_bytes(b"not a video at all")
    _bad(capsys, _cli(tmp_path, av_, tmp_path / "junk.mp4", tmp_path / "t.npz", "-o", out), "junk.mp4", "VIDEO")
    import cv2
    (tmp_path / "masks").mkdir()
    for i in range(N):
        cv2.imwrite(str(tmp_path / "masks" / f"{i:04d}.png"), np.zeros((H + 2, W), np.uint8))
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "t.npz", "-o", out, "--masks", tmp_path / "masks",
                      "--layer", tmp_path / "lay"), "0000.png", "size")
    assert not out.exists() and not (tmp_path / "lay").exists()
    assert [n for n in os.listdir(tmp_path) if n.startswith(".tmp")] == []


def test_bad_clean_plates_and_tram_folders_are_one_line_and_leave_nothing(cli_inputs, tmp_path, capsys):
    from dwg.runtime.readers.safepickle import load_pickled_npy
    from tests.test_reenact import _source_clip
    d, tr = cli_inputs
    av_, video = d / "new.usdz", d / "video.mp4"
    out = tmp_path / "o.mp4"
    save_track(dataclasses.replace(tr, notes=[]), tmp_path / "t.npz")
    # a clean plate of another size, and one shorter than the video
    _source_clip(tmp_path / "big.mp4", n=N, rate=FPS, size=(W + 2, H), frame=lambda i: np.zeros((H, W + 2, 3), np.uint8))
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "t.npz", "-o", out, "--background", tmp_path / "big.mp4"),
         "big.mp4", "--background", "frame size")
    _source_clip(tmp_path / "few.mp4", n=N - 4, rate=FPS, size=(W, H), frame=lambda i: _texture())
    _bad(capsys, _cli(tmp_path, av_, video, tmp_path / "t.npz", "-o", out, "--background", tmp_path / "few.mp4"),
         "few.mp4", "--background", f"{N - 4} frames")
    # a TRAM folder: a track without pred_rotmat, a camera without img_focal, RLE masks of another size
    tram = _write_formats(str(tmp_path / "fmt"), tr)["tram"]
    hps, cam = os.path.join(tram, "hps", "hps_track_0.npy"), os.path.join(tram, "camera.npy")
    h, c = load_pickled_npy(hps), load_pickled_npy(cam)
    np.save(hps, {k: v for k, v in h.items() if k != "pred_rotmat"}, allow_pickle=True)
    _bad(capsys, _cli(tmp_path, av_, video, tram, "-o", out), "hps_track_0.npy", "pred_rotmat", "missing")
    np.save(hps, h, allow_pickle=True)
    np.save(cam, {k: v for k, v in c.items() if k != "img_focal"}, allow_pickle=True)
    _bad(capsys, _cli(tmp_path, av_, video, tram, "-o", out), "camera.npy", "img_focal", "missing")
    np.save(cam, c, allow_pickle=True)
    rle = {"size": [H, W + 1], "counts": _coco_rle_bytes(np.zeros((H, W + 1), bool))}
    np.save(os.path.join(tram, "masks.npy"), np.array([rle] * N, dtype=object), allow_pickle=True)
    _bad(capsys, _cli(tmp_path, av_, video, tram, "-o", out), "masks.npy", "size")
    assert not out.exists() and [n for n in os.listdir(tmp_path) if n.startswith(".tmp")] == []


# --------------------------------------------------------------------------- RLE and silhouettes

def test_coco_rle_strings_decode_to_hand_made_masks():
    # counts [3, 2, 5] -> "325"; [40] -> "X1" (40 = 8 + 1 << 5, the 0x20 bit says more follows);
    # [1, 5, 1, 2] -> "151M": the fourth count is stored as 2 - 5 = -3 (0b11101, sign bit 0x10)
    m = decode_rle({"size": [5, 2], "counts": "325"})
    np.testing.assert_array_equal(m, np.array([[0, 0], [0, 0], [0, 0], [1, 0], [1, 0]], bool))
    assert not decode_rle({"size": [8, 5], "counts": b"X1"}).any()
    m = decode_rle({"size": [3, 3], "counts": "151M"})
    col = np.array([0, 1, 1, 1, 1, 1, 0, 1, 1], bool)  # column-major
    np.testing.assert_array_equal(m, col.reshape(3, 3).T)
    np.testing.assert_array_equal(decode_rle({"size": [3, 3], "counts": [1, 5, 1, 2]}), m)
    with pytest.raises(ValueError):
        decode_rle({"size": [3, 3], "counts": "15"})


def test_tram_masks_file_as_a_boolean_array(tmp_path):
    p = tmp_path / "masks.npy"
    m = np.zeros((2, 3, 3), bool)
    m[0] = decode_rle({"size": [3, 3], "counts": "151M"})
    m[1] = True
    np.save(p, m)
    got = list(read_rle_masks(p, 3, 3))
    assert got[0].sum() == 7 and got[1].all()
    from dwg.runtime.reenact import TrackError
    with pytest.raises(TrackError, match="size"):
        list(read_rle_masks(p, 4, 3))


def _coco_rle_bytes(mask):
    """pycocotools' encode + rleToString, written out: column-major runs from 0s, each count after the
    third minus the one two before, 5-bit groups least significant first, 0x20 = more, + 48."""
    flat = np.asarray(mask, bool).ravel(order="F")
    edges = np.flatnonzero(np.diff(flat.astype(np.int8))) + 1
    runs = np.diff(np.r_[0, edges, flat.size]).tolist()
    if flat.size and flat[0]:
        runs = [0] + runs
    out = bytearray()
    for i, x in enumerate(runs):
        x = x - runs[i - 2] if i > 2 else x
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = x != -1 if c & 0x10 else x != 0
            out.append((c | (0x20 if more else 0)) + 48)
    return bytes(out)


def test_tram_masks_file_as_tram_saves_it(tmp_path):
    # TRAM's estimate_camera.py: np.save(masks.npy, np.array([pycocotools RLE dict per frame], dtype=object))
    rng = np.random.default_rng(3)
    h, w = 37, 50
    masks = np.zeros((4, h, w), bool)
    masks[0, 5:30, 10:41] = True  # runs of 25 and 12: one and two 5-bit groups, negative differences
    masks[1] = rng.random((h, w)) < 0.5
    masks[3] = True  # starts with ones: a zero-length first run
    rles = [{"size": [h, w], "counts": _coco_rle_bytes(m)} for m in masks]
    assert rles[0]["counts"] != rles[1]["counts"] and len(rles[1]["counts"]) > 100
    p = tmp_path / "masks.npy"
    np.save(p, np.array(rles, dtype=object), allow_pickle=True)
    got = list(read_rle_masks(p, w, h))
    assert len(got) == 4
    for g, m in zip(got, masks):
        np.testing.assert_array_equal(g, m)
    # counts as str (pycocotools' string after .decode()), and a frame given as a list of people, united
    frames = np.empty(2, object)
    frames[0] = {"size": [h, w], "counts": rles[0]["counts"].decode("ascii")}
    frames[1] = [rles[0], {"size": [h, w], "counts": _coco_rle_bytes(masks[1])}]
    np.save(p, frames, allow_pickle=True)
    got = list(read_rle_masks(p, w, h))
    np.testing.assert_array_equal(got[0], masks[0])
    np.testing.assert_array_equal(got[1], masks[0] | masks[1])
    # a mask of another size than the video: one line naming the file and the frame
    from dwg.runtime.reenact import TrackError
    with pytest.raises(TrackError, match="masks.npy") as e:
        list(read_rle_masks(p, w + 1, h))
    assert "\n" not in str(e.value)


class _RunsCode:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def test_tram_masks_file_that_would_run_code_is_refused_without_running(tmp_path, capsys):
    import pickle

    from dwg.usd.errors import DwgError
    marker = tmp_path / "ran"
    p = tmp_path / "masks.npy"
    frames = np.empty(2, object)
    frames[0] = {"size": [2, 2], "counts": b"04"}
    frames[1] = {"size": [2, 2], "counts": _RunsCode(marker)}
    np.save(p, frames, allow_pickle=True)
    with open(p, "rb") as f:  # the payload is live: plain pickle would run it
        np.lib.format.read_magic(f)
        np.lib.format.read_array_header_1_0(f)
        pickle.loads(f.read())
    assert marker.exists()
    marker.unlink()
    with pytest.raises(DwgError, match="masks.npy: pickle: .*exec.*refused without running it") as e:
        list(read_rle_masks(p, 2, 2))
    assert not marker.exists() and "\n" not in str(e.value)


def test_silhouette_matches_a_brute_force_point_in_triangle_reference():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(60, 3)) * [0.5, 0.6, 0.3] + [0.1, 0.0, 3.0]
    V[:5, 2] = -1.0  # behind the camera: their triangles are dropped
    F = rng.integers(0, 60, size=(80, 3))
    cam = Camera(np.eye(4), K0 * [[1.3], [1.3], [1]], W, H)
    got = rasterize_silhouette(V, F, cam)
    # reference: every pixel centre against every triangle, barycentric coordinates by solving
    uv, depth = cam.project(V)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    P = np.stack([jj.ravel(), ii.ravel()], 1)
    ref = np.zeros(H * W, bool)
    for f in F:
        if (depth[f] <= 1e-3).any():
            continue
        A = np.array([[uv[f[1], 0] - uv[f[0], 0], uv[f[2], 0] - uv[f[0], 0]],
                      [uv[f[1], 1] - uv[f[0], 1], uv[f[2], 1] - uv[f[0], 1]]])
        if abs(np.linalg.det(A)) < 1e-12:
            continue
        lam = np.linalg.solve(A, (P - uv[f[0]]).T).T
        ref |= (lam >= -1e-9).all(1) & (lam.sum(1) <= 1 + 1e-9)
    ref = ref.reshape(H, W)
    assert ref.sum() > 200
    assert (got != ref).sum() <= 2


class _BoxBodyAvatar:
    """An avatar whose asset "carries a body mesh": a box around the posed pelvis big enough for the
    source person (what the template body mesh gives once assets carry one; the POSING contract:
    ``pose(params, betas=None, body=True).body_vertices`` (F, V, 3), ``body_faces`` (Fb, 3))."""

    def __init__(self, avatar):
        self._a = avatar
        lo, hi = np.array([-0.75, -1.0, -0.25]), np.array([0.75, 0.9, 0.25])  # about the pelvis
        self._corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        q = [(0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5)]
        self.body_faces = np.array([t for a, b, c, d in q for t in ((a, b, c), (a, c, d))], np.int32)
        self.poses = 0

    def __getattr__(self, name):
        return getattr(self._a, name)

    def pose(self, params, betas=None, body=True):
        posed = self._a.pose(params, body=body)
        if body:
            self.poses += 1
            R = np.stack([_rot(v) for v in params["global_orient"]])
            posed.body_vertices = posed.joints[:, :1] + np.einsum("fij,vj->fvi", R, self._corners)
        return posed


def test_body_mesh_silhouette_removes_the_person_without_help(avatars, scenes):
    src, new = avatars
    tr, bgs, frames, src_alpha = scenes[False]
    boxed = _BoxBodyAvatar(new)
    notes = []
    out = list(reenact(boxed, tr, lambda: iter(frames), (W, H), num_frames=N, notes=notes))
    assert boxed.poses > 0 and not any("no template body mesh" in n for n in notes)
    direct_rgba, direct = _render(new, tr, bgs)
    for k in range(N):
        a = direct_rgba[k][..., 3]
        stood = (src_alpha[k] > 0.5) & (a < 0.01)
        assert np.abs(out[k].astype(np.float64) - bgs[k])[stood].mean() <= 3.0, k
        # the box is far bigger than the body: a few pixels it covers in every frame are inpainted
        assert _psnr(out[k], direct[k], a > 0.5) >= 35.0, k

"""dwg-play end to end: the sample plays to H.264 without torch; bad input exits 2 and leaves nothing.
The player API (dwg.runtime.player) gives dwg-play's frames from lists of cameras and backgrounds,
and streams: it asks for one camera, one background and one chunk of poses at a time."""
import itertools
import os
import sys

import numpy as np
import pytest
from notorch import run_without_torch

from dwg.runtime.avatar import Avatar
from dwg.runtime.cameras import Camera, intrinsics, look_at
from dwg.runtime.motion import Motion, load_motion, make_sample_motion, resample
from dwg.runtime.play import main, sample_paths
from dwg.runtime.player import front_cameras, play, render_frames

PLAY = """
from dwg.runtime.play import main
rc = main(sys.argv[1:])
assert "torch" not in sys.modules
sys.exit(rc)
"""


def decode(path):
    import av
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        codec = stream.codec_context.name
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    return codec, frames


def test_sample_plays_to_h264_without_torch(tmp_path):
    out = tmp_path / "demo.mp4"
    res = run_without_torch(PLAY, "--sample", "-o", str(out), "--size", "96",
                          "--max-frames", "12", "--camera", "follow", "--quiet")
    assert res.returncode == 0, res.stderr
    codec, frames = decode(out)
    assert codec == "h264" and len(frames) == 12 and frames[0].shape == (96, 96, 3)
    diff = np.abs(frames[0].astype(int) - frames[-1].astype(int)).mean()
    assert diff > 1.0, "no visible motion between the first and last frame"
    assert frames[0].min() < 128 and frames[0].max() > 200  # a figure on a white background


def test_png_sequence_orbit_and_colour_background(tmp_path):
    d = tmp_path / "frames"
    assert main(["--sample", "--png-dir", str(d), "--size", "64", "--max-frames", "3", "--camera", "orbit",
                 "--background", "0,0,0", "--fps", "15", "--quiet"]) == 0
    import cv2
    imgs = [cv2.imread(str(d / f"frame_{i:06d}.png")) for i in range(3)]
    assert sorted(os.listdir(d)) == [f"frame_{i:06d}.png" for i in range(3)]
    assert all(im is not None and im.shape == (64, 64, 3) for im in imgs)
    assert imgs[0][0, 0].max() == 0  # black corner: the background colour
    assert not any(n.startswith(".tmp") for n in os.listdir(tmp_path))


def test_sample_motion_is_the_projects_own():
    _, motion_path = sample_paths()
    stored = np.load(motion_path)
    made = make_sample_motion()
    assert sorted(stored.files) == sorted(made)
    for k in made:
        assert np.array_equal(stored[k], made[k]), k
    m = load_motion(motion_path)
    assert m.num_frames == 60 and m.fps == 30


def _bad_cases(tmp_path):
    avatar, motion = sample_paths()
    np.savez(tmp_path / "nan.npz", poses=np.full((5, 165), np.nan), mocap_frame_rate=30)
    np.savez(tmp_path / "zero.npz", poses=np.zeros((0, 165)), mocap_frame_rate=30)
    np.savez(tmp_path / "nokeys.npz", something=np.zeros(3))
    np.savez(tmp_path / "shape.npz", poses=np.zeros((5, 70)), mocap_frame_rate=30)
    np.save(tmp_path / "mx.npy", np.zeros((5, 322)))
    blob = open(avatar, "rb").read()
    (tmp_path / "trunc.usdz").write_bytes(blob[: len(blob) // 3])
    (tmp_path / "foreign.usdz").write_bytes(b"PK\x03\x04" + b"\x00" * 100)
    out = str(tmp_path / "out" / "o.mp4")
    return {
        "nan.npz": ([avatar, str(tmp_path / "nan.npz")], "poses"),
        "zero.npz": ([avatar, str(tmp_path / "zero.npz")], "zero frames"),
        "nokeys.npz": ([avatar, str(tmp_path / "nokeys.npz")], "no SMPL-X pose keys"),
        "shape.npz": ([avatar, str(tmp_path / "shape.npz")], "poses"),
        "mx.npy": ([avatar, str(tmp_path / "mx.npy")], "--motion-fps"),
        "trunc.usdz": ([str(tmp_path / "trunc.usdz"), motion], "trunc.usdz"),
        "foreign.usdz": ([str(tmp_path / "foreign.usdz"), motion], "foreign.usdz"),
        "missing.npz": ([avatar, str(tmp_path / "missing.npz")], "does not exist"),
        "unwritable": ([avatar, motion, "-o", str(tmp_path / "no" / "such" / "o.mp4")], "does not exist"),
        "output is a folder": ([avatar, motion, "-o", str(tmp_path / "out")], "is a folder"),
        "odd size": ([avatar, motion, "--size", "33"], "--size"),
        "bad fps": ([avatar, motion, "--fps", "0"], "--fps"),
        "zero max frames": ([avatar, motion, "--max-frames", "0"], "--max-frames"),
        "zero threads": ([avatar, motion, "--threads", "0"], "--threads"),
        "bad background": ([avatar, motion, "--background", "notacolour"], "--background"),
    }, out


def test_bad_input_one_line_exit_2_nothing_left(tmp_path, capsys):
    cases, out = _bad_cases(tmp_path)
    (tmp_path / "out").mkdir()
    for name, (argv, match) in cases.items():
        if "-o" not in argv:
            argv = argv + ["-o", out]
        assert main(argv + ["--quiet", "--size", argv[argv.index("--size") + 1] if "--size" in argv else "64"]) == 2, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("dwg-play: error:") and match in err[0], (name, err)
        assert os.listdir(tmp_path / "out") == [], name


class Collect:
    """A sink keeping its frames in memory."""

    def __init__(self):
        self.frames, self.closed, self.aborted = [], False, False

    def write(self, rgb):
        self.frames.append(np.array(rgb))

    def close(self):
        self.closed = True

    def abort(self):
        self.aborted = True


class Counting:
    """An endless iterator of one item that counts how many were taken."""

    def __init__(self, item):
        self.item, self.taken = item, 0

    def __iter__(self):
        return self

    def __next__(self):
        self.taken += 1
        return self.item


def test_api_with_camera_and_background_lists_gives_dwg_plays_frames(tmp_path):
    n, size = 5, 64
    j, i = np.meshgrid(np.arange(size), np.arange(size))
    bg = np.stack([4 * i, 4 * j, np.full_like(i, 90)], -1).astype(np.uint8)  # RGB gradient
    import cv2
    assert cv2.imwrite(str(tmp_path / "bg.png"), bg[..., ::-1])
    assert main(["--sample", "--png-dir", str(tmp_path / "cli"), "--size", str(size), "--max-frames", str(n),
                 "--camera", "orbit", "--background", str(tmp_path / "bg.png"), "--quiet"]) == 0
    cli = [cv2.imread(str(tmp_path / "cli" / f"frame_{k:06d}.png"))[..., ::-1] for k in range(n)]

    avatar_path, motion_path = sample_paths()
    avatar = Avatar.load(avatar_path)
    lo, hi = avatar.bounds
    centre = 0.5 * (lo + hi)
    dist = float(np.linalg.norm(avatar.front_camera(size).centre - centre))
    turns = 2 * np.pi * np.arange(n) / n  # the orbit: one turn over the clip about the vertical axis
    cameras = [Camera(look_at(centre + dist * np.array([np.sin(a), 0.0, np.cos(a)]), centre),
                      intrinsics(30.0, size, size), size, size) for a in turns]
    backgrounds = [bg.astype(np.float32) / 255.0 for _ in range(n)]
    sink = Collect()
    stats = play(avatar, resample(load_motion(motion_path), 30.0), cameras, backgrounds, [sink], max_frames=n)
    assert stats["frames"] == n and sink.closed and not sink.aborted
    assert all(stats[k] > 0 for k in ("deformation", "skinning", "splat"))
    assert len(sink.frames) == n
    for k in range(n):
        assert np.array_equal(sink.frames[k], cli[k]), k
    assert np.array_equal(sink.frames[0][0, 0], bg[0, 0]) and np.array_equal(sink.frames[0][-1, -1], bg[-1, -1])
    assert np.abs(sink.frames[0].astype(int) - bg).max() > 100  # and the figure in front of it


def test_render_frames_streams_a_long_motion():
    avatar = Avatar.load(sample_paths()[0])
    one = resample(load_motion(sample_paths()[1]), 30.0).params(20, 21)  # a single pose, held
    F = 1_000_000
    long = Motion(**{k: np.broadcast_to(v, (F, v.shape[1])) for k, v in one.items()}, fps=30.0)  # no copies
    asked = []
    whole = long.params
    long.params = lambda start, stop, e, **kw: asked.append((start, stop)) or whole(start, stop, e, **kw)
    camera = next(front_cameras(avatar, 32))
    cameras, backgrounds = Counting(camera), Counting(np.zeros((32, 32, 3), np.float32))

    frames = list(itertools.islice(render_frames(avatar, long, cameras, backgrounds, chunk=4), 10))
    assert cameras.taken == 10 and backgrounds.taken == 10
    assert asked == [(0, 4), (4, 8), (8, 12)]
    short = Motion(**{k: np.broadcast_to(v, (10, v.shape[1])) for k, v in one.items()}, fps=30.0)
    held = list(render_frames(avatar, short, [camera] * 10, [np.zeros((32, 32, 3), np.float32)] * 10, chunk=3))
    assert len(frames) == 10 and all(np.array_equal(a, b) for a, b in zip(frames, held))
    assert frames[0].max() > 100 and frames[0][0, 0].max() == 0  # a lit figure on the black images


def test_api_too_few_cameras_or_backgrounds_aborts_the_sinks():
    avatar = Avatar.load(sample_paths()[0])
    motion = resample(load_motion(sample_paths()[1]), 30.0)
    camera = next(front_cameras(avatar, 16))
    sink = Collect()
    with pytest.raises(ValueError, match="cameras: 2 given for 3 frames"):
        play(avatar, motion, [camera] * 2, (1.0, 1.0, 1.0), [sink], max_frames=3)
    assert sink.aborted and sink.frames == []  # refused before the first frame
    sink = Collect()
    with pytest.raises(ValueError, match="backgrounds: ran out at frame 2 of 3"):
        play(avatar, motion, itertools.repeat(camera), iter([np.ones((16, 16, 3), np.float32)] * 2), [sink],
             max_frames=3)
    assert sink.aborted and not sink.closed and len(sink.frames) == 2
    with pytest.raises(ValueError, match=r"backgrounds: frame 0 is uint8 \(16, 16, 3\)"):
        list(render_frames(avatar, motion, itertools.repeat(camera), [np.ones((16, 16, 3), np.uint8)], max_frames=1))

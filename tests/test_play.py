"""dwg-play end to end: the sample plays to H.264 without torch; bad input exits 2 and leaves nothing."""
import os
import sys

import numpy as np
import pytest
from notorch import run_without_torch

from dwg.runtime.motion import load_motion, make_sample_motion
from dwg.runtime.play import main, sample_paths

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

"""Signals, output conventions and checkpoint state: SIGTERM/SIGHUP/SIGINT while dwg-play writes
(real subprocesses), the PLY's 3DGS frame, the MP4's box order and colour tags, and the numpy RNG
state round trip that weights-only checkpoints rely on."""
from __future__ import annotations

import glob
import os
import resource
import signal
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from dwg.runtime.play import sample_paths


def _limits():
    resource.setrlimit(resource.RLIMIT_AS, (6 << 30, 6 << 30))
    resource.setrlimit(resource.RLIMIT_CPU, (240, 240))


@pytest.mark.parametrize("sig, output", [(signal.SIGTERM, "mp4"), (signal.SIGHUP, "png"), (signal.SIGINT, "mp4")])
def test_signal_while_writing_removes_temporaries_and_exits_128_plus_signal(tmp_path, sig, output):
    avatar, motion = sample_paths()
    target = tmp_path / ("clip.mp4" if output == "mp4" else "frames")
    flag = ["-o", str(target)] if output == "mp4" else ["--png-dir", str(target)]
    # 2 s of sample motion resampled to 1000 fps: 2000 frames, far longer than the wait below.
    argv = [sys.executable, "-m", "dwg.runtime.play", avatar, motion, *flag, "--fps", "1000", "--size", "64", "--quiet"]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True, preexec_fn=_limits,
                            env=dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1"))
    deadline = time.monotonic() + 240
    while not glob.glob(str(tmp_path / ".tmp-*")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert glob.glob(str(tmp_path / ".tmp-*")), "the player never started writing"
    time.sleep(1.0)  # frames are being encoded now
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + sig, err
    assert os.listdir(tmp_path) == [], os.listdir(tmp_path)
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and "interrupted" in lines[0] and "Traceback" not in err, err


def test_ply_3dgs_frame_is_the_avatar_turned_180_about_z(tmp_path):
    """Positions, covariances and view-dependent colour of the written PLY equal the avatar's
    turned by R = diag(-1, -1, 1) (SuperSplat turns it back on load)."""
    from dwg.export.ply import write_ply
    from dwg.runtime.rotations import quat_to_rotmat
    from dwg.runtime.splat._conventions import eval_sh

    rng = np.random.default_rng(0)
    n = 7
    pos = rng.normal(size=(n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    scales = rng.uniform(0.01, 0.2, size=(n, 3))
    sh = rng.normal(size=(n, 9, 3)) * 0.3  # degree 2: padded to 45 f_rest
    for frame in ("3dgs", "yup"):
        write_ply(tmp_path / f"{frame}.ply", pos, q, scales, np.full(n, 0.5), sh, frame=frame)
    R = np.diag([-1.0, -1.0, 1.0])
    blob = (tmp_path / "3dgs.ply").read_bytes()
    head, body = blob.split(b"end_header\n", 1)
    props = [l.split()[-1].decode() for l in head.splitlines() if l.startswith(b"property")]
    assert props.count("f_dc_0") == 1 and sum(p.startswith("f_rest_") for p in props) == 45
    d = np.frombuffer(body, "<f4").reshape(n, len(props)).astype(np.float64)
    col = {p: d[:, i] for i, p in enumerate(props)}
    assert np.allclose(np.stack([col["x"], col["y"], col["z"]], 1), pos @ R.T, atol=1e-6)
    q2 = np.stack([col[f"rot_{i}"] for i in range(4)], 1)
    cov = lambda qq: (quat_to_rotmat(qq) * scales[:, None, :] ** 2) @ np.swapaxes(quat_to_rotmat(qq), 1, 2)  # noqa: E731
    assert np.allclose(cov(q2), R @ cov(q) @ R.T, atol=1e-6)
    dc = np.stack([col[f"f_dc_{c}"] for c in range(3)], 1)
    rest = np.stack([col[f"f_rest_{i}"] for i in range(45)], 1).reshape(n, 3, 15).transpose(0, 2, 1)
    coeffs = np.concatenate([dc[:, None], rest], 1)
    assert np.all(coeffs[:, 9:] == 0)
    dirs = rng.normal(size=(n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    assert np.allclose(eval_sh(coeffs, dirs @ R.T, 3), eval_sh(sh, dirs, 2), atol=1e-5)
    assert not np.allclose(eval_sh(coeffs, dirs, 3), eval_sh(sh, dirs, 2), atol=1e-3)  # the turn matters


def _top_boxes(path):
    blob, boxes, i = open(path, "rb").read(), [], 0
    while i + 8 <= len(blob):
        size, kind = struct.unpack(">I4s", blob[i:i + 8])
        boxes.append(kind.decode())
        i += size if size else len(blob)
    return blob, boxes


def test_mp4_is_faststart_and_its_colour_tags_match_the_conversion(tmp_path):
    import av

    from dwg.runtime.video import Mp4Writer

    path = tmp_path / "c.mp4"
    colour = np.array([200, 40, 30], np.uint8)
    with Mp4Writer(path, 64, 64, 30) as w:
        for _ in range(5):
            w.write(np.broadcast_to(colour, (64, 64, 3)))
    blob, boxes = _top_boxes(path)
    assert boxes.index("moov") < boxes.index("mdat"), boxes
    at = blob.index(b"colr")
    kind, prim, trc, matrix, full = struct.unpack(">4sHHHB", blob[at + 4:at + 15])
    assert (kind, prim, trc, matrix, full >> 7) == (b"nclx", 1, 1, 1, 0)  # BT.709, limited range
    with av.open(str(path)) as c:
        frame = next(c.decode(video=0))
        tagged = frame.to_ndarray(format="rgb24", src_colorspace="ITU709", src_color_range="MPEG")[32, 32]
        other = frame.to_ndarray(format="rgb24", src_colorspace="ITU601", src_color_range="MPEG")[32, 32]
    assert np.abs(tagged.astype(int) - colour).max() <= 3, tagged
    assert np.abs(other.astype(int) - colour).max() > 6, other  # the tags are not interchangeable


def test_numpy_rng_state_survives_a_weights_only_round_trip(tmp_path):
    import torch

    from dwg.train.checkpoint import numpy_rng_state, safe_torch_load, set_numpy_rng_state

    rng = np.random.default_rng(1234)
    rng.random(17)
    rng.integers(0, 10, size=3, dtype=np.uint32)  # leaves a buffered 32-bit half (has_uint32)
    torch.save({"rng": numpy_rng_state(rng)}, tmp_path / "r.pt")
    expected = rng.random(5)
    fresh = np.random.default_rng(0)
    set_numpy_rng_state(fresh, safe_torch_load(tmp_path / "r.pt")["rng"])
    assert np.array_equal(fresh.random(5), expected)


def test_a_signal_surfacing_as_systemerror_inside_numba_still_exits_128_plus_signal():
    """A signal handled while a numba function calls back into Python reaches us as
    ``SystemError: ... returned a result with an exception set`` caused by our Interrupted (seen
    in this module's subprocess runs): still the interrupt's one line and status; any other
    SystemError stays a bug with its traceback."""
    import io

    from dwg.usd.cli import Interrupted, run_cli

    def interrupted_in_numba(argv):
        try:
            raise Interrupted(15)
        except Interrupted as e:
            raise SystemError("CPUDispatcher(<function _bin_tiles>) returned a result with an exception set") from e

    err = io.StringIO()
    assert run_cli("dwg-play", interrupted_in_numba, [], err=err) == 143
    assert err.getvalue() == "dwg-play: interrupted (SIGTERM); no output written\n"

    def plain_bug(argv):
        raise SystemError("a real bug")

    with pytest.raises(SystemError, match="a real bug"):
        run_cli("dwg-play", plain_bug, [], err=io.StringIO())

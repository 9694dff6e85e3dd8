"""Hostile motions, options and output paths through dwg-play and dwg-export, in one limited child.

Motions that lie about their size (npy/npz headers, frame rates that resample to millions of
frames, values that overflow float32), option values far out of range, background images that
declare billions of pixels, and outputs that would replace an input, each other, a device, a FIFO
or a folder, or that meet a full disk (RLIMIT_FSIZE in the child): one line, exit 2, nothing left.
"""
from __future__ import annotations

import os
import struct
import zlib

import numpy as np
import pytest
from attack_harness import check, run_cases

from dwg.runtime.motion import make_sample_motion
from dwg.runtime.play import sample_paths

AVATAR, MOTION = sample_paths()
PLAY, EXPORT = "dwg.runtime.play:main", "dwg.export.cli:main"


def _npy_header(shape, dtype="<f4"):
    d = repr({"descr": dtype, "fortran_order": False, "shape": tuple(shape)}).encode()
    pad = 64 - (10 + len(d) + 1) % 64
    h = d + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h


def _png(w, h):
    def chunk(t, b):
        return struct.pack(">I", len(b)) + t + b + struct.pack(">I", zlib.crc32(t + b))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\x00" * 1024)) + chunk(b"IEND", b""))


def _motions(root):
    """{id: motion path} for crafted motion files."""
    m = make_sample_motion()
    out = {}

    def save(name, **arrays):
        out[name] = os.path.join(root, name + ".npz")
        np.savez(out[name], **arrays)

    def raw(name, blob, ext=".npy"):
        out[name] = os.path.join(root, name + ext)
        open(out[name], "wb").write(blob)

    base = dict(m)
    save("fps_zero", **dict(base, fps=np.array(0.0)))
    save("fps_negative", **dict(base, fps=np.array(-30.0)))
    save("fps_nan", **dict(base, fps=np.array(np.nan)))
    save("fps_huge", **dict(base, fps=np.array(1e9)))
    save("fps_tiny", **dict(base, fps=np.array(1e-6)))
    save("fps_text", **dict(base, fps=np.array("thirty")))
    save("overflow_float32", **dict(base, body_pose=np.full_like(m["body_pose"], 1e300, dtype=np.float64)))
    save("nan_pose", **dict(base, global_orient=np.full_like(m["global_orient"], np.nan)))
    save("inf_transl", **dict(base, transl=np.full_like(m["transl"], np.inf)))
    save("zero_frames", **{k: (v[:0] if np.ndim(v) == 2 else v) for k, v in base.items()})
    save("wrong_width", **dict(base, body_pose=np.zeros((60, 62))))
    save("frame_mismatch", **dict(base, transl=np.zeros((59, 3))))
    save("string_pose", **dict(base, body_pose=np.full((60, 63), "x")))
    save("no_pose_keys", a=np.zeros(3))
    save("resample_explodes", global_orient=np.zeros((2000, 3)), body_pose=np.zeros((2000, 63)), fps=np.array(1.0))
    raw("npy_declares_huge", _npy_header((10**9, 322)) + b"\x00" * 1024)
    raw("npy_declares_negative", _npy_header((-1, 322)))
    raw("npy_bad_header", b"\x93NUMPY\x01\x00\x10\x00{'descr': junk}\n")
    raw("npy_truncated_data", _npy_header((100, 322)) + b"\x00" * 100)
    raw("npy_object_pickle", _npy_header((1,), "|O") + b"\x80\x04cos\nsystem\n(S'touch /tmp/dwg_pwned'\ntR.")
    raw("pickle_runs_code", b"\x80\x04cos\nsystem\n(S'touch /tmp/dwg_pwned'\ntR.", ".pkl")
    raw("pickle_truncated", b"\x80\x04}q\x00(X", ".pkl")
    raw("empty", b"", ".npz")
    raw("text", b"hello\n", ".npz")
    # An npz whose member declares (1e9, 165) floats behind a tiny deflated stream.
    import zipfile
    path = os.path.join(root, "npz_declares_huge.npz")
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("poses.npy", _npy_header((10**9, 165)) + b"\x00" * 4096)
        zf.writestr("mocap_frame_rate.npy", _npy_header(()) + struct.pack("<f", 30.0))
    out["npz_declares_huge"] = path
    out["motion_missing"] = os.path.join(root, "missing.npz")
    out["motion_dev_zero"] = "/dev/zero"
    out["motion_folder"] = root
    fifo = os.path.join(root, "fifo.npz")
    os.mkfifo(fifo)
    out["motion_fifo"] = fifo
    return out


def _cases(root):
    ins, outs = os.path.join(root, "in"), os.path.join(root, "out")
    os.makedirs(ins)
    os.makedirs(outs)
    cases = []

    def play(cid, argv, watch=(), fsize=None):
        argv = list(argv) + ["--quiet"] + ([] if "--size" in argv else ["--size", "32"]) \
            + ([] if "--max-frames" in argv else ["--max-frames", "2"])
        cases.append({"id": cid, "cli": PLAY, "argv": argv, "folder": root,
                      "watch": [AVATAR, MOTION, *watch], "fsize": fsize})

    def export(cid, argv, watch=()):
        cases.append({"id": cid, "cli": EXPORT, "argv": list(argv), "folder": root, "watch": [AVATAR, *watch]})

    for cid, path in _motions(ins).items():
        extra = ["--fps", "1000"] if cid == "resample_explodes" else []
        watch = [path] if os.path.isfile(path) else []
        play("motion_" + cid, [AVATAR, path, "-o", os.path.join(outs, cid + ".mp4"), *extra], watch)
    o = os.path.join(outs, "x.mp4")
    for flag, values in {"--size": ["0", "-2", "3", "100000", "abc"], "--fps": ["0", "-1", "nan", "inf", "1e9", "0.01"],
                         "--motion-fps": ["0", "1e9", "nan"], "--threads": ["0", "-1", "1000000000"],
                         "--chunk": ["0", "1000000000"], "--max-frames": ["0", "-5"], "--person": ["-1", "1000000000"],
                         "--camera": ["sideways"], "--background": ["1,2", "#zzzzzz", "-1,0,0", "nan,0,0", "nothing"],
                         "--motion-frame": ["up"], "--no-such-option": [""]}.items():
        for v in values:
            argv = [AVATAR, MOTION, "-o", o, flag] + ([v] if v else [])
            play(f"option_{flag.strip('-')}_{v}", argv)
    bomb = os.path.join(ins, "bomb.png")
    open(bomb, "wb").write(_png(60000, 60000))
    fake = os.path.join(ins, "fake.png")
    open(fake, "wb").write(b"\x89PNG\r\n\x1a\nnot really")
    gif = os.path.join(ins, "image.gif")
    open(gif, "wb").write(b"GIF89a" + bytes(64))
    for cid, bg in (("background_bomb", bomb), ("background_fake_png", fake), ("background_gif", gif)):
        play(cid, [AVATAR, MOTION, "-o", o, "--background", bg], [bg])
    # Outputs that would destroy an input or each other, or are not regular files.
    hard = os.path.join(ins, "hardlink.usdz")
    os.link(AVATAR, hard) if os.stat(AVATAR).st_dev == os.stat(ins).st_dev else open(hard, "wb").write(b"x")
    sym = os.path.join(ins, "symlink.npz")
    os.symlink(MOTION, sym)
    fifo = os.path.join(ins, "out_fifo.mp4")
    os.mkfifo(fifo)
    full = os.path.join(ins, "full")
    os.mkdir(full)
    open(os.path.join(full, "keep.png"), "wb").write(b"x")
    inside = os.path.join(ins, "holder")
    os.mkdir(inside)
    av_inside = os.path.join(inside, "a.usdz")
    open(av_inside, "wb").write(open(AVATAR, "rb").read())
    for cid, argv in {
        "out_is_avatar": [AVATAR, MOTION, "-o", AVATAR], "out_is_motion": [AVATAR, MOTION, "-o", MOTION],
        "out_is_hardlink_of_avatar": [hard, MOTION, "-o", AVATAR],
        "out_is_symlink_of_motion": [AVATAR, MOTION, "-o", sym],
        "out_equals_png_dir": [AVATAR, MOTION, "-o", o, "--png-dir", o],
        "png_dir_is_avatar": [AVATAR, MOTION, "--png-dir", AVATAR], "png_dir_holds_avatar": [av_inside, MOTION, "--png-dir", inside],
        "png_dir_not_empty": [AVATAR, MOTION, "--png-dir", full], "png_dir_is_file": [AVATAR, MOTION, "--png-dir", bomb],
        "out_dev_null": [AVATAR, MOTION, "-o", "/dev/null"], "out_fifo": [AVATAR, MOTION, "-o", fifo],
        "out_folder": [AVATAR, MOTION, "-o", outs], "out_trailing_sep": [AVATAR, MOTION, "-o", os.path.join(outs, "v.mp4") + os.sep],
        "out_missing_folder": [AVATAR, MOTION, "-o", os.path.join(outs, "no", "v.mp4")],
        "out_in_proc": [AVATAR, MOTION, "-o", "/proc/dwg.mp4"], "out_empty": [AVATAR, MOTION, "-o", ""],
        "no_output": [AVATAR, MOTION], "no_motion": [AVATAR],
    }.items():
        play(cid, argv, [p for p in (hard, av_inside, bomb, os.path.join(full, "keep.png")) if p in argv or p == hard])
    # A disk that fills up while the video or the PNGs are written (RLIMIT_FSIZE: writes fail with EFBIG).
    play("disk_full_mp4", [AVATAR, MOTION, "-o", o, "--max-frames", "6"], fsize=2000)
    play("disk_full_png", [AVATAR, MOTION, "--png-dir", os.path.join(outs, "pngs"), "--max-frames", "3"], fsize=40)
    u = os.path.join(outs, "a.usdz")
    for cid, argv in {
        "export_gaussians_0": ["-o", u, "--gaussians", "0"], "export_gaussians_1": ["-o", u, "--gaussians", "1"],
        "export_gaussians_huge": ["-o", u, "--gaussians", "1000000000000"], "export_gaussians_text": ["-o", u, "--gaussians", "x"],
        "export_no_output": ["--gaussians", "300"], "export_ply_is_output": ["-o", u, "--ply", u],
        "export_ply_hardlink_of_smplx": ["-o", u, "--smplx", AVATAR, "--ply", hard],
        "export_out_is_smplx": ["-o", AVATAR, "--smplx", AVATAR], "export_out_dev_null": ["-o", "/dev/null"],
        "export_out_folder": ["-o", outs], "export_out_fifo": ["-o", fifo], "export_ply_fifo": ["-o", u, "--ply", fifo],
        "export_out_trailing_sep": ["-o", u + os.sep], "export_ply_frame": ["-o", u, "--ply", u + ".ply", "--ply-frame", "zup"],
        "export_smplx_missing": ["-o", u, "--smplx", os.path.join(ins, "none.npz")],
        "export_web_holds_avatar": ["--web", inside, "--avatar", av_inside],
        "export_web_not_ours": ["--web", full, "--avatar", AVATAR], "export_web_is_file": ["--web", bomb, "--avatar", AVATAR],
        "export_web_no_avatar": ["--web", os.path.join(outs, "web")],
        "export_web_avatar_dev_zero": ["--web", os.path.join(outs, "web"), "--avatar", "/dev/zero"],
        "export_web_fps_huge": ["--web", os.path.join(outs, "web"), "--avatar", AVATAR, "--fps", "1e9"],
    }.items():
        export(cid, argv, [p for p in (hard, av_inside, os.path.join(full, "keep.png"), bomb) if p in argv])
    return cases


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    cases = _cases(str(tmp_path_factory.mktemp("attack_play")))
    return cases, run_cases(cases)


def test_every_bad_input_is_one_line_exit_2_and_leaves_nothing(results):
    cases, res = results
    assert len(cases) >= 100
    assert not os.path.exists("/tmp/dwg_pwned")
    failures = {}
    for c in cases:
        try:
            check(res[c["id"]], "dwg-play" if c["cli"] == PLAY else "dwg-export")
        except AssertionError as e:
            failures[c["id"]] = str(e)[:300]
    assert not failures, "\n".join(f"{k}: {v}" for k, v in failures.items())


def test_refusals_name_the_problem(results):
    _, res = results
    expect = {"motion_overflow_float32": "NaN or infinite", "motion_resample_explodes": "more than",
              "motion_npy_declares_huge": "declares", "motion_npz_declares_huge": "declares",
              "motion_fps_huge": "outside", "option_threads_1000000000": "--threads",
              "background_bomb": "60000x60000", "out_is_hardlink_of_avatar": "same file",
              "out_is_symlink_of_motion": "same file", "out_equals_png_dir": "same file",
              "png_dir_holds_avatar": "inside", "out_fifo": "not a regular file", "out_trailing_sep": "separator",
              "disk_full_mp4": "could not be written", "export_gaussians_huge": "--gaussians",
              "export_ply_is_output": "same file", "export_web_holds_avatar": "inside"}
    wrong = {k: res[k]["stderr"] for k, v in expect.items() if v not in res[k]["stderr"]}
    assert not wrong, wrong

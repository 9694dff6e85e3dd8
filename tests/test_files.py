"""Safe outputs (dwg.usd.files) and the one user-facing error type (dwg.usd.errors)."""
import os
import stat

import pytest

from dwg.usd import AssetError, DwgError, atomic_output, atomic_output_dir, check_output


def _mode(path):
    return stat.S_IMODE(os.stat(path).st_mode)


@pytest.fixture
def umask_027():
    old = os.umask(0o027)
    yield 0o027
    os.umask(old)


def test_error_message_is_one_line_naming_file_field_and_fix():
    e = DwgError.at("a.usdz", "-o/--output", "is a folder", "name the file to write")
    assert str(e) == "a.usdz: -o/--output: is a folder; name the file to write"
    assert isinstance(e, ValueError) and isinstance(AssetError.at("a", "b", "c", "d"), DwgError)
    assert type(AssetError.at("a", "b", "c", "d")) is AssetError


def test_file_is_renamed_into_place_with_the_umask_mode(tmp_path, umask_027):
    target = tmp_path / "out.bin"
    with atomic_output(target, suffix=".bin") as tmp:
        assert os.path.dirname(tmp) == str(tmp_path) and not target.exists()
        with open(tmp, "wb") as f:
            f.write(b"payload")
    assert target.read_bytes() == b"payload"
    assert _mode(target) == 0o666 & ~0o027 == 0o640
    assert os.listdir(tmp_path) == ["out.bin"]


def test_an_existing_regular_file_is_replaced(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with atomic_output(target) as tmp:
        open(tmp, "wb").write(b"new")
    assert target.read_bytes() == b"new" and os.listdir(tmp_path) == ["out.bin"]


@pytest.mark.parametrize("exc", [RuntimeError("boom"), KeyboardInterrupt()])
def test_any_exception_removes_the_temporary_and_keeps_the_old_file(tmp_path, exc):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(type(exc)):
        with atomic_output(target) as tmp:
            open(tmp, "wb").write(b"half")
            raise exc
    assert target.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.bin"]


def test_same_file_as_an_input_is_refused_by_path_and_by_samefile(tmp_path):
    src = tmp_path / "avatar.usdz"
    src.write_bytes(b"input")
    link = tmp_path / "link.usdz"
    os.link(src, link)
    for out in (src, tmp_path / "." / "avatar.usdz", link):
        with pytest.raises(DwgError, match=r"-o/--output: is the same file as the input .*avatar.usdz; "):
            with atomic_output(out, field="-o/--output", inputs=(str(src),)):
                pytest.fail("the body must not run")
    assert src.read_bytes() == b"input" and sorted(os.listdir(tmp_path)) == ["avatar.usdz", "link.usdz"]


def test_folder_fifo_and_missing_folder_targets_are_refused(tmp_path):
    (tmp_path / "dir").mkdir()
    os.mkfifo(tmp_path / "fifo")
    cases = {"dir": "is a folder", "fifo": "is not a regular file", "no/such/out.bin": "does not exist"}
    for name, msg in cases.items():
        with pytest.raises(AssetError, match=f"{name}: --ply: .*{msg}.*; "):
            with atomic_output(tmp_path / name, field="--ply", error=AssetError):
                pytest.fail("the body must not run")
        with pytest.raises(AssetError, match=msg):
            check_output(tmp_path / name, field="--ply", error=AssetError)
    assert sorted(os.listdir(tmp_path)) == ["dir", "fifo"] and os.listdir(tmp_path / "dir") == []


def test_folder_output_gets_the_umask_mode_and_replaces_only_an_empty_folder(tmp_path, umask_027):
    target = tmp_path / "frames"
    target.mkdir()
    with atomic_output_dir(target, field="--png-dir") as tmp:
        open(os.path.join(tmp, "frame_000000.png"), "wb").write(b"png")
    assert os.listdir(target) == ["frame_000000.png"]
    assert _mode(target) == 0o777 & ~0o027 == 0o750
    with pytest.raises(DwgError, match="--png-dir: exists and is not an empty folder"):
        with atomic_output_dir(target, field="--png-dir"):
            pytest.fail("the body must not run")
    (tmp_path / "file").write_bytes(b"x")
    with pytest.raises(DwgError, match="exists and is not an empty folder"):
        check_output(tmp_path / "file", folder=True)
    assert sorted(os.listdir(tmp_path)) == ["file", "frames"]


def test_folder_output_is_removed_with_its_contents_on_an_exception(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with atomic_output_dir(tmp_path / "frames") as tmp:
            open(os.path.join(tmp, "frame_000000.png"), "wb").write(b"png")
            raise KeyboardInterrupt
    assert os.listdir(tmp_path) == []


def test_png_frame_folder_follows_the_umask(tmp_path, umask_027):
    import numpy as np

    from dwg.runtime.video import PngWriter

    with PngWriter(tmp_path / "frames") as w:
        w.write(np.zeros((4, 4, 3), np.uint8))
    assert _mode(tmp_path / "frames") == 0o750 and os.listdir(tmp_path / "frames") == ["frame_000000.png"]
    assert os.listdir(tmp_path) == ["frames"]


def test_ply_refuses_to_replace_the_usdz_it_was_asked_to_sit_beside(tmp_path):
    import numpy as np

    from dwg.export.ply import write_ply

    usdz = tmp_path / "a.usdz"
    usdz.write_bytes(b"avatar")
    z = np.zeros((1, 3), np.float32)
    with pytest.raises(AssetError, match="--ply: is the same file as the input"):
        write_ply(usdz, z, np.array([[1, 0, 0, 0]], np.float32), z, np.ones(1, np.float32), z[:, None],
                  field="--ply", inputs=(usdz,))
    assert usdz.read_bytes() == b"avatar" and os.listdir(tmp_path) == ["a.usdz"]


def test_a_snapshot_opencv_cannot_write_is_an_error_and_leaves_nothing(tmp_path, monkeypatch):
    import cv2
    import numpy as np

    from dwg.train.stage1 import _write_png

    monkeypatch.setattr(cv2, "imwrite", lambda *a, **k: False)
    with pytest.raises(DwgError, match="step_000001.png: snapshot: OpenCV could not write the PNG"):
        _write_png(tmp_path / "step_000001.png", np.zeros((2, 2, 3), np.uint8))
    assert os.listdir(tmp_path) == []

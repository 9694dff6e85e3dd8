"""The distribution ships every subpackage, and the player's half never needs torch."""
import pathlib
import shutil
import subprocess
import sys
import zipfile

import pytest

from notorch import run_without_torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
FOLDERS = {"usd": "dwg/usd", "runtime": "dwg/runtime", "train": "dwg/train", "export": "dwg/export"}


def _source_packages():
    for folder, dotted in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            yield (pathlib.PurePosixPath(dotted) / rel).as_posix()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    # Build from a fresh copy: setuptools reuses an in-tree build/ folder, whose stale files
    # would end up in the wheel and hide a missing package.
    src = tmp_path_factory.mktemp("src")
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for folder in FOLDERS:
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(src)],
        check=True,
    )
    (whl,) = out.glob("dwg-*.whl")
    return whl


def test_wheel_holds_every_subpackage(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [p for p in _source_packages() if f"{p}/__init__.py" not in names]
    assert not missing, f"subpackages missing from the wheel (list them in pyproject.toml): {missing}"


def test_wheel_holds_package_data(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for folder, dotted in FOLDERS.items():
        for f in (ROOT / folder).rglob("data/*"):
            if f.is_file() and f.suffix in {".npz", ".usdz", ".json", ".npy"}:
                rel = f.relative_to(ROOT / folder).as_posix()
                assert f"{dotted}/{rel}" in names, f"package data {rel} missing from the wheel"


def test_wheel_imports_from_extracted_copy(wheel, tmp_path):
    zipfile.ZipFile(wheel).extractall(tmp_path)
    code = "import dwg.runtime, dwg.usd, dwg.train, dwg.export, sys; print(dwg.runtime.__file__)"
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env={"PYTHONPATH": str(tmp_path)},
                         capture_output=True, text=True, check=True)
    assert res.stdout.strip().startswith(str(tmp_path))


IMPORT_ALL_PLAYER_MODULES = """
import pkgutil, importlib
for pkg in ("dwg.usd", "dwg.runtime"):
    mod = importlib.import_module(pkg)
    for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
        importlib.import_module(info.name)
print("torch" in sys.modules)
"""


def test_runtime_and_usd_import_without_torch():
    res = run_without_torch(IMPORT_ALL_PLAYER_MODULES)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"

"""onnxruntime-web's WASM build, copied into a web folder for the page's NRDeform toggle.

The version is pinned by ``package.json`` + ``package-lock.json`` beside this file (npm integrity
hashes). The files are not in the repository or the wheel (the .wasm alone is 11 MB): the first
export with ``--nrdeform`` runs ``npm ci --ignore-scripts`` into a cache folder (``$DWG_WEB_CACHE``,
default ``~/.cache/dwg/web-vendor/<lock hash>``), later ones copy from there. The page never loads
anything from outside its folder.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from importlib import resources

from dwg.usd import AssetError

# What the page loads: the WASM-only bundle (no WebGL/WebGPU backends) and the module + binary it
# imports. The SIMD build is the only one onnxruntime-web 1.20 ships; single-threaded in the page.
ORT_FILES = ("ort.wasm.min.js", "ort-wasm-simd-threaded.mjs", "ort-wasm-simd-threaded.wasm")
ORT_DIST = os.path.join("node_modules", "onnxruntime-web", "dist")
VENDOR_DIR = "vendor"


def _lock() -> tuple[bytes, bytes]:
    here = resources.files("dwg.export.web")
    return (here / "package.json").read_bytes(), (here / "package-lock.json").read_bytes()


def cache_dir() -> str:
    """Where the pinned packages are installed once (keyed by the lock file's hash)."""
    package, lock = _lock()
    key = hashlib.sha256(package + lock).hexdigest()[:16]
    root = os.environ.get("DWG_WEB_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "dwg", "web-vendor")
    return os.path.join(root, key)


def ensure_packages() -> str:
    """The installed onnxruntime-web dist folder, running ``npm ci`` into the cache when absent."""
    root = cache_dir()
    dist = os.path.join(root, ORT_DIST)
    if all(os.path.isfile(os.path.join(dist, f)) for f in ORT_FILES):
        return dist
    npm = shutil.which("npm")
    if not npm:
        raise AssetError("--nrdeform: vendoring onnxruntime-web needs npm (Debian: apt-get install npm); "
                         "install it or export without --nrdeform")
    os.makedirs(os.path.dirname(root), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".tmp-", dir=os.path.dirname(root))
    try:
        package, lock = _lock()
        with open(os.path.join(tmp, "package.json"), "wb") as f:
            f.write(package)
        with open(os.path.join(tmp, "package-lock.json"), "wb") as f:
            f.write(lock)
        r = subprocess.run([npm, "ci", "--ignore-scripts", "--no-audit", "--no-fund", "--loglevel=error"], cwd=tmp,
                           capture_output=True, text=True, timeout=600)
        if r.returncode != 0:
            last = (r.stderr.strip().splitlines() or ["no output"])[-1]
            raise AssetError(f"--nrdeform: npm ci of onnxruntime-web failed ({last}); check the network or "
                             f"the npm registry setting, or export without --nrdeform")
        if os.path.isdir(root):
            shutil.rmtree(root)
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dist


def vendor_onnxruntime(folder) -> list[str]:
    """Copy onnxruntime-web's WASM files into ``folder/vendor``; returns their names there."""
    dist = ensure_packages()
    out = os.path.join(folder, VENDOR_DIR)
    os.makedirs(out, exist_ok=True)
    for f in ORT_FILES:
        shutil.copyfile(os.path.join(dist, f), os.path.join(out, f))
    return [f"{VENDOR_DIR}/{f}" for f in ORT_FILES]

"""Runs a class of hostile inputs through the CLIs in ONE child process under resource limits.

Each case is a dict: ``cli`` ("module:function", a ``main(argv)``), ``argv``, ``watch`` (files whose
bytes must not change), ``folder`` (where no new file may appear), optional ``rc`` (expected exit
status, default 2) and ``fsize`` (an RLIMIT_FSIZE in bytes for that case: a disk that fills up).
The child sets RLIMIT_AS and RLIMIT_CPU on itself, so a regression that allocates or loops without
bound kills the child instead of the machine; it calls each ``main`` in-process (start-up costs
once) with stderr captured, and reports per case: exit status, stderr, whether a traceback was
printed, the files that appeared, and the watched files' hashes before and after.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile

GIB = 1 << 30


def _digest(path):
    try:
        with open(path, "rb") as f:
            return hashlib.sha256(f.read()).hexdigest()
    except OSError as e:
        return f"unreadable {e.errno}"


def _listing(folder):
    out = set()
    for root, dirs, files in os.walk(folder):
        for n in dirs + files:
            out.add(os.path.relpath(os.path.join(root, n), folder))
    return out


def _warm_splatter():
    """Render one small frame of the sample avatar, so numba compiles and caches the splatter's
    kernels before a case limits the file size (a fresh cache would otherwise be written under
    that case's RLIMIT_FSIZE, and the case would test numba's cache rather than our output)."""
    import numpy as np

    from dwg.runtime.avatar import Avatar
    from dwg.runtime.play import sample_paths

    avatar = Avatar.load(sample_paths()[0])
    posed = avatar.pose({"global_orient": np.zeros((1, 3), np.float32)})
    avatar.render(posed, 0, avatar.front_camera(32))


def _child(cases_file, results_file, mem_bytes, cpu_seconds):
    import contextlib
    import importlib
    import io
    import resource
    import signal
    import time
    import traceback

    resource.setrlimit(resource.RLIMIT_AS, (mem_bytes, mem_bytes))
    resource.setrlimit(resource.RLIMIT_CPU, (cpu_seconds, cpu_seconds))
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past RLIMIT_FSIZE fails with EFBIG instead
    fsize_hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
    with open(cases_file) as f:
        cases = json.load(f)
    if any(case.get("fsize") for case in cases):
        _warm_splatter()
    results = {}
    for case in cases:
        mod, fn = case["cli"].split(":")
        main = getattr(importlib.import_module(mod), fn)
        before = {p: _digest(p) for p in case.get("watch", [])}
        listing = _listing(case["folder"])
        err, out = io.StringIO(), io.StringIO()
        crashed = None
        t = time.perf_counter()
        if case.get("fsize"):
            resource.setrlimit(resource.RLIMIT_FSIZE, (case["fsize"], fsize_hard))
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
                rc = main(case["argv"])
        except SystemExit as e:
            rc = e.code
        except BaseException:  # noqa: BLE001 - reported to the test, which fails on it
            rc, crashed = None, traceback.format_exc()
        finally:
            if case.get("fsize"):
                resource.setrlimit(resource.RLIMIT_FSIZE, (fsize_hard, fsize_hard))
        results[case["id"]] = {
            "rc": rc, "stderr": err.getvalue(), "crashed": crashed, "seconds": time.perf_counter() - t,
            "new_files": sorted(_listing(case["folder"]) - listing),
            "changed": sorted(p for p in before if _digest(p) != before[p]),
        }
        with open(results_file, "w") as f:  # written after every case, so a killed child still reports
            json.dump(results, f)


def run_cases(cases: list, mem_gib: float = 6.0, cpu_seconds: int = 240, timeout: float = 600) -> dict:
    """Run ``cases`` (see the module docstring) in one limited child; return {id: result}."""
    with tempfile.TemporaryDirectory(prefix="dwg-attack-") as tmp:
        cases_file, results_file = os.path.join(tmp, "cases.json"), os.path.join(tmp, "results.json")
        with open(cases_file, "w") as f:
            json.dump(cases, f)
        code = (f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); import attack_harness; "
                f"attack_harness._child({cases_file!r}, {results_file!r}, {int(mem_gib * GIB)}, {cpu_seconds})")
        env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
        results = {}
        if os.path.exists(results_file):
            with open(results_file) as f:
                results = json.load(f)
        if proc.returncode != 0 or len(results) != len(cases):
            raise AssertionError(f"the attack child ended with status {proc.returncode} after "
                                 f"{len(results)} of {len(cases)} cases (a resource limit?):\n{proc.stderr[-3000:]}")
        return results


def check(result: dict, prog: str, rc: int = 2) -> None:
    """The promise for one bad input: exit ``rc``, one line ``prog: error: ...`` (or ``prog: ...``
    for signals), no traceback, no new file, watched inputs unchanged."""
    assert result["crashed"] is None, result["crashed"]
    lines = [l for l in result["stderr"].splitlines() if l.strip() and ": note: " not in l]
    assert result["rc"] == rc, (result["rc"], result["stderr"][-2000:])
    assert len(lines) == 1 and "Traceback" not in result["stderr"], result["stderr"][-2000:]
    assert lines[0].startswith(f"{prog}: error: ") or rc != 2, lines[0]
    assert result["new_files"] == [], result["new_files"]
    assert result["changed"] == [], result["changed"]

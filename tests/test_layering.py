"""Imports point one way: dwg.usd <- dwg.runtime <- dwg.train <- dwg.export.

Read statically (ast) so that a lazy import inside a function counts too.
"""
import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
# For each folder: the dwg packages and third-party roots it must never import.
FORBIDDEN = {
    "usd": {"dwg.runtime", "dwg.train", "dwg.export", "torch", "onnxruntime"},
    "runtime": {"dwg.train", "dwg.export", "torch"},
    "train": {"dwg.export"},
    "export": set(),
}


def _imports(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_imports_point_one_way(folder):
    bad = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        for name in _imports(path):
            for banned in FORBIDDEN[folder]:
                if name == banned or name.startswith(banned + "."):
                    bad.append(f"{path.relative_to(ROOT)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_check_sees_a_violation(tmp_path):
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    import torch.nn as nn\n    from dwg.train import body\n")
    assert list(_imports(probe)) == ["torch.nn", "dwg.train"]


# Folder -> import name, as pyproject.toml's package-dir maps them.
PACKAGE_ROOTS = {"usd": "dwg.usd", "runtime": "dwg.runtime", "train": "dwg.train", "export": "dwg.export"}


def _module_name(path):
    folder, *rest = path.relative_to(ROOT).with_suffix("").parts
    parts = PACKAGE_ROOTS[folder].split(".") + rest
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _dwg_imports(path, module):
    """Every dwg module ``path`` imports, relative imports resolved (``from . import x`` counts x)."""
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("dwg."))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            if base.startswith("dwg."):
                yield base
                yield from (f"{base}.{a.name}" for a in node.names)


def _import_graph(folders=PACKAGE_ROOTS):
    modules = {_module_name(p): p for folder in folders for p in sorted((ROOT / folder).rglob("*.py"))}
    return {m: sorted({n for n in _dwg_imports(p, m) if n in modules and n != m}) for m, p in modules.items()}


def _cycles(graph, skip_packages=True):
    """Import cycles among plain modules (a package's __init__ re-exporting its modules is no cycle)."""
    packages = {m for m in graph if any(n.startswith(m + ".") for n in graph)} if skip_packages else set()
    edges = {m: [n for n in graph[m] if n not in packages] for m in graph if m not in packages}
    found, state = [], {}

    def visit(m, stack):
        state[m] = "open"
        stack.append(m)
        for n in edges.get(m, []):
            if state.get(n) == "open":
                found.append(stack[stack.index(n):] + [n])
            elif n not in state:
                visit(n, stack)
        stack.pop()
        state[m] = "done"

    for m in sorted(edges):
        if m not in state:
            visit(m, [])
    return found


def test_no_module_imports_itself_through_others():
    graph = _import_graph()
    assert "dwg.train.body.model" in graph["dwg.train.body.loader"]
    assert "dwg.train.body.loader" not in graph["dwg.train.body.model"]
    assert _cycles(graph) == []


@pytest.mark.parametrize("module", ["dwg.train.body.model", "dwg.train.body.loader"])
def test_body_modules_import_on_their_own(module):
    code = f"import {module} as m; print(m.BodyModelError.__module__)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "dwg.train.body.errors"


def test_the_cycle_check_sees_a_cycle(tmp_path):
    pkg = tmp_path / "train" / "body"
    pkg.mkdir(parents=True)
    (pkg / "loader.py").write_text("from .model import BodyModel\n")
    (pkg / "model.py").write_text("def f():\n    from dwg.train.body.loader import BodyModelError\n")
    graph = {m: sorted(set(_dwg_imports(p, m))) for m, p in
             (("dwg.train.body.loader", pkg / "loader.py"), ("dwg.train.body.model", pkg / "model.py"))}
    assert graph["dwg.train.body.model"] == ["dwg.train.body.loader", "dwg.train.body.loader.BodyModelError"]
    assert graph["dwg.train.body.loader"] == ["dwg.train.body.model", "dwg.train.body.model.BodyModel"]
    assert _cycles({m: [n for n in ns if n in graph] for m, ns in graph.items()}) == [
        ["dwg.train.body.loader", "dwg.train.body.model", "dwg.train.body.loader"]]

"""Imports point one way: dwg.usd <- dwg.runtime <- dwg.train <- dwg.export.

Read statically (ast) so that a lazy import inside a function counts too.
"""
import ast
import pathlib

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

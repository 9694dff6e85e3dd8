"""Run Python code in a subprocess where `import torch` fails, as on a player-only install."""
import subprocess
import sys

_PRELUDE = """
import importlib.abc, sys
class _NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is not installed in the player's environment")
sys.meta_path.insert(0, _NoTorch())
"""


def run_without_torch(code, *args):
    """Run `code` with torch blocked; returns the CompletedProcess (text output captured)."""
    return subprocess.run([sys.executable, "-c", _PRELUDE + code, *args], capture_output=True, text=True)

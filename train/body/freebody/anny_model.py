"""Anny access: the only module that imports anny (and torch, which anny needs)."""
from __future__ import annotations

import os

import numpy as np

from dwg.usd.errors import DwgError
from .recipe import ANNY_VERSION, PHENOTYPES

# Anny keeps its built model data here; read by anny itself.
ANNY_CACHE_ENV = "ANNY_CACHE_DIR"


class FreeBodyBuildError(DwgError, RuntimeError):
    """The free body cannot be built here (anny missing, or it changed); the CLI exits with 2."""


class AnnyModel:
    """Anny's rest data for a phenotype / facial-action setting, as float64 numpy arrays."""

    def __init__(self, cache_dir=None):
        """cache_dir: where Anny keeps its built model data (default: $ANNY_CACHE_DIR, else Anny's own)."""
        if cache_dir is not None:
            os.environ[ANNY_CACHE_ENV] = str(cache_dir)
        try:
            import torch
            import anny
            from anny.models.model_data import RigConfig, _bones_to_remove_from_modifiers
        except ImportError as e:
            raise FreeBodyBuildError(
                f"building the free body needs anny ({e}): in a separate venv, "
                f"pip install torch anny=={ANNY_VERSION} and this repo (pip install -e .)") from None

        self.torch = torch
        self.version = getattr(anny, "__version__", ANNY_VERSION)
        # Anny's default pruning, but the jaw bone is kept; "blender" orientation avoids data/cached.
        removed = _bones_to_remove_from_modifiers(["notongue", "nobreasts", "nofacialexpression", "pruned"])
        rig = RigConfig(base_rig="anny", bone_orientation="blender", root_identity_orientation=True,
                        bones_to_remove=frozenset(removed - {"jaw"}))
        self.model = anny.Anny(rig=rig, topology="anny", facial_actions="all",
                               phenotype_blendshapes="original", pose_parameterization="local-ref")
        m = self.model
        self.bones = list(m.bone_labels)
        self.parents = np.asarray(m.bone_parents, dtype=np.int64)
        self.faces = m.faces.cpu().numpy().astype(np.int64)
        self.actions = list(m.facial_action_labels)
        V, B = m.template_vertices.shape[0], len(self.bones)
        w = np.zeros((V, B))
        idx = m.vertex_bone_indices.cpu().numpy()
        val = m.vertex_bone_weights.cpu().numpy().astype(np.float64)
        np.add.at(w, (np.repeat(np.arange(V), idx.shape[1]), idx.ravel()), val.ravel())
        self.weights = w / w.sum(1, keepdims=True)
        self.base_index = m.base_mesh_vertex_indices.cpu().numpy().astype(np.int64)

    def posed_vertices(self, local, root_head, phenotypes=None):
        """Anny's own forward pass with per-bone rotations `local` (B,3,3) as "local-ref" deltas."""
        torch = self.torch
        D = np.tile(np.eye(4), (1, len(self.bones), 1, 1))
        D[0, :, :3, :3] = local
        D[0, 0, :3, 3] = root_head
        ph = {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in (phenotypes or PHENOTYPES).items()}
        with torch.no_grad():
            out = self.model(pose_parameters=torch.tensor(D), phenotype_kwargs=ph, pose_parameterization="local-ref")
        return out["vertices"][0].double().cpu().numpy()

    def rest(self, phenotypes: dict, actions: dict | None = None):
        """(vertices (V,3), bone heads (B,3)) at rest, Anny axes."""
        torch = self.torch
        with torch.no_grad():
            out = self.model(phenotype_kwargs={k: torch.tensor([float(v)], dtype=torch.float64)
                                               for k, v in phenotypes.items()},
                             facial_actions=None if not actions else
                             {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in actions.items()})
        return (out["rest_vertices"][0].double().cpu().numpy(), out["rest_bone_heads"][0].double().cpu().numpy())

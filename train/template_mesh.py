"""The posed body template Stage I trains against: mesh, keypoints, parts, and its mask/depth renders.

``Template`` holds numpy arrays (world metres, y up, facing +Z): vertices (V, 3), faces (F, 3),
keypoints {"body" (18, 3), "left_hand" (21, 3), "right_hand" (21, 3), "face" (68, 3)} in OpenPose
order, and part_faces {part name: triangle ids}. ``render_mask_depth`` ray-casts it through a camera's
pixel centres with trimesh (Embree when embreex is installed): mask 1 where a ray hits, depth = hit
distance along the unit ray (0 where it misses), the same quantity the NeRF renderer's depth is.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Template:
    vertices: np.ndarray
    faces: np.ndarray
    keypoints: dict
    part_faces: dict = field(default_factory=dict)
    _mesh: object = field(default=None, repr=False)

    @classmethod
    def from_body_model(cls, model, body_pose=None, transl=None) -> "Template":
        """Pose a dwg.train.body BodyModel (default: the A-pose of dwg.train.poses), move it by ``transl``
        (3,) (default none) and keep batch 0."""
        import torch

        if body_pose is None:
            from dwg.train.poses import a_pose

            body_pose = a_pose()
        with torch.no_grad():
            t = None if transl is None else torch.as_tensor(np.asarray(transl), dtype=torch.float32).reshape(1, 3)
            out = model(body_pose=torch.as_tensor(np.asarray(body_pose), dtype=torch.float32)[None], transl=t)
        kp = {k: v[0].cpu().numpy().astype(np.float64) for k, v in out.keypoints.items()}
        parts = {}
        if getattr(model, "has_parts", False):
            parts = {k: np.asarray(v) for k, v in model.parts.face_ids.items()}
        faces = model.faces.cpu().numpy() if hasattr(model.faces, "cpu") else np.asarray(model.faces)
        return cls(out.vertices[0].cpu().numpy().astype(np.float64), faces.astype(np.int64), kp, parts)

    @property
    def mesh(self):
        if self._mesh is None:
            import trimesh

            self._mesh = trimesh.Trimesh(self.vertices, self.faces, process=False)
        return self._mesh

    def render_mask_depth(self, camera) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 mask and depth for a dwg.runtime.cameras.Camera."""
        o, d = camera.rays()
        o, d = o.reshape(-1, 3), d.reshape(-1, 3)
        loc, ray, _ = self.mesh.ray.intersects_location(o, d, multiple_hits=False)
        mask = np.zeros(len(o), np.float32)
        depth = np.zeros(len(o), np.float32)
        mask[ray] = 1.0
        depth[ray] = np.linalg.norm(loc - o[ray], axis=1)
        h, w = camera.height, camera.width
        return mask.reshape(h, w), depth.reshape(h, w)

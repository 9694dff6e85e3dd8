"""The interface of an avatar's ONNX graphs: their input and output names, in order.

``dwg.export.skinning`` exports graphs with exactly these names and ``dwg.runtime.avatar.Avatar``
refuses a package whose graphs take others, so a player and an exporter of the same dwg agree.
The graphs hold no per-avatar array: the static inputs are derived from the asset's arrays at
load time (``dwg.runtime.avatar.static_feeds``) and fed on every call.

- ``skinning`` (``SKINNING_INPUTS`` -> ``SKINNING_OUTPUTS``): per-frame SMPL-X parameters (F, n),
  the deformed free Gaussians (F, N, 3) / (F, N, 4), then ``STATIC_INPUTS``; it returns the posed
  free and mesh-bound Gaussians and the 144 SMPL-X output joints (F, 144, 3).
- ``nrdeform`` (``NRDEFORM_INPUTS`` -> ``NRDEFORM_OUTPUTS``): per-Gaussian static features (N, D) and
  ``body_pose`` (F, 63) -> per-frame position, scale and rotation offsets of the free Gaussians. A
  trained NRDeform takes as features its first layer's position share (encoding times weights, plus
  bias), which the ``field`` graph computes once at load; each frame adds the pose share and runs the
  hidden layers. Without a ``field`` graph (template avatars) the features are the canonical positions
  and the graph returns zero offsets.
- ``field`` (optional; ``FIELD_INPUTS`` -> ``FIELD_OUTPUTS``): canonical positions (N, 3) -> NRDeform's
  static features (N, H), colour (N, 3) in [0, 1] and opacity (N,) of the trained field (Stage I's hash
  grid and colour/density head, as Stage II left them). The asset's Gaussians carry the colours and
  opacities it gives at their canonical positions, baked at export.
"""
from __future__ import annotations

# SMPL-X pose parameters as (name, width): axis-angle, 3 numbers per joint; the order the
# skinning graph takes them. The names and widths are the smplx package's SMPLX.forward arguments
# with full (non-PCA) hand poses: body 21 joints, each hand 15.
PARAM_SIZES = (
    ("global_orient", 3), ("body_pose", 63), ("jaw_pose", 3), ("leye_pose", 3), ("reye_pose", 3),
    ("left_hand_pose", 45), ("right_hand_pose", 45),
)
PARAM_INPUTS = tuple(n for n, _ in PARAM_SIZES) + ("expression", "transl")
STATIC_INPUTS = ("free_weights", "rest_joints", "bind_inverse", "keypoints", "keypoint_weights", "part_points",
                 "part_weights", "part_exprdirs", "bound_triangles", "bound_triangle_index", "bound_barycentrics",
                 "bound_local_rotations")
SKINNING_INPUTS = PARAM_INPUTS + ("free_positions", "free_rotations") + STATIC_INPUTS
SKINNING_OUTPUTS = ("posed_free_positions", "posed_free_rotations", "posed_bound_positions",
                    "posed_bound_rotations", "joints")
NRDEFORM_INPUTS = ("deform_features", "body_pose")
NRDEFORM_OUTPUTS = ("position_offsets", "scale_offsets", "rotation_offsets")
FIELD_INPUTS = ("positions",)
FIELD_OUTPUTS = ("deform_features", "colours", "opacities")
# Inputs each graph must take, by the name the package stores it under (dwg.usd.GRAPH_NAMES, and
# dwg.usd.OPTIONAL_GRAPH_NAMES for "field").
GRAPH_INPUTS = {"skinning": SKINNING_INPUTS, "nrdeform": NRDEFORM_INPUTS, "field": FIELD_INPUTS}

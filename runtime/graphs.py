"""The interface of an avatar's ONNX graphs: the registry of graph names and interface versions,
and each graph's input and output names, in order.

The asset lists its graphs with the interface version each implements (``dwg.usd.GraphRecord``);
``GRAPH_INTERFACES`` says which versions this dwg reads and ``check_graphs`` refuses any other
(older, newer, unknown or missing) with one line. ``dwg.export.skinning`` exports graphs with exactly
these names and ``dwg.runtime.avatar.Avatar`` also refuses a graph whose inputs differ, so a player
and an exporter of the same dwg agree. Bump a graph's version with every change of its inputs,
outputs or their meaning.
The graphs hold no per-avatar array: the static inputs are derived from the asset's arrays at
load time (``dwg.runtime.avatar.static_feeds``, ``bound_blocks``, ``free_blocks``) and fed on every call.

- ``skinning`` (``SKINNING_INPUTS`` -> ``SKINNING_OUTPUTS``; interface 4): per-frame SMPL-X parameters
  (F, n), shape coefficients ``betas`` (F, S) added to the avatar's own shape, then ``STATIC_INPUTS``;
  it returns the frames of the T part-mesh triangles that Gaussians are bound to (F, T, 13: each
  frame's unit wxyz quaternion, then its three posed corners, before ``transl``), the 144 SMPL-X
  output joints (F, 144, 3), the posed template body vertices (F, Vb, 3) (none when fed a body of no
  vertices) and the joints' skinning transforms (F, 55, 12) (canonical -> posed, row-major 3 x 4,
  before ``transl``).
- ``bound_skinning`` (``BOUND_SKINNING_INPUTS`` -> ``BOUND_SKINNING_OUTPUTS``; interface 1): triangle
  frames (F, T', 13) of any run of the T triangles, ``transl``, and a block of m mesh-bound Gaussians'
  ``BOUND_STATIC_INPUTS`` (triangle ids into that run, barycentrics, local rotations) -> the block's
  posed positions and rotations. The player calls it per block of Gaussians with the triangles the
  block uses (``dwg.runtime.avatar.BoundBlock``).
- ``free_skinning`` (``FREE_SKINNING_INPUTS`` -> ``FREE_SKINNING_OUTPUTS``; interface 1): skinning
  transforms (F, J', 12) of any J' joints, ``transl``, ``betas``, a block of n deformed free Gaussians
  (F, n, 3) / (F, n, 4), their weights (n, J') on those joints and shape directions (S, n, 3) -> the
  block's posed positions and rotations. The player calls it per block of Gaussians with the joints
  the block's weights use (``dwg.runtime.avatar.FreeBlock``).
- ``nrdeform`` (``NRDEFORM_INPUTS`` -> ``NRDEFORM_OUTPUTS``; interface 2): per-Gaussian static features
  ``deform_features`` (N, D) and ``body_pose`` (F, 63) -> per-frame position, scale and rotation
  offsets of the free Gaussians. A trained NRDeform takes as features its first layer's position share
  (encoding times weights, plus bias), which the ``field`` graph computes once at load; each frame adds
  the pose share and runs the hidden layers. Without a ``field`` graph (template avatars) the features
  are the canonical positions (N, 3) and the template's graph returns zero offsets.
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
STATIC_INPUTS = ("rest_joints", "joint_shapedirs", "bind_inverse", "keypoints", "keypoint_weights", "part_points",
                 "part_weights", "part_exprdirs", "part_shapedirs", "part_posedirs", "part_posedir_index",
                 "bound_triangles", "body_points", "body_weights", "body_exprdirs", "body_shapedirs",
                 "body_posedirs", "body_posedir_index")
SKINNING_INPUTS = PARAM_INPUTS + ("betas",) + STATIC_INPUTS
SKINNING_OUTPUTS = ("bound_triangle_frames", "joints", "posed_body_vertices", "skinning_transforms")
BOUND_STATIC_INPUTS = ("bound_triangle_index", "bound_barycentrics", "bound_local_rotations")
BOUND_SKINNING_INPUTS = ("bound_triangle_frames", "transl") + BOUND_STATIC_INPUTS
BOUND_SKINNING_OUTPUTS = ("posed_bound_positions", "posed_bound_rotations")
FREE_SKINNING_INPUTS = ("skinning_transforms", "transl", "betas", "free_positions", "free_rotations", "free_weights",
                        "free_shapedirs")
FREE_SKINNING_OUTPUTS = ("posed_free_positions", "posed_free_rotations")
NRDEFORM_INPUTS = ("deform_features", "body_pose")
NRDEFORM_OUTPUTS = ("position_offsets", "scale_offsets", "rotation_offsets")
FIELD_INPUTS = ("positions",)
FIELD_OUTPUTS = ("deform_features", "colours", "opacities")
# Inputs each graph must take, by the name the package stores it under (/Avatar/Graphs/<name>).
GRAPH_INPUTS = {"skinning": SKINNING_INPUTS, "free_skinning": FREE_SKINNING_INPUTS,
                "bound_skinning": BOUND_SKINNING_INPUTS, "nrdeform": NRDEFORM_INPUTS, "field": FIELD_INPUTS}
GRAPH_OUTPUTS = {"skinning": SKINNING_OUTPUTS, "free_skinning": FREE_SKINNING_OUTPUTS,
                 "bound_skinning": BOUND_SKINNING_OUTPUTS, "nrdeform": NRDEFORM_OUTPUTS, "field": FIELD_OUTPUTS}
# The registry: graph name -> the interface version this dwg reads (and its exporter writes).
# nrdeform 2: its static input is "deform_features" (was the canonical "positions"). skinning 3: the free
# Gaussians moved to free_skinning, the skinning transforms became an output. skinning 4: the mesh-bound
# Gaussians moved to bound_skinning, the triangle frames became an output.
GRAPH_INTERFACES = {"skinning": 4, "free_skinning": 1, "bound_skinning": 1, "nrdeform": 2, "field": 1}
# Graphs every avatar carries; the others in GRAPH_INTERFACES are optional ("field": trained avatars).
REQUIRED_GRAPHS = ("skinning", "free_skinning", "bound_skinning", "nrdeform")


def check_graphs(graphs: dict, path: str = "<avatar>") -> None:
    """Refuse, with one AssetError line, an asset whose graphs (name -> dwg.usd.GraphRecord) miss a
    required name, carry a name this dwg does not know, or implement another interface version."""
    from dwg.usd import AssetError

    fix = "re-export the avatar with this dwg (or play it with the dwg that wrote it)"
    for name in REQUIRED_GRAPHS:
        if name not in graphs:
            raise AssetError.at(path, f"Graphs/{name}", "the asset carries no such graph", fix)
    for name, g in graphs.items():
        if name not in GRAPH_INTERFACES:
            raise AssetError.at(path, f"Graphs/{name}", f"graph {name!r} is unknown to this dwg "
                                f"(it reads {', '.join(sorted(GRAPH_INTERFACES))})", fix)
        want = GRAPH_INTERFACES[name]
        if g.interface_version != want:
            age = "older" if g.interface_version < want else "newer"
            raise AssetError.at(path, f"Graphs/{name}.dwg:interfaceVersion", f"interface version "
                                f"{g.interface_version} is {age} than the version {want} this dwg reads", fix)

"""Poses for training: canonical A/T/Y poses, their random variants, random hands, expressions and
body poses, and the Stage II curriculum (the paper's, with the authors' settings).

Everything is numpy in, numpy out (axis-angle, SMPL-X joint order; `PoseSample.to_torch` makes
forward-pass inputs) and draws from a `numpy.random.Generator`, so a seed fixes every sample.

Axes are SMPL-X's at rest (T-pose): x = the body's left, y = up, z = forward. A rotation vector
(x, y, z) on a left-side joint mirrors to (x, -y, -z) on the right side.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Tuple

import numpy as np

from dwg.runtime import smplx_tables
from dwg.runtime.rotations import matrix_to_axis_angle, six_d_to_matrix
from dwg.usd.errors import DwgError

NUM_BODY = 21  # body_pose joints (SMPL-X joints 1..21)
PI = np.pi
L_SHOULDER, R_SHOULDER = smplx_tables.BODY_POSE_LEFT_SHOULDER, smplx_tables.BODY_POSE_RIGHT_SHOULDER
L_HIP, R_HIP = smplx_tables.BODY_POSE_LEFT_HIP, smplx_tables.BODY_POSE_RIGHT_HIP


class PoseError(DwgError):
    """Pose sampler input is missing or malformed (CLIs exit with status 2)."""


@dataclass
class PoseSample:
    """One pose. body_pose (63,), left/right_hand_pose (45,) full axis-angle (hand mean included),
    jaw_pose (3,), expression (E,), global_orient (3,)."""

    body_pose: np.ndarray = field(default_factory=lambda: np.zeros(63))
    left_hand_pose: np.ndarray = field(default_factory=lambda: np.zeros(45))
    right_hand_pose: np.ndarray = field(default_factory=lambda: np.zeros(45))
    jaw_pose: np.ndarray = field(default_factory=lambda: np.zeros(3))
    expression: np.ndarray = field(default_factory=lambda: np.zeros(0))
    global_orient: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def as_dict(self) -> Dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in ("body_pose", "left_hand_pose", "right_hand_pose",
                                              "jaw_pose", "expression", "global_orient")}

    def to_torch(self, device="cpu", dtype=None) -> dict:
        """Keyword arguments for `BodyModel.forward`, each (1, n) (expression left out when empty)."""
        import torch

        dtype = dtype or torch.float32
        return {k: torch.as_tensor(np.asarray(v), dtype=dtype, device=device)[None]
                for k, v in self.as_dict().items() if np.asarray(v).size}


# --- canonical poses ----------------------------------------------------------------------------

def _set_z(pose: np.ndarray, slot: int, angle: float) -> None:
    pose[3 * slot + 2] = angle


def canonical_pose(shoulder: float, hip: float) -> np.ndarray:
    """body_pose (63,) with the left shoulder turned `shoulder` about z (right: -shoulder) and the
    left hip `hip` about z (right: -hip). shoulder < 0 lowers the arms, hip > 0 spreads the legs."""
    pose = np.zeros(63)
    _set_z(pose, L_SHOULDER, shoulder)
    _set_z(pose, R_SHOULDER, -shoulder)
    _set_z(pose, L_HIP, hip)
    _set_z(pose, R_HIP, -hip)
    return pose


def a_pose() -> np.ndarray:
    """The authors' A-pose: shoulders z = -pi/4 (left) / +pi/4 (right), hips z = +-pi/30."""
    return canonical_pose(-PI / 4, PI / 30)


def t_pose() -> np.ndarray:
    """The model's rest pose (all zeros)."""
    return np.zeros(63)


def y_pose() -> np.ndarray:
    """Arms raised 45 degrees above horizontal, legs as in the A-pose."""
    return canonical_pose(PI / 4, PI / 30)


def canonical_variant(rng: np.random.Generator) -> np.ndarray:
    """Random canonical variant: shoulder angle U(-pi/4, pi/4), hip angle U(pi/30, pi/4),
    applied symmetrically (the authors' ranges)."""
    return canonical_pose(rng.uniform(-PI / 4, PI / 4), rng.uniform(PI / 30, PI / 4))


# --- hands and expressions ----------------------------------------------------------------------

def random_hand_pose(rng: np.random.Generator, components: np.ndarray, mean: np.ndarray,
                     num_coeffs: int = 12, flat_hand_mean: bool = False) -> np.ndarray:
    """Full 45-dim hand pose from `num_coeffs` PCA coefficients ~ N(0,1):
    coeffs @ components[:num_coeffs] + mean (the mean is dropped with flat_hand_mean, as in smplx)."""
    components = np.asarray(components, dtype=np.float64)
    if components.ndim != 2 or components.shape[1] != 45 or components.shape[0] < num_coeffs:
        raise PoseError(f"hand PCA components have shape {components.shape}, expected (>={num_coeffs}, 45)")
    pose = rng.standard_normal(num_coeffs) @ components[:num_coeffs]
    return pose if flat_hand_mean else pose + np.asarray(mean, dtype=np.float64).reshape(45)


def random_hand_poses(rng: np.random.Generator, body, num_coeffs: int = 12,
                      flat_hand_mean: bool = False) -> Tuple[np.ndarray, np.ndarray]:
    """(left, right) from a body model's `hands_components` / `hands_mean` ({"left", "right"}); a body
    whose hand PCA was derived (`body.hand_pca`, the free body's) has each draw clipped to that PCA's
    joint limits (N(0, 1) on the minor components reaches past the poses they were fitted on)."""
    derived = getattr(body, "hand_pca", None)
    out = []
    for s in ("left", "right"):
        pose = random_hand_pose(rng, body.hands_components[s], body.hands_mean[s], num_coeffs, flat_hand_mean)
        out.append(pose if derived is None or flat_hand_mean else derived[s].clip(pose))
    return tuple(out)


def random_expression(rng: np.random.Generator, num_expression: int) -> np.ndarray:
    return rng.standard_normal(num_expression)


# --- random body poses without VPoser: per-joint limits -----------------------------------------

# Per-axis limits in radians, (low, high) for x, y, z, for the centre and left joints; right joints
# mirror the left ones. Signs (T-pose rest, axes above): on a leg +x swings it back and -x forward,
# +x bends a knee, +x points the toes down; on the spine and neck +x bends forward; on the left arm
# +z raises it, -y swings it forward, -y bends the left elbow; on the left wrist -z bends the hand
# down. The ranges are comfortable ranges of motion (roughly those of clinical goniometry tables),
# narrowed for joints the SMPL-X chain splits in three (spine) or two (neck + head).
_LIMITS_LEFT_AND_CENTRE = {
    "left_hip": ((-1.8, 0.4), (-0.5, 0.6), (-0.3, 0.8)),
    "spine1": ((-0.25, 0.5), (-0.3, 0.3), (-0.25, 0.25)),
    "left_knee": ((0.0, 2.2), (-0.05, 0.05), (-0.05, 0.05)),
    "spine2": ((-0.2, 0.4), (-0.3, 0.3), (-0.2, 0.2)),
    "left_ankle": ((-0.4, 0.7), (-0.3, 0.3), (-0.3, 0.3)),
    "spine3": ((-0.2, 0.3), (-0.3, 0.3), (-0.2, 0.2)),
    "left_foot": ((-0.4, 0.4), (-0.05, 0.05), (-0.05, 0.05)),
    "neck": ((-0.4, 0.6), (-0.7, 0.7), (-0.35, 0.35)),
    "left_collar": ((-0.2, 0.2), (-0.3, 0.3), (-0.2, 0.4)),
    "head": ((-0.3, 0.4), (-0.5, 0.5), (-0.3, 0.3)),
    "left_shoulder": ((-0.8, 0.8), (-1.5, 0.6), (-1.4, 1.2)),
    "left_elbow": ((-0.3, 0.3), (-2.4, 0.0), (-0.1, 0.1)),
    "left_wrist": ((-0.8, 0.8), (-0.4, 0.4), (-1.0, 0.8)),
}


def _mirror(limits):
    (x, (ylo, yhi), (zlo, zhi)) = limits
    return (x, (-yhi, -ylo), (-zhi, -zlo))


def body_pose_limits() -> np.ndarray:
    """(21, 3, 2) low/high per body_pose joint and axis, radians."""
    out = np.zeros((NUM_BODY, 3, 2))
    for slot, name in enumerate(smplx_tables.SMPLX_JOINT_NAMES[1:1 + NUM_BODY]):
        if name in _LIMITS_LEFT_AND_CENTRE:
            lim = _LIMITS_LEFT_AND_CENTRE[name]
        else:
            lim = _mirror(_LIMITS_LEFT_AND_CENTRE[name.replace("right_", "left_")])
        out[slot] = np.array(lim)
    return out


@dataclass
class JointLimitSampler:
    """Random body poses within per-joint limits (the fallback when no VPoser is given).

    Each axis angle independently: pick the negative or positive side of its range with
    probability proportional to the side's length, then a magnitude limit * U^rest_bias.
    rest_bias > 1 leans towards the rest pose (1.5: mean |angle| is 40% of the limit, not 50%),
    and every angle stays inside its range. Joints are independent, so combinations are less
    natural than VPoser's; `scale` < 1 narrows every range.
    """

    rest_bias: float = 1.5
    scale: float = 1.0

    def __post_init__(self):
        self.limits = body_pose_limits() * self.scale

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        lo, hi = self.limits[..., 0], self.limits[..., 1]
        neg, pos = np.maximum(-lo, 0.0), np.maximum(hi, 0.0)
        side_pos = rng.uniform(size=lo.shape) * (neg + pos) < pos
        mag = rng.uniform(size=lo.shape) ** self.rest_bias
        angle = np.where(side_pos, pos * mag, -neg * mag)
        # A range that does not contain 0 (none above) would be sampled uniformly instead.
        straddles = (lo <= 0) & (hi >= 0)
        angle = np.where(straddles, angle, lo + (hi - lo) * rng.uniform(size=lo.shape))
        return angle.reshape(63)


# --- VPoser v2 (optional, user-supplied) --------------------------------------------------------

VPOSER_HINT = ("VPoser v2 (V02_05) from https://smpl-x.is.tue.mpg.de (downloads, VPoser v2.0, "
               "registration): unpack it so the folder holds V02_05.yaml (optional) and snapshots/*.ckpt")


class VPoserSampler:
    """Random body poses from VPoser v2's decoder: z ~ N(0, I_32) -> 21 rotations -> axis-angle.

    Reads the human_body_prior training checkpoint (`snapshots/*.ckpt`, a PyTorch Lightning file
    whose state_dict holds vp_model.decoder_net.{0,3,5}.{weight,bias}) and runs the decoder with
    plain torch (Linear 32->512, LeakyReLU, Dropout (off), Linear 512->512, LeakyReLU,
    Linear 512->126, then each 6-number pair of columns Gram-Schmidt-ed into a rotation), so
    human_body_prior itself is not needed. Not checked against the real weights here (they need a
    registration): compare with human_body_prior's `sample_poses` once when you have them.
    """

    LATENT = 32

    def __init__(self, folder, device="cpu"):
        try:
            import torch
        except ImportError:  # pragma: no cover - the train extra always has torch
            raise PoseError("VPoser needs torch (pip install 'dwg[train]')") from None
        folder = Path(folder).expanduser()
        ckpts = sorted(folder.glob("snapshots/*.ckpt")) + sorted(folder.glob("*.ckpt"))
        if not ckpts:
            raise PoseError(f"{folder}: no VPoser checkpoint (snapshots/*.ckpt); expected {VPOSER_HINT}")
        path = ckpts[-1]
        from dwg.train.checkpoint import safe_torch_load

        # Lightning pickles its hyper-parameters, so a raw VPoser .ckpt may need code to load: it is
        # refused; keeping its state_dict (torch.save({"state_dict": ckpt["state_dict"]})) fixes that.
        ckpt = safe_torch_load(path, field="VPoser checkpoint", error=PoseError,
                               fix="re-save only its state_dict with torch.save")
        state = ckpt.get("state_dict", ckpt) if isinstance(ckpt, dict) else {}
        layers = []
        for i in (0, 3, 5):
            keys = [f"{pre}decoder_net.{i}.{p}" for pre in ("vp_model.", "") for p in ("weight", "bias")]
            found = [k for k in keys if k in state]
            if len(found) != 2:
                raise PoseError(f"{path}: no decoder_net.{i}.weight/bias in the checkpoint's state_dict; "
                                f"expected {VPOSER_HINT}")
            layers.append(tuple(state[k].float().to(device) for k in found))
        (w0, _), (_, _), (w2, _) = layers
        if w0.shape[1] != self.LATENT or w2.shape[0] != NUM_BODY * 6:
            raise PoseError(f"{path}: decoder shapes {tuple(w0.shape)} / {tuple(w2.shape)}, expected "
                            f"(512, {self.LATENT}) / ({NUM_BODY * 6}, 512) for VPoser v2")
        self.layers, self.device = layers, device

    def decode(self, z: np.ndarray) -> np.ndarray:
        """z (N,32) -> body poses (N,63)."""
        import torch
        import torch.nn.functional as F

        with torch.no_grad():
            h = torch.as_tensor(np.asarray(z), dtype=torch.float32, device=self.device)
            (w0, b0), (w1, b1), (w2, b2) = self.layers
            h = F.leaky_relu(F.linear(h, w0, b0), 0.01)
            h = F.leaky_relu(F.linear(h, w1, b1), 0.01)
            six = F.linear(h, w2, b2).reshape(-1, 3, 2).double().cpu().numpy()
        return matrix_to_axis_angle(six_d_to_matrix(six)).reshape(-1, 63)

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        return self.decode(rng.standard_normal((1, self.LATENT)))[0]


def body_pose_sampler(vposer_dir=None, device="cpu"):
    """VPoserSampler when a folder is given, else the JointLimitSampler fallback."""
    return VPoserSampler(vposer_dir, device) if vposer_dir else JointLimitSampler()


# --- Stage II curriculum ------------------------------------------------------------------------

@dataclass
class Curriculum:
    """The authors' Stage II curriculum: `stage_steps` steps of the A-pose, then as many of random canonical variants,
    then random poses: with p_canonical a canonical variant, else a body pose from `body_sampler`;
    in this last phase hands are 12 PCA coefficients ~ N(0,1) and expression ~ N(0,1) whichever
    body pose was drawn. Earlier phases keep the hand mean pose and a neutral face."""

    stage_steps: int = 5000
    p_canonical: float = 0.5
    num_hand_coeffs: int = 12


def curriculum_pose(step: int, rng: np.random.Generator, body=None, num_expression: int = 10,
                    body_sampler=None, schedule: Curriculum = Curriculum()) -> PoseSample:
    """The pose for Stage II training step `step` (0-based). `body` supplies hands_components /
    hands_mean (a BodyModel); without it hands stay flat. `body_sampler` has `.sample(rng)`
    (default: JointLimitSampler)."""
    sample = PoseSample(expression=np.zeros(num_expression))
    if body is not None:
        sample.left_hand_pose = body.hands_mean["left"].copy()
        sample.right_hand_pose = body.hands_mean["right"].copy()
    if step < schedule.stage_steps:
        sample.body_pose = a_pose()
        return sample
    if step < 2 * schedule.stage_steps:
        sample.body_pose = canonical_variant(rng)
        return sample
    if rng.uniform() < schedule.p_canonical:
        sample.body_pose = canonical_variant(rng)
    else:
        sample.body_pose = np.asarray((body_sampler or JointLimitSampler()).sample(rng), dtype=np.float64)
    if body is not None:
        sample.left_hand_pose, sample.right_hand_pose = random_hand_poses(rng, body, schedule.num_hand_coeffs)
    sample.expression = random_expression(rng, num_expression)
    return sample

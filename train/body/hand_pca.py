"""A hand pose PCA for a body whose file has none (the free body ships identity components, zero mean).

Stage II draws random hands as 12 PCA coefficients ~ N(0, 1) (the paper's curriculum); with identity
components 12 coefficients would only turn the first four finger joints. This module derives a real
PCA, deterministically, from anatomically plausible hand poses of the body's own skeleton:

- Per finger joint a frame from the rest skeleton: ``flex`` = bone x palm normal (a positive angle
  curls the bone towards the palm; the thumb curls towards the palm and the little finger), ``spread``
  (the in-palm sideways axis, used by the knuckles and the thumb's base) and the bone axis (twist,
  never used). SMPL-X's rest is a T-pose with the palms down, which fixes the normal's sign.
- Limits (radians, ``HAND_LIMITS``) per joint kind: comfortable ranges of motion (clinical
  goniometry, narrowed), flexion and spread.
- Samples: one grip level per hand (Beta(1.5, 2.5), mostly relaxed), each finger's curl correlated
  with it, the middle and distal joints coupled to their finger's curl (DIP about 2/3 of PIP, as
  the tendons couple them), the knuckles' spread shrinking as the fingers curl; every angle clipped
  to its limits; axis-angle per joint = flex angle * flex axis + spread angle * spread axis.
- PCA of ``NUM_SAMPLES`` samples (fixed seed): the mean, and the top ``NUM_COMPONENTS`` orthonormal
  components (rows, sign fixed so each row's largest entry is positive).

``HandPCA.clip`` maps any hand pose back into the limits (per joint: flex and spread clipped,
twist dropped); the Stage II sampler applies it to its N(0, 1) draws, whose minor components
spread beyond the plausible poses they were fitted on.

Shapes: 45 = 15 joints x 3 in SMPL-X hand order (index1..3, middle1..3, pinky1..3, ring1..3,
thumb1..3); frames (15, 3, 3) rows flex, spread, twist.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dwg.runtime.smplx_tables import SMPLX_JOINT_NAMES, SMPLX_PARENTS

FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # SMPL-X's hand joint order
NUM_COMPONENTS = 12
NUM_SAMPLES = 20000
SEED = 0
# (flex low, flex high), (spread low, spread high) per joint: knuckle (1), middle (2), distal (3).
HAND_LIMITS = {
    "finger": (((-0.15, 1.40), (-0.25, 0.25)), ((0.0, 1.60), (0.0, 0.0)), ((0.0, 1.10), (0.0, 0.0))),
    "thumb": (((-0.30, 0.70), (-0.35, 0.60)), ((0.0, 0.80), (0.0, 0.0)), ((-0.20, 1.20), (0.0, 0.0))),
}
# Which way each knuckle fans out when the hand spreads (the middle finger stays).
_FAN = {"index": 1.0, "middle": 0.0, "ring": -0.6, "pinky": -1.0}


def hand_joint_ids(side: str) -> np.ndarray:
    """The 15 SMPL-X joint ids of a hand in hand-pose order."""
    return np.array([SMPLX_JOINT_NAMES.index(f"{side}_{f}{k}") for f in FINGERS for k in (1, 2, 3)])


def limits_table() -> np.ndarray:
    """(15, 2, 2): per joint (flex, spread) x (low, high)."""
    return np.array([HAND_LIMITS["thumb" if f == "thumb" else "finger"][k] for f in FINGERS for k in range(3)])


def hand_frames(rest_joints: np.ndarray, side: str) -> np.ndarray:
    """Per-joint frames (15, 3, 3) (rows flex, spread, twist) from the zero-pose joints (55, 3)."""
    J = np.asarray(rest_joints, np.float64)
    ids = hand_joint_ids(side)
    wrist = J[SMPLX_PARENTS[ids[0]]]
    unit = lambda v: v / np.linalg.norm(v)  # noqa: E731
    index1, pinky1 = J[SMPLX_JOINT_NAMES.index(f"{side}_index1")], J[SMPLX_JOINT_NAMES.index(f"{side}_pinky1")]
    normal = unit(np.cross(index1 - wrist, pinky1 - wrist))
    if normal[1] > 0:  # the palm faces down (-y) at SMPL-X's rest
        normal = -normal
    across = unit(pinky1 - index1)
    frames = np.zeros((15, 3, 3))
    for i, j in enumerate(ids):
        k = i % 3
        bone = J[j + 1] - J[j] if k < 2 else J[j] - J[j - 1]  # the distal joint keeps its parent bone's axis
        bone = unit(bone)
        towards = unit(normal + across) if FINGERS[i // 3] == "thumb" else normal
        flex = unit(np.cross(bone, towards))
        spread = unit(towards - (towards @ flex) * flex)
        frames[i] = np.stack([flex, spread, np.cross(flex, spread)])
    return frames


def sample_plausible_hands(rng: np.random.Generator, frames: np.ndarray, n: int) -> np.ndarray:
    """(n, 45) hand poses within ``limits_table()`` (see the module docstring for the recipe)."""
    lim = limits_table()
    lerp = lambda k, t: lim[k, 0, 0] + np.clip(t, 0.0, 1.0) * (lim[k, 0, 1] - lim[k, 0, 0])  # noqa: E731
    grip = rng.beta(1.5, 2.5, n)
    spread = rng.uniform(0.0, 1.0, n)
    angles = np.zeros((n, 15, 2))
    for f, name in enumerate(FINGERS):
        k = 3 * f
        curl = np.clip(grip + 0.2 * rng.standard_normal(n), 0.0, 1.0)
        angles[:, k, 0] = lerp(k, curl + 0.12 * rng.standard_normal(n))
        angles[:, k + 1, 0] = lerp(k + 1, curl + 0.08 * rng.standard_normal(n))
        if name == "thumb":
            angles[:, k + 2, 0] = lerp(k + 2, curl + 0.1 * rng.standard_normal(n))
        else:  # the distal joint follows the middle one (about 2/3 of its angle)
            angles[:, k + 2, 0] = (2 / 3) * angles[:, k + 1, 0] + 0.08 * rng.standard_normal(n)
        if name == "thumb":
            angles[:, k, 1] = lim[k, 1, 0] + rng.uniform(0.0, 1.0, n) * (lim[k, 1, 1] - lim[k, 1, 0])
        else:
            angles[:, k, 1] = _FAN[name] * lim[k, 1, 1] * spread * (1.0 - curl) + 0.04 * rng.standard_normal(n)
    angles = np.clip(angles, lim[None, :, :, 0], lim[None, :, :, 1])
    return np.einsum("njc,jcd->njd", angles, frames[:, :2]).reshape(n, 45)


@dataclass(frozen=True)
class HandPCA:
    """One hand's PCA: components (NUM_COMPONENTS, 45) orthonormal rows, mean (45,), and the frames
    (15, 3, 3) and limits (15, 2, 2) its samples respect."""

    components: np.ndarray
    mean: np.ndarray
    frames: np.ndarray
    limits: np.ndarray

    def angles(self, pose: np.ndarray) -> np.ndarray:
        """(..., 45) -> (..., 15, 3) per-joint (flex, spread, twist) coordinates."""
        return np.einsum("...jd,jcd->...jc", np.asarray(pose, np.float64).reshape(pose.shape[:-1] + (15, 3)),
                         self.frames)

    def clip(self, pose: np.ndarray) -> np.ndarray:
        """A hand pose (..., 45) with each joint's flex and spread clipped to the limits and no twist."""
        a = self.angles(pose)[..., :2]
        a = np.clip(a, self.limits[:, :, 0], self.limits[:, :, 1])
        return np.einsum("...jc,jcd->...jd", a, self.frames[:, :2]).reshape(np.shape(pose))


def derive_hand_pca(rest_joints: np.ndarray, side: str, num_components: int = NUM_COMPONENTS,
                    num_samples: int = NUM_SAMPLES, seed: int = SEED) -> HandPCA:
    """The PCA of plausible poses of one hand (``side`` "left" or "right") of a skeleton (55, 3)."""
    frames = hand_frames(rest_joints, side)
    X = sample_plausible_hands(np.random.default_rng(seed), frames, num_samples)
    mean = X.mean(0)
    _, _, vt = np.linalg.svd(X - mean, full_matrices=False)
    comps = vt[:num_components]
    comps *= np.sign(comps[np.arange(len(comps)), np.abs(comps).argmax(1)])[:, None]
    return HandPCA(components=comps, mean=mean, frames=frames, limits=limits_table())


def has_identity_pca(components: np.ndarray, mean: np.ndarray) -> bool:
    """Whether a file's hand PCA is the identity with zero mean (no PCA at all: the free body's)."""
    c = np.asarray(components)
    return c.shape == (45, 45) and np.array_equal(c, np.eye(45)) and not np.asarray(mean).any()

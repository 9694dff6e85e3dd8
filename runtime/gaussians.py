"""A static cloud of 3D Gaussians (a 3DGS scene) and the similarity transforms that place one.

    from dwg.runtime.ply import read_ply
    cloud = read_ply("scene.ply").transformed(rotation=UP_ROTATIONS["-y"], scale=0.5)

A rotation R turns every part of a Gaussian: means R p, orientations q_R q, and the view-dependent
colour, whose spherical harmonics must be re-expanded so that the rotated Gaussian shows along R d
the colour it showed along d: c'(d) = c(R^T d). Each SH band l is closed under rotation, so the new
coefficients of a band are a (2l+1) x (2l+1) matrix (the real Wigner D matrix of R) times the old;
:func:`sh_rotation` finds it for any rotation by fitting the band's basis at sample directions
(exact: the fit has no residual). For the axis flips a COLMAP frame needs (180 deg about X) the
matrices are diagonal with the signs of the band's parity.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from dwg.runtime.rotations import quat_from_rotmat
from dwg.runtime.splat import eval_sh


@dataclass
class GaussianCloud:
    """N static Gaussians: means (N, 3), quats (N, 4) wxyz unit, scales (N, 3) linear,
    opacities (N,) in [0, 1], sh (N, K, 3) with K = (sh_degree + 1)^2 (DC first, Inria's order)."""

    means: np.ndarray
    quats: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    sh: np.ndarray

    @property
    def sh_degree(self) -> int:
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def transformed(self, rotation=None, scale: float = 1.0, translation=None) -> "GaussianCloud":
        """The cloud under x -> scale * rotation @ x + translation (rotation (3, 3) proper)."""
        R = np.eye(3) if rotation is None else check_rotation(rotation)
        t = np.zeros(3) if translation is None else np.asarray(translation, np.float64).reshape(3)
        means = (float(scale) * (self.means.astype(np.float64) @ R.T) + t).astype(np.float32)
        return replace(self, means=means, quats=rotate_quats(self.quats, R),
                       scales=(self.scales * np.float32(scale)).astype(np.float32),
                       sh=rotate_sh(self.sh, R))


def check_rotation(R) -> np.ndarray:
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"rotation: {R.tolist()} is not a proper rotation matrix (orthonormal, det +1)")
    return R


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a b of wxyz quaternions (broadcasting): the rotation b, then a."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def rotate_quats(quats: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Orientations q -> q_R q (float32)."""
    qR = quat_from_rotmat(np.asarray(R, np.float64)).astype(np.float32)
    return quat_multiply(qR, np.asarray(quats, np.float32)).astype(np.float32)


def sh_basis(dirs: np.ndarray, degree: int) -> np.ndarray:
    """(D, (degree + 1)^2) real SH basis values at unit ``dirs`` (D, 3), the splatter's basis."""
    K = (degree + 1) ** 2
    eye = np.broadcast_to(np.eye(K)[None, :, :, None], (dirs.shape[0], K, K, 1))
    # eval_sh sums coefficient k times Y_k: one-hot coefficients (in the colour slot) read Y_k out.
    return np.stack([eval_sh(np.ascontiguousarray(eye[:, :, k]), dirs, degree)[:, 0] for k in range(K)], 1)


def sh_rotation(R, degree: int) -> np.ndarray:
    """(K, K) block-diagonal matrix M with c' = M c for the SH coefficients of a Gaussian rotated by R."""
    R = check_rotation(R)
    K = (degree + 1) ** 2
    M = np.zeros((K, K))
    M[0, 0] = 1.0
    rng = np.random.default_rng(0)
    d = rng.normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    Y, Yr = sh_basis(d, degree), sh_basis(d @ R, degree)  # rows: Y(d) and Y(R^T d)
    for l in range(1, degree + 1):
        s = slice(l * l, (l + 1) ** 2)
        # Y_l(R^T d) = Y_l(d) A  =>  sum c'_k Y_k(d) = sum c_k Y_k(R^T d) with c' = A c.
        M[s, s] = np.linalg.lstsq(Y[:, s], Yr[:, s], rcond=None)[0]
    return M


def rotate_sh(sh: np.ndarray, R) -> np.ndarray:
    """SH coefficients (N, K, 3) of Gaussians rotated by R (float32); degree 0 is unchanged."""
    sh = np.asarray(sh, np.float32)
    degree = int(round(np.sqrt(sh.shape[1]))) - 1
    if degree == 0:
        return sh.copy()
    M = sh_rotation(R, degree).astype(np.float32)
    return np.einsum("ij,njc->nic", M, sh).astype(np.float32)


def pad_sh(sh: np.ndarray, degree: int) -> np.ndarray:
    """(N, K, 3) SH padded with zero coefficients (or cut) to ``degree``: a degree-0 avatar next to a
    degree-3 scene gets zeros for the higher bands, so its colour stays view-independent."""
    K = (degree + 1) ** 2
    out = np.zeros((sh.shape[0], K, 3), np.float32)
    k = min(K, sh.shape[1])
    out[:, :k] = sh[:, :k]
    return out

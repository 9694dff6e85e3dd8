"""Conventions and constants shared by the CPU splatter (``dwg.runtime.splat``) and the torch
rasteriser (``dwg.train.render``), so the twins cannot drift apart.

They are those of the Inria 3D Gaussian Splatting rasteriser (Kerbl et al. 2023,
``diff-gaussian-rasterization``), the one the paper's authors trained with:

- ``means`` (N, 3) world positions; ``quats`` (N, 4) wxyz, normalised here; ``scales`` (N, 3)
  linear standard deviations; ``opacities`` (N,) in [0, 1]; ``colors`` (N, 3) RGB, or (N, K, 3)
  spherical-harmonic coefficients (DC first, K = (d + 1)^2, Inria's basis order) evaluated along
  the unit direction from the camera centre to the mean, colour = max(0, 0.5 + SH).
- ``viewmat`` (4, 4) world -> camera, OpenCV axes (x right, y down, z forward); ``K`` (3, 3).
  Pixel (row i, column j) is evaluated at its centre (j + 0.5, i + 0.5); the mean projects to
  (fx x / z + cx, fy y / z + cy).
- 3D covariance R S S^T R^T; 2D covariance J W Sigma W^T J^T + 0.3 I, with the EWA Jacobian
  evaluated at x/z, y/z clamped to +-1.3 tan(fov/2) (tan(fovx/2) = W / (2 fx)). Gaussians with
  camera z <= 0.2 (compared in float64) or a singular 2D covariance are culled (radius 0).
- Screen radius ceil(3 sqrt(lambda_max)) with lambda_max = mid + sqrt(max(0.1, mid^2 - det))
  (Inria's guard); a Gaussian is binned into every 16x16 tile that Inria's ``getRect`` gives for
  that radius, and inside a tile it is evaluated at every pixel (so binning is part of the image).
- alpha = min(0.99, o exp(-0.5 d^T Sigma'^-1 d)); splats with alpha < 1/255 are skipped; front to
  back in camera-z order (stable: ties keep input order); a pixel stops before the splat that would
  take its transmittance T below 1e-4.
- RGB = sum c_i a_i T_i + T_final * background; A = 1 - T_final; depth = sum z_i a_i T_i (the
  alpha-weighted camera z, not normalised: divide by A for the expected depth).

Spherical-harmonic constants and basis order are Inria's (and gsplat's).
"""
from __future__ import annotations

import numpy as np

TILE = 16
BLUR = 0.3
NEAR = 0.2
ALPHA_MAX = 0.99
ALPHA_MIN = 1.0 / 255.0
T_MIN = 1e-4
FOV_CLAMP = 1.3

SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
         -0.4570457994644658, 1.445305721320277, -0.5900435899266435)


def eval_sh(coeffs: np.ndarray, dirs: np.ndarray, degree: int) -> np.ndarray:
    """Real SH of ``degree`` (0..3) at unit ``dirs`` (N, 3): sum_k coeffs[:, k] Y_k, (N, 3).

    Basis order and signs are Inria's (and gsplat's); ``coeffs`` (N, K, 3) with K >= (degree+1)^2.
    """
    out = SH_C0 * coeffs[:, 0]
    if degree < 1:
        return out
    x, y, z = (dirs[:, i:i + 1] for i in range(3))
    out = out - SH_C1 * y * coeffs[:, 1] + SH_C1 * z * coeffs[:, 2] - SH_C1 * x * coeffs[:, 3]
    if degree < 2:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (out + SH_C2[0] * xy * coeffs[:, 4] + SH_C2[1] * yz * coeffs[:, 5]
           + SH_C2[2] * (2 * zz - xx - yy) * coeffs[:, 6] + SH_C2[3] * xz * coeffs[:, 7]
           + SH_C2[4] * (xx - yy) * coeffs[:, 8])
    if degree < 3:
        return out
    return (out + SH_C3[0] * y * (3 * xx - yy) * coeffs[:, 9] + SH_C3[1] * xy * z * coeffs[:, 10]
            + SH_C3[2] * y * (4 * zz - xx - yy) * coeffs[:, 11]
            + SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * coeffs[:, 12]
            + SH_C3[4] * x * (4 * zz - xx - yy) * coeffs[:, 13] + SH_C3[5] * z * (xx - yy) * coeffs[:, 14]
            + SH_C3[6] * x * (xx - 3 * yy) * coeffs[:, 15])

"""SO(3) in torch: exp/log, quaternions (XYZW), the 6D representation, uniform sampling.

All functions take and return tensors with leading ``...`` batch dims and keep dtype and device.
"""

from __future__ import annotations

import roma
import torch

# Below this angle [rad] the trigonometric coefficients are evaluated by their Taylor series.
# At 0.1 rad the first dropped term is below 3e-11 (relative), far under float64's 1e-9 target,
# while direct evaluation above it loses at most ~1e-13 to cancellation.
SMALL_ANGLE = 0.1


def hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix ``[omega]_x``. Shape ``(..., 3) -> (..., 3, 3)``."""
    x, y, z = omega.unbind(-1)
    zero = torch.zeros_like(x)
    rows = (zero, -z, y, z, zero, -x, -y, x, zero)
    return torch.stack(rows, dim=-1).reshape(*omega.shape[:-1], 3, 3)


def vee(W: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` (antisymmetric part). Shape ``(..., 3, 3) -> (..., 3)``."""
    return 0.5 * torch.stack(
        (W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]), dim=-1
    )


def angle_sq_and_safe(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return ``theta^2 = |omega|^2``, a mask of small angles, and ``theta`` with small entries set to 1.

    The "safe" angle keeps both branches of ``torch.where`` finite, so gradients stay finite too;
    series in ``theta^2`` need no square root at all.
    """
    theta_sq = (omega * omega).sum(-1)
    small = theta_sq < SMALL_ANGLE**2
    theta_safe = torch.where(small, torch.ones_like(theta_sq), theta_sq).sqrt()
    return theta_sq, small, theta_safe


def exp_coefficients(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Coefficients ``a = sin(t)/t``, ``b = (1-cos t)/t^2`` of ``exp(hat(w)) = I + a W + b W^2``
    for ``t = |omega|``. Shape ``(..., 3) -> 2 x (...)``. Series are used for small angles."""
    t2, small, t = angle_sq_and_safe(omega)
    return _a_b(t2, small, t)


def _a_b(t2: torch.Tensor, small: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    a_series = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42))
    b_series = 0.5 * (1 - t2 / 12 * (1 - t2 / 30 * (1 - t2 / 56)))
    # 1 - cos t = 2 sin^2(t/2) avoids cancellation for moderate angles.
    half_sin = torch.sin(0.5 * t)
    a = torch.where(small, a_series, torch.sin(t) / t)
    b = torch.where(small, b_series, 2 * half_sin * half_sin / (t * t))
    return a, b


def rodrigues_coefficients(omega: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Coefficients ``a = sin(t)/t``, ``b = (1-cos t)/t^2``, ``c = (t - sin t)/t^3`` for ``t = |omega|``.

    ``exp(hat(w)) = I + a W + b W^2`` and the SE(3) left Jacobian is ``V = I + b W + c W^2``.
    Shape ``(..., 3) -> 3 x (...)``. Series are used for small angles (no 0/0, exact gradients).
    """
    t2, small, t = angle_sq_and_safe(omega)
    a, b = _a_b(t2, small, t)
    c_series = (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72))) / 6
    c = torch.where(small, c_series, (t - torch.sin(t)) / (t * t * t))
    return a, b, c


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rotation vector -> rotation matrix (Rodrigues). Shape ``(..., 3) -> (..., 3, 3)``."""
    a, b = exp_coefficients(omega)
    W = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device).expand(W.shape)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> rotation vector with angle in ``[0, pi]``. Shape ``(..., 3, 3) -> (..., 3)``.

    Goes through the unit quaternion (Shepperd/Markley selection of the best-conditioned
    component), then ``2 atan2(|v|, w)``: accurate near 0 and near pi, unlike ``acos((tr-1)/2)``.
    At exactly pi the sign of the axis is arbitrary (both are valid logarithms).
    """
    out: torch.Tensor = roma.unitquat_to_rotvec(roma.rotmat_to_unitquat(R))
    return out


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle [rad] in ``[0, pi]`` of ``R``. Shape ``(..., 3, 3) -> (...)``.

    ``atan2(sin, cos)`` with ``sin = |vee(R - R^T)|/2`` and ``cos = (tr R - 1)/2`` is accurate
    over the whole range, where ``acos`` alone loses half the digits near 0 and near pi.
    """
    s = torch.linalg.vector_norm(vee(R), dim=-1)
    c = 0.5 * (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1)
    return torch.atan2(s, c)


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrix -> unit quaternion XYZW. Shape ``(..., 3, 3) -> (..., 4)``."""
    out: torch.Tensor = roma.rotmat_to_unitquat(R)
    return out


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion XYZW -> rotation matrix (``q`` is normalised first). ``(..., 4) -> (..., 3, 3)``."""
    out: torch.Tensor = roma.unitquat_to_rotmat(q / torch.linalg.vector_norm(q, dim=-1, keepdim=True))
    return out


def quat_xyzw_to_wxyz(q: torch.Tensor) -> torch.Tensor:
    """Reorder a quaternion from XYZW (comok) to WXYZ (MuJoCo). Shape ``(..., 4)``."""
    return q[..., [3, 0, 1, 2]]


def quat_wxyz_to_xyzw(q: torch.Tensor) -> torch.Tensor:
    """Reorder a quaternion from WXYZ (MuJoCo) to XYZW (comok). Shape ``(..., 4)``."""
    return q[..., [1, 2, 3, 0]]


def rotmat_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """First two columns of ``R``, concatenated. Shape ``(..., 3, 3) -> (..., 6)``."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def rot6d_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """6D representation -> rotation by Gram-Schmidt (any non-degenerate input). ``(..., 6) -> (..., 3, 3)``.

    The columns are ``b1 = a1 / |a1|``, ``b2`` the unit part of ``a2`` normal to ``b1``, ``b3 = b1 x
    b2``, each from ``(..., 3)`` slices: on small batches (the sampler's 192 poses) a third of the
    time of a general Gram-Schmidt over stacked columns."""
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    b2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = b2 / torch.linalg.vector_norm(b2, dim=-1, keepdim=True)
    return torch.stack((b1, b2, torch.linalg.cross(b1, b2, dim=-1)), dim=-1)


def orthonormalize(M: torch.Tensor) -> torch.Tensor:
    """Closest rotation to a 3x3 matrix in Frobenius norm (special Procrustes). ``(..., 3, 3)``."""
    out: torch.Tensor = roma.special_procrustes(M)
    return out


def random_rotation(
    *shape: int,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Rotations uniform (Haar) on SO(3). Shape ``(*shape, 3, 3)``.

    A normalised 4D standard Gaussian is uniform on the unit quaternion sphere, which double
    covers SO(3) uniformly. Pass a seeded ``generator`` for reproducibility.
    """
    q = torch.randn(*shape, 4, generator=generator, dtype=dtype, device=device)
    return quat_to_rotmat(q)

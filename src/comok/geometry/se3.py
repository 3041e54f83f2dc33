"""SE(3) in torch: exp/log between R^6 and 4x4 transforms, composition, inverse, distances, sampling.

Tangent vectors are ``xi = (rho, omega)`` (translation part first). With ``W = hat(omega)`` and
``theta = |omega|``::

    exp(xi) = [[R, V rho], [0, 1]],  R = I + a W + b W^2,  V = I + b W + c W^2
    log(T)  = (V^-1 t, omega),       V^-1 = I - W/2 + d W^2,  d = (1 - a / (2 b)) / theta^2

with ``a = sin(theta)/theta``, ``b = (1 - cos theta)/theta^2``, ``c = (theta - sin theta)/theta^3``.
Below :data:`~comok.geometry.so3.SMALL_ANGLE` every coefficient comes from its Taylor series in
``theta^2``, so there is no 0/0 at the identity; near ``theta = pi``, ``b -> 2/pi^2`` stays away
from 0, so ``d`` is well conditioned and the only care needed is in the rotation log itself
(see :func:`comok.geometry.so3.so3_log`).
"""

from __future__ import annotations

import torch

from comok.geometry.so3 import (
    angle_sq_and_safe,
    exp_coefficients,
    hat,
    random_rotation,
    rodrigues_coefficients,
    rotation_angle,
    so3_log,
)

__all__ = [
    "apply_transform",
    "compose",
    "exp",
    "geodesic_distance",
    "inverse",
    "log",
    "make_transform",
    "random_se3",
    "rotation_distance",
    "translation_distance",
]


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Assemble ``(..., 3, 3)`` rotations and ``(..., 3)`` translations [m] into ``(..., 4, 4)``."""
    R, t_col = torch.broadcast_tensors(R, t[..., None])  # type: ignore[no-untyped-call]
    top = torch.cat((R, t_col[..., :1]), dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1
    return torch.cat((top, bottom), dim=-2)


def exp(xi: torch.Tensor) -> torch.Tensor:
    """se(3) -> SE(3). Shape ``(..., 6) -> (..., 4, 4)``; ``xi = (rho [m], omega [rad])``."""
    rho, omega = xi[..., :3], xi[..., 3:]
    a, b, c = rodrigues_coefficients(omega)
    W = hat(omega)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a[..., None, None] * W + b[..., None, None] * W2
    V = eye + b[..., None, None] * W + c[..., None, None] * W2
    return make_transform(R, (V @ rho[..., None])[..., 0])


def log(T: torch.Tensor) -> torch.Tensor:
    """SE(3) -> se(3), rotation angle in ``[0, pi]``. Shape ``(..., 4, 4) -> (..., 6)``."""
    omega = so3_log(T[..., :3, :3])
    t = T[..., :3, 3]
    t2, small, theta = angle_sq_and_safe(omega)
    a, b = exp_coefficients(omega)
    d_series = 1 / 12 + t2 * (1 / 720 + t2 * (1 / 30240 + t2 / 1209600))
    d_direct = (1 - a / (2 * b)) / (theta * theta)
    d = torch.where(small, d_series, d_direct)
    W = hat(omega)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand(W.shape)
    V_inv = eye - 0.5 * W + d[..., None, None] * (W @ W)
    rho = (V_inv @ t[..., None])[..., 0]
    return torch.cat((rho, omega), dim=-1)


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms, ``[[R^T, -R^T t], [0, 1]]`` (exact, no matrix inversion)."""
    R_inv = T[..., :3, :3].transpose(-1, -2)
    return make_transform(R_inv, -(R_inv @ T[..., :3, 3:4])[..., 0])


def compose(*Ts: torch.Tensor) -> torch.Tensor:
    """``Ts[0] @ Ts[1] @ ...`` with broadcasting over batch dims."""
    if not Ts:
        raise ValueError("compose needs at least one transform")
    out = Ts[0]
    for T in Ts[1:]:
        out = out @ T
    return out


def apply_transform(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Transform points: ``T (..., 4, 4)`` applied to ``points (..., N, 3)`` -> ``(..., N, 3)``."""
    return points @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def translation_distance(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """Euclidean distance [m] between the origins of two frames. ``(..., 4, 4) x2 -> (...)``."""
    distance: torch.Tensor = torch.linalg.vector_norm(T1[..., :3, 3] - T2[..., :3, 3], dim=-1)
    return distance


def rotation_distance(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle [rad] in ``[0, pi]`` between two orientations. Works on 3x3 or 4x4 inputs."""
    R1, R2 = T1[..., :3, :3], T2[..., :3, :3]
    return rotation_angle(R1.transpose(-1, -2) @ R2)


def geodesic_distance(T1: torch.Tensor, T2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(translation [m], rotation [rad])`` distances; the two are kept apart on purpose (units)."""
    return translation_distance(T1, T2), rotation_distance(T1, T2)


def random_se3(
    *shape: int,
    translation_std: float = 1.0,
    generator: torch.Generator | None = None,
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Random poses: uniform rotation, Gaussian translation with ``translation_std`` [m] per axis.

    Shape ``(*shape, 4, 4)``; pass a seeded ``generator`` for reproducibility.
    """
    if translation_std < 0:
        raise ValueError(f"translation_std must be >= 0, got {translation_std}")
    R = random_rotation(*shape, generator=generator, dtype=dtype, device=device)
    t = translation_std * torch.randn(*shape, 3, generator=generator, dtype=dtype, device=device)
    return make_transform(R, t)

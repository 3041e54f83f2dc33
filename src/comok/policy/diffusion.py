"""Score matching on SE(3) pose tokens: noising, the regression target, and the sampler.

Every pose token (a stage's ``T_affordance`` or one frame of its ``T_action_seq``) is a pose
``T = (R, t)``. Noise acts on R^3 x SO(3), decoupled:

    t_s = t_0 + sigma_t(s) * n_t                 (world frame),   n_t ~ N(0, I_3)
    R_s = R_0 @ exp(sigma_r(s) * n_r)            (right / body),  n_r ~ N(0, I_3)

with one noise level ``s`` in (0, 1] per sample and the schedule ``sigma_t(s) = s * SIGMA_T_MAX``
(translations in normalised scene units, so the largest level covers the whole scene) and
``sigma_r(s) = s^p * SIGMA_R_MAX`` (rotation noise up to ~pi, where the noisy rotation is nearly
uniform; ``p`` = ``rotation_power``, 1 by default: with ``p < 1`` the rotation stays noisy while
the translation is already close, see ``docs/policy.md``). The decoupling keeps rotation noise
from swinging translations about the origin, which the SE(3) exponential would do.

The network regresses the *denoising vector* in the tangent space at the noisy pose, the step
that takes it back to the clean pose, normalised by the noise level::

    target = ((t_0 - t_s) / sigma_t,  log(R_s^T R_0) / sigma_r)   in R^6

which is ``-n`` while ``sigma_r |n_r| < pi`` and stays the true geodesic step beyond. The loss is
the mean squared error of that 6-vector (the ``1 / sigma^2`` weighting of denoising score
matching, absorbed into the normalisation), averaged over real (unpadded) tokens.

Sampling (:func:`sample`) is a deterministic-or-stochastic annealed reverse process on the group
(DDIM/EDM style): from the prior (uniform rotation, Gaussian translation with SIGMA_T_MAX), at
each level the network's vector gives a clean estimate ``x0 = x (+) sigma * v``; the next state
keeps the fraction ``sigma_next / sigma`` of the remaining step (plus fresh noise when ``eta > 0``)::

    x_next = x0 (+) (c * log(x0^-1 x) + sigma_next * eta' * z),  c = sqrt(sigma_next^2 - (eta' sigma_next)^2) / sigma

where ``(+)`` applies a tangent vector with the same decoupled convention. Ten to twenty network
evaluations per sample suffice, with no gradient through the network at sampling time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from comok.errors import InvalidInputError
from comok.geometry.so3 import random_rotation, so3_exp, so3_log
from comok.policy.config import PolicyConfig

SIGMA_T_MAX = 1.0  # [normalised scene units]
SIGMA_R_MAX = math.pi  # [rad]

Denoiser = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``f(T (..., 4, 4), s (...)) -> v (..., 6)``: the denoising vector at noise level ``s``."""

CleanEstimate = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``f(T (..., 4, 4), s (...)) -> T0 (..., 4, 4)``: the clean poses estimated at level ``s``,
``T (+) sigma(s) v`` (:func:`from_vectors`); what :func:`sample` steps from. A network that
estimates the clean rotation itself can give it directly
(:meth:`comok.policy.model.ComokPolicy.estimate`), which skips a log and an exp per step."""


@dataclass(frozen=True)
class NoiseSchedule:
    """Noise levels ``s`` in ``[s_min, 1]``; ``sigma_t = s * sigma_t_max``, ``sigma_r = s * sigma_r_max``."""

    s_min: float = 2e-3
    sigma_t_max: float = SIGMA_T_MAX
    sigma_r_max: float = SIGMA_R_MAX
    rotation_power: float = 1.0  # sigma_r = s ** rotation_power * sigma_r_max

    def __post_init__(self) -> None:
        if not 0 < self.s_min < 1:
            raise InvalidInputError("s_min", f"must be in (0, 1), got {self.s_min}")
        if self.sigma_t_max <= 0 or self.sigma_r_max <= 0:
            raise InvalidInputError("sigma_max", "noise scales must be positive")
        if not 0 < self.rotation_power <= 1:
            raise InvalidInputError("rotation_power", f"must be in (0, 1], got {self.rotation_power}")

    @classmethod
    def for_policy(cls, cfg: PolicyConfig) -> NoiseSchedule:
        """The schedule a policy network is trained and sampled with (``s_min``, ``rotation_power``)."""
        return cls(s_min=cfg.s_min, rotation_power=cfg.rotation_power)

    def sigmas(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(sigma_t, sigma_r)`` for levels ``s`` (same shape)."""
        return s * self.sigma_t_max, s**self.rotation_power * self.sigma_r_max

    def sample_levels(self, shape: tuple[int, ...], generator: torch.Generator | None = None) -> torch.Tensor:
        """Training levels, log-uniform in ``[s_min, 1]`` (every scale gets equal weight)."""
        u = torch.rand(shape, generator=generator)
        return torch.exp(math.log(self.s_min) * (1 - u))

    def sampling_levels(self, steps: int) -> torch.Tensor:
        """``steps + 1`` decreasing levels, geometric from 1 to ``s_min``."""
        if steps < 1:
            raise InvalidInputError("steps", f"must be >= 1, got {steps}")
        return torch.exp(torch.linspace(0.0, math.log(self.s_min), steps + 1))


def apply_tangent(T: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``T (+) v``: translate by ``v[..., :3]`` in the world, rotate by ``exp(v[..., 3:])`` on the right."""
    out = T.clone()
    out[..., :3, 3] = T[..., :3, 3] + v[..., :3]
    out[..., :3, :3] = T[..., :3, :3] @ so3_exp(v[..., 3:])
    return out


def tangent_between(T_from: torch.Tensor, T_to: torch.Tensor) -> torch.Tensor:
    """The vector ``v`` with ``T_from (+) v = T_to`` (rotation part of angle <= pi). ``(..., 6)``."""
    dt = T_to[..., :3, 3] - T_from[..., :3, 3]
    dr = so3_log(T_from[..., :3, :3].transpose(-1, -2) @ T_to[..., :3, :3])
    return torch.cat((dt, dr), dim=-1)


def add_noise(
    T0: torch.Tensor,
    s: torch.Tensor,
    schedule: NoiseSchedule,
    generator: torch.Generator | None = None,
    n: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy poses and the regression target for clean poses ``T0 (..., 4, 4)`` at levels ``s (...)``.

    ``n (..., 6)``: the standard normal noise, drawn from ``generator`` when not given.
    Returns ``(T_s (..., 4, 4), target (..., 6))``; see the module docstring.
    """
    sigma_t, sigma_r = schedule.sigmas(s)
    if n is None:
        n = torch.randn(*T0.shape[:-2], 6, generator=generator, dtype=T0.dtype)
    scaled = torch.cat((sigma_t[..., None] * n[..., :3], sigma_r[..., None] * n[..., 3:]), dim=-1)
    T_s = apply_tangent(T0, scaled)
    return T_s, normalise(tangent_between(T_s, T0), s, schedule)


def normalise(v: torch.Tensor, s: torch.Tensor, schedule: NoiseSchedule) -> torch.Tensor:
    """Divide a tangent vector's parts by ``(sigma_t, sigma_r)`` at level ``s``."""
    sigma_t, sigma_r = schedule.sigmas(s)
    return torch.cat((v[..., :3] / sigma_t[..., None], v[..., 3:] / sigma_r[..., None]), dim=-1)


def denormalise(v: torch.Tensor, s: torch.Tensor, schedule: NoiseSchedule) -> torch.Tensor:
    """Inverse of :func:`normalise`."""
    sigma_t, sigma_r = schedule.sigmas(s)
    return torch.cat((v[..., :3] * sigma_t[..., None], v[..., 3:] * sigma_r[..., None]), dim=-1)


def sample_prior(
    shape: tuple[int, ...], schedule: NoiseSchedule, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Poses from the prior: uniform rotation, Gaussian translation with ``sigma_t_max``. ``(*shape, 4, 4)``."""
    T = torch.zeros(*shape, 4, 4)
    T[..., :3, :3] = random_rotation(*shape, generator=generator, dtype=torch.float32)
    T[..., :3, 3] = schedule.sigma_t_max * torch.randn(*shape, 3, generator=generator)
    T[..., 3, 3] = 1.0
    return T


def from_vectors(denoiser: Denoiser, schedule: NoiseSchedule) -> CleanEstimate:
    """The clean estimate ``T (+) denormalise(denoiser(T, s))`` of a vector denoiser."""

    def estimate(T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return apply_tangent(T, denormalise(denoiser(T, s), s, schedule))

    return estimate


@torch.no_grad()
def sample(
    estimate: CleanEstimate,
    shape: tuple[int, ...],
    schedule: NoiseSchedule,
    steps: int = 16,
    eta: float = 0.0,
    generator: torch.Generator | None = None,
    T_init: torch.Tensor | None = None,
) -> torch.Tensor:
    """Run the reverse process for poses of ``shape`` (e.g. ``(candidates, tokens)``); ``(*shape, 4, 4)``.

    Args:
        estimate: The network's clean poses, ``f(T, s) -> T0`` (:data:`CleanEstimate`; wrap a
            vector denoiser with :func:`from_vectors`).
        steps: Network evaluations.
        eta: 0 for the deterministic sampler, up to 1 for fresh noise at every step.
        T_init: Start here instead of the prior (e.g. a partially known chain).
    """
    if not 0.0 <= eta <= 1.0:
        raise InvalidInputError("eta", f"must be in [0, 1], got {eta}")
    levels = schedule.sampling_levels(steps)
    T = sample_prior(shape, schedule, generator) if T_init is None else T_init.clone()
    for k in range(steps):
        s, s_next = levels[k], levels[k + 1]
        T0 = estimate(T, torch.full(shape, float(s)))
        if k == steps - 1:
            T = T0
            break
        # per part (translation, rotation): keep the share sigma_next / sigma of the remaining step,
        # less what fresh noise (eta * sigma_next) replaces; both sigmas come from the schedule, so a
        # rotation power other than 1 anneals the rotation at its own rate
        (sig_t, sig_r), (nxt_t, nxt_r) = (schedule.sigmas(torch.tensor(float(v))) for v in (s, s_next))
        damp = math.sqrt(max(1.0 - eta**2, 0.0))
        z = torch.randn(*shape, 6, generator=generator)
        step = torch.cat((eta * float(nxt_t) * z[..., :3], eta * float(nxt_r) * z[..., 3:]), -1)
        if damp > 0:  # at eta = 1 nothing of the remaining step is kept, and it need not be computed
            back = tangent_between(T0, T)  # the remaining step, seen from the clean estimate
            keep_t, keep_r = damp * float(nxt_t / sig_t), damp * float(nxt_r / sig_r)
            keep = torch.cat((torch.full((3,), keep_t), torch.full((3,), keep_r)))
            step = keep * back + step
        T = apply_tangent(T0, step)
    return T

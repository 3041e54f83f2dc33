"""The ideal denoiser of a scene's label set: what a network trained on that scene could at best
predict, the floor under its denoising error (``comok eval denoising``).

The loss regresses the network's vector onto the target of one label chain, drawn uniformly from
the scene's label set (:mod:`comok.policy.objective`). Among the chains the network cannot tell
apart from their inputs (the same stages and frame counts: those are its inputs), the minimiser of
that loss at a noisy chain ``T_s`` of level ``s`` is the posterior mean of the target

    ideal(T_s) = sum_k w_k target(T_s, T_k),   w_k = p(T_s | T_k) / sum_j p(T_s | T_j)

with ``target(T_s, T_k) = normalise(log(T_s^-1 T_k))`` (:func:`comok.policy.diffusion.add_noise`)
and the likelihood of the noise model, a product over the chain's real slots of

    N(t_s; t_k, sigma_t^2 I)  *  N(log(R_k^T R_s); 0, sigma_r^2 I) * theta^2 / (2 (1 - cos theta))

(``theta = |log(R_k^T R_s)|``; the last factor turns the density of the exponential coordinates
into one against the rotation group's own measure). Rotations are not wrapped: the density ignores
the other preimages of ``exp`` past ``pi``, which matter only where ``sigma_r`` nears ``pi``
(levels above about 0.5), and the ideal there is a little off.

The label set is what the data gives: a finite sample of a family that is often continuous (a
box's grasps slide along its edge). Where its labels lie further apart than the noise, the ideal
picks out the one the noisy chain came from and its error drops to 0; a network that has learnt the
family, not the samples, stays above that. At such levels the ideal is a memoriser's floor, and
the comparison speaks at the levels where neighbouring labels overlap.

Its mean squared error is the part of the network's error that no training on these labels can
remove (the target's spread over labels the noisy pose does not tell apart); the network's excess
over it is what is still to learn. A component a scene decides scores near 0 for both; one the
network has not learnt to read from the scene (a box grasp's turn about its approach) scores far
above its ideal.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from comok.action import GRIPPER, ActionChain
from comok.data import schema as keys
from comok.data.loader import normalize_poses
from comok.data.schema import SampleRecord
from comok.errors import InvalidInputError
from comok.policy.diffusion import NoiseSchedule, normalise, tangent_between


def label_tokens(record: SampleRecord, item: Mapping[str, Any], s_max: int, k_max: int) -> torch.Tensor:
    """The pose tokens ``(C, L, 4, 4)`` (normalised like the sample ``item``, padded slots
    identity) of every label chain of ``record`` shaped like the chain the loader drew for
    ``item``: the same number of stages, the same frames per stage and the same gripper stages
    (what the network sees of a chain). The drawn chain is among them: the loader counts its
    ``chain_index`` in the record's label arrays, and the record's chains must come in that
    order, which is checked (the drawn chain's tokens against the item's targets)."""
    index = int(item[keys.CHAIN_INDEX])
    drawn = record.chains[index]

    def seen(chain: ActionChain) -> list[tuple[int, bool]]:  # frames and gripper, stage by stage
        return [(len(st.T_action_seq), st.manipulated == GRIPPER) for st in chain.stages]

    alike = [c for c in record.chains if seen(c) == seen(drawn)]
    T_aug, centre, scale = (np.asarray(item[k], np.float64) for k in (keys.T_AUG, keys.CENTRE, keys.SCALE))
    tokens = np.tile(np.eye(4), (len(alike), s_max * (1 + k_max), 1, 1))
    for c, chain in enumerate(alike):
        for s, st in enumerate(chain.stages):
            base = s * (1 + k_max)
            poses = np.concatenate((st.T_affordance[None], st.T_action_seq), axis=0)
            tokens[c, base : base + len(poses)] = normalize_poses(T_aug @ poses, centre, float(scale))
    mine = tokens[next(c for c, chain in enumerate(alike) if chain is drawn)]
    aff, seq = np.asarray(item[keys.T_AFFORDANCE]), np.asarray(item[keys.T_ACTION_SEQ])
    same = all(
        np.allclose(mine[s * (1 + k_max)], aff[s], atol=1e-4)
        and np.allclose(
            mine[s * (1 + k_max) + 1 : s * (1 + k_max) + 1 + len(st.T_action_seq)],
            seq[s, : len(st.T_action_seq)],
            atol=1e-4,
        )
        for s, st in enumerate(drawn.stages)
    )
    if not same:
        raise InvalidInputError(
            "chain_index",
            f"the sample's target is not chain {index} of its record (of {len(record.chains)})",
            "the record's chains and its label arrays are out of order: regenerate the shard",
        )
    return torch.from_numpy(tokens).float()


def log_likelihood(
    T_s: torch.Tensor, labels: torch.Tensor, real: torch.Tensor, sigma_t: float, sigma_r: float
) -> torch.Tensor:
    """``log p(T_s | T_k)`` up to a constant, ``(..., C)``: noisy chains ``T_s (..., L, 4, 4)``,
    label chains ``labels (C, L, 4, 4)``, the real slots ``real (L,)`` bool (module docstring)."""
    return likelihood_of_steps(tangent_between(T_s[..., None, :, :, :], labels), real, sigma_t, sigma_r)


def likelihood_of_steps(v: torch.Tensor, real: torch.Tensor, sigma_t: float, sigma_r: float) -> torch.Tensor:
    """:func:`log_likelihood` from the steps ``v = log(T_s^-1 T_k)`` ``(..., C, L, 6)`` themselves,
    so that a caller that needs them too takes the logarithms once."""
    theta = v[..., 3:].norm(dim=-1)
    # theta^2 / (2 (1 - cos theta)) = (theta / 2)^2 / sin(theta / 2)^2, which is 1 at theta = 0
    half = theta / 2
    jacobian = torch.where(half > 1e-4, half / torch.sin(half).clamp(min=1e-12), torch.ones_like(half)) ** 2
    per_slot = (
        -(v[..., :3] ** 2).sum(-1) / (2 * sigma_t**2) - theta**2 / (2 * sigma_r**2) + torch.log(jacobian)
    )  # (..., C, L)
    ll: torch.Tensor = (per_slot * real.to(per_slot.dtype)).sum(-1)
    return ll


def ideal_vectors(
    T_s: torch.Tensor, labels: torch.Tensor, real: torch.Tensor, level: float, schedule: NoiseSchedule
) -> torch.Tensor:
    """The ideal denoiser's vectors ``(..., L, 6)`` at noisy chains ``T_s (..., L, 4, 4)`` of one
    ``level``, for the label chains ``labels (C, L, 4, 4)`` with real slots ``real (L,)``."""
    s = torch.tensor(float(level), dtype=T_s.dtype)
    sigma_t, sigma_r = (float(x) for x in schedule.sigmas(s))
    steps = tangent_between(T_s[..., None, :, :, :], labels)  # (..., C, L, 6): weights and targets both
    w = torch.softmax(likelihood_of_steps(steps, real, sigma_t, sigma_r), dim=-1)  # (..., C)
    ideal: torch.Tensor = (w[..., None, None] * normalise(steps, s, schedule)).sum(-3)
    return ideal


def ideal_errors(
    T_s: torch.Tensor,
    target: torch.Tensor,
    labels: torch.Tensor,
    real: torch.Tensor,
    level: float,
    schedule: NoiseSchedule,
) -> NDArray[np.float64]:
    """Squared error ``(L, 6)`` of the ideal denoiser against ``target (D, L, 6)`` at the noise
    draws ``T_s (D, L, 4, 4)`` of one scene, averaged over the draws."""
    err = (ideal_vectors(T_s, labels, real, level, schedule) - target) ** 2
    out: NDArray[np.float64] = err.mean(0).double().numpy()
    return out

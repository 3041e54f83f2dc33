"""Sampling candidate chains from the policy, and ranking them.

For each scene the encoder runs once; then ``num_candidates`` chains are drawn in one batch by the
annealed reverse process of :func:`comok.policy.diffusion.sample` over the scene's *real* pose
slots only (padded slots are dropped, which changes nothing because nothing attends to them and
halves the work for two-stage chains).

Ranking score (higher is better): the negative denoising error of the candidate at a small noise
level. The denoising error at small noise is the score-matching term of the chain's
log-likelihood, so candidates in the middle of a mode score higher than those between modes or at
its fringe. Two ways to get it (``SamplerConfig.ranking``):

- ``"renoise"``: the final candidate re-noised at the levels ``rank_levels`` with fixed
  noise, all levels denoised in one extra network call (at 32 candidates and two levels about 1.5
  reverse steps of time).
- ``"last_step"``: the reverse process's own last step, no extra network call. Its input ``T_K``
  is the previous step's clean estimate ``T0_{K-1}`` plus fresh noise at the last level ``s_K``
  (``eta = 1``; with ``eta < 1`` part of the remaining step besides), and the network's vector
  there should point back to ``T0_{K-1}``: the score is ``-mean |v(T_K) - normalise(log(T_K^-1
  T0_{K-1}))|^2`` over real slots, the error of a denoising pass computed anyway.

On the shipped model's held-out scenes the two order the candidates about equally well, but with
the arm ``"last_step"`` lost grasp episodes (``docs/policy.md``, "The math").

Both measure closeness to a mode, not success. ``"learned"`` ranks by the policy's ranking heads
instead (:mod:`comok.policy.ranker`: the predicted chance that the candidate succeeds when
executed), which needs a head fit on the scene's task; it reads the states of the last step, so
at the step count its head was fit for it costs no network call of its own. ``"auto"``
(default) takes the heads for the scenes whose task one knows and ``"renoise"`` for the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from comok.errors import InvalidInputError
from comok.policy.diffusion import NoiseSchedule, add_noise, normalise, sample, tangent_between
from comok.policy.model import ComokPolicy, PolicyInputs, SceneMemory
from comok.policy.ranker import LastStep, Ranker

RANKINGS = ("auto", "learned", "renoise", "last_step")
"""The ranking scores of :class:`SamplerConfig` (module docstring)."""

HEAD_RANKINGS = ("auto", "learned")
"""The rankings under which the policy's ranking head orders the scenes of its tasks."""


@dataclass(frozen=True)
class SamplerConfig:
    """Attributes: num_candidates per scene; steps of the reverse process (network calls); eta: 0
    deterministic, up to 1 fresh noise per step; ranking: how the ranking score is computed,
    one of :data:`RANKINGS` (module docstring; ``"last_step"`` needs ``steps >= 2``);
    rank_levels: the noise levels of the ``"renoise"`` ranking.

    ``eta = 1`` (every step re-draws all its noise) is the default: at 8 steps it lowers the shipped
    model's mug-on-rack rotation error from 5.8 to 4.9 deg and raises the share of pour candidates
    tilted past the pouring angle from 86% to 98% against ``eta = 0``, whose deterministic path
    settles between nearby modes (between two pour yaws, which lowers the tilt); in 50 held-out pour
    episodes 80% against 62% succeed (``benchmarks/bench_sampler.py``, ``docs/policy.md``)."""

    num_candidates: int = 32
    steps: int = 8
    eta: float = 1.0
    ranking: str = "auto"
    rank_levels: tuple[float, ...] = (0.01, 0.03)

    def __post_init__(self) -> None:
        if not isinstance(self.num_candidates, int) or self.num_candidates < 1:
            raise InvalidInputError("num_candidates", f"must be an integer >= 1, got {self.num_candidates!r}")
        if not isinstance(self.steps, int) or self.steps < 1:
            raise InvalidInputError("steps", f"must be an integer >= 1, got {self.steps!r}")
        if not 0.0 <= self.eta <= 1.0:
            raise InvalidInputError("eta", f"must be in [0, 1], got {self.eta!r}")
        if self.ranking not in RANKINGS:
            choices = ", ".join(RANKINGS)
            raise InvalidInputError("ranking", f"unknown ranking {self.ranking!r}", f"choose one of {choices}")
        if self.ranking == "last_step" and self.steps < 2:
            raise InvalidInputError("ranking", "'last_step' needs steps >= 2", "take more steps or rank by 'renoise'")
        if any(not 0 < s <= 1 for s in self.rank_levels):
            raise InvalidInputError("rank_levels", f"must be in (0, 1], got {self.rank_levels!r}")


def real_slots(memory: SceneMemory) -> tuple[torch.Tensor, SceneMemory]:
    """The pose slots real in some scene of the batch ``(L',)`` and the memory restricted to them."""
    slots = memory.pose_valid.any(0).nonzero().flatten()
    cross = memory.cross_allowed
    if cross is not None and cross.shape[1] > 1:
        cross = cross[:, slots]
    regions = None if memory.slot_regions is None else memory.slot_regions[:, slots]
    compact = replace(
        memory,
        cross_allowed=cross,
        pose_context=memory.pose_context[:, slots],
        pose_valid=memory.pose_valid[:, slots],
        slot_regions=regions,
        slots=slots,
    )
    return slots, compact


@torch.inference_mode()
def sample_candidates(
    model: ComokPolicy,
    inputs: PolicyInputs,
    cfg: SamplerConfig | None = None,
    generator: torch.Generator | None = None,
    ranker: Ranker | None = None,
    tasks: Sequence[str] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Candidate pose tokens ``(B, N, L, 4, 4)`` (normalised scene units; padded slots identity)
    and ranking scores ``(B, N)``; ``ranker`` and the scenes' task names ``tasks`` for the
    ``"learned"`` and ``"auto"`` rankings."""
    cfg = cfg or SamplerConfig()
    learned = learned_rows(cfg.ranking, ranker, tasks, inputs.points.shape[0])
    model.eval()
    schedule = NoiseSchedule.for_policy(model.cfg)
    memory = model.encode(inputs, moved=ranker is not None and ranker.moved and bool(learned.any()))
    B, L = memory.pose_valid.shape
    slots, compact = real_slots(memory)
    N = cfg.num_candidates

    calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]] = []  # (T, s, T0, h), last two steps

    def estimate(T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        T0, h = model.estimate_states(compact, T, s[..., 0])
        calls[:] = [*calls[-1:], (T, s, T0, h)]
        return T0

    T_real = sample(estimate, (B, N, len(slots)), schedule, cfg.steps, cfg.eta, generator)
    if cfg.ranking == "last_step":
        (_, _, T0_before, _), (T_last, s_last, T0_last, _) = calls
        score = last_step_score(compact, T_last, s_last, T0_last, T0_before, schedule)
    elif learned.all():
        score = torch.zeros(B, N)
    else:
        score = ranking_score(model, compact, T_real, schedule, cfg.rank_levels, generator)
    if learned.any():
        assert ranker is not None and tasks is not None
        _, s_last, _, h_last = calls[-1]
        last = LastStep(float(s_last[0, 0, 0]), h_last)
        head_score = ranker.scores(model, compact, T_real, list(tasks), last, generator)
        score = torch.where(learned[:, None], head_score, score)
    T = torch.eye(4).expand(B, N, L, 4, 4).clone()
    T[:, :, slots] = T_real
    padded = ~memory.pose_valid[:, None, :, None, None]  # slots real in another scene of the batch
    return torch.where(padded, torch.eye(4), T), score


def learned_rows(ranking: str, ranker: Ranker | None, tasks: Sequence[str] | None, batch: int) -> torch.Tensor:
    """Which of ``batch`` scenes ``(B,)`` the ranking head ranks: none unless ``ranking`` is
    ``"learned"`` or ``"auto"``; those whose task the head was fit on. ``"learned"`` asks for all
    of them, and an error names the fix where the head is missing or does not know a task."""
    if ranking not in HEAD_RANKINGS:
        return torch.zeros(batch, dtype=torch.bool)
    if ranker is None or tasks is None:
        if ranking == "learned":
            raise InvalidInputError(
                "ranking",
                "'learned' needs the model's ranking head and the scenes' tasks",
                "fit a head with `comok ranker fit`, or rank by 'renoise'",
            )
        return torch.zeros(batch, dtype=torch.bool)
    rows = torch.tensor([t in ranker.tasks for t in tasks], dtype=torch.bool)
    if ranking == "learned" and not rows.all():
        unknown = sorted({t for t in tasks if t not in ranker.tasks})
        raise InvalidInputError(
            "ranking",
            f"the ranking head does not know {unknown} (it knows {list(ranker.tasks)})",
            "label and fit those tasks with `comok ranker`, or rank by 'auto'",
        )
    return rows


def last_step_score(
    memory: SceneMemory,
    T: torch.Tensor,
    s: torch.Tensor,
    T0: torch.Tensor,
    T0_before: torch.Tensor,
    schedule: NoiseSchedule,
) -> torch.Tensor:
    """The ``"last_step"`` ranking score ``(B, N)`` (module docstring): the last step's input ``T
    (B, N, L', 4, 4)`` at levels ``s (B, N, L')``, the network's clean estimate there ``T0`` and the
    step before's ``T0_before``; ``-mean`` squared error of the normalised vectors to them."""
    err = (normalise(tangent_between(T, T0), s, schedule) - normalise(tangent_between(T, T0_before), s, schedule)) ** 2
    return -mean_over_real(err, memory)


def mean_over_real(err: torch.Tensor, memory: SceneMemory) -> torch.Tensor:
    """The mean of ``err (B, M, L', 6)`` over real slots and components; ``(B, M)``."""
    w = memory.pose_valid[:, None, :, None].to(err.dtype)
    return (err * w).sum((-1, -2)) / (6 * w.sum((-1, -2))).clamp(min=1.0)


def ranking_score(
    model: ComokPolicy,
    memory: SceneMemory,
    T: torch.Tensor,
    schedule: NoiseSchedule,
    levels: tuple[float, ...],
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """The ``"renoise"`` ranking score ``(B, N)``: ``-mean`` squared denoising error of ``T (B, N,
    L', 4, 4)`` over real slots and ``levels``."""
    B, N, L = T.shape[:3]
    K = len(levels)
    if K == 0:
        return torch.zeros(B, N)
    # the noise drawn level by level, in order; then the K noisy copies of the candidates side by
    # side, (B, K N), noised and denoised in one call each
    n = torch.cat([torch.randn(B, N, L, 6, generator=generator, dtype=T.dtype) for _ in levels], 1)
    s = torch.cat([torch.full((B, N), level) for level in levels], 1)
    noisy, target = add_noise(T.repeat(1, K, 1, 1, 1), s[..., None].expand(B, K * N, L), schedule, n=n)
    err = (model.denoise(memory, noisy, s) - target) ** 2
    return -mean_over_real(err, memory).view(B, K, N).mean(1)

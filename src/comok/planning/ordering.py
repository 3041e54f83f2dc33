"""The order in which candidates are planned: the policy's ranking, then the three checks on the
observed cloud, grasp clearance (:mod:`comok.planning.grasp_check`), held objects moved through
their ``o_env`` behind the rest (:mod:`comok.planning.env_check`) and blocked releases last
(:mod:`comok.planning.place_check`). Episodes and ``comok predict`` both order with
:func:`order_candidates`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from comok.action import ActionChain
from comok.planning.env_check import EnvCheckConfig, env_tier, rank_by_env_check
from comok.planning.grasp_check import rank_by_grasp_check
from comok.planning.place_check import demote_blocked


@dataclass(frozen=True)
class Ordered:
    """Attributes: chains in planning order; clearance [m], ``o_env`` overlap and blocked flags of
    those chains, None for a check that was off (clearance is that of the grasp-check order and
    overlap that of the env-check order, before the later checks reorder); tiers: per chain in
    planning order, ``(release blocked, o_env overlap beyond max_points, no room to spare)``
    (:func:`comok.planning.env_check.env_tier`), ``(0, 0, 0)`` at best; the selection compares
    path lengths inside the best tier, so among demoted candidates the least overlap still wins."""

    chains: list[ActionChain]
    clearance: list[float] | None
    blocked: list[bool] | None
    overlap: list[tuple[int, int]] | None = None
    tiers: list[tuple[int, int, int]] | None = None


def order_candidates(
    chains: Sequence[ActionChain],
    cloud: Any,
    env: Sequence[str | None],
    grasp_check: bool = True,
    place_check: bool = True,
    env_check: bool = True,
    labelled: Any = None,
) -> Ordered:
    """``chains`` (the policy's ranking) reordered by the grasp check on ``cloud`` (a
    :class:`~comok.sensors.PointCloud` without the robot's points), then with held objects moved
    through their ``o_env`` behind, then with blocked releases moved last; ``env[i]`` is stage
    ``i``'s ``o_env``. The last two read instance labels: those of ``labelled`` when given (the
    grounded regions of an unlabelled cloud, :func:`comok.policy.observation.region_cloud`), else
    ``cloud``'s."""
    labels = cloud if labelled is None else labelled
    ordered, clearance, blocked, overlap = list(chains), None, None, None
    env_tiers = dict.fromkeys(map(id, ordered), (0, 0))
    is_blocked = dict.fromkeys(map(id, ordered), 0)
    if grasp_check:
        ordered, clearance = rank_by_grasp_check(ordered, cloud.points)
    if env_check:
        cfg = EnvCheckConfig()
        ordered, overlap = rank_by_env_check(ordered, labels, env, cfg)
        for chain, n in zip(ordered, overlap, strict=True):
            env_tiers[id(chain)] = env_tier(n, cfg)
    if place_check:
        ordered, blocked = demote_blocked(ordered, labels, env)
        for chain, b in zip(ordered, blocked, strict=True):
            is_blocked[id(chain)] = int(b)
    return Ordered(ordered, clearance, blocked, overlap, [(is_blocked[id(c)], *env_tiers[id(c)]) for c in ordered])

"""The order in which candidates are planned: the policy's ranking, then the two checks on the
observed cloud, grasp clearance (:mod:`comok.planning.grasp_check`) and blocked releases last
(:mod:`comok.planning.place_check`). Episodes and ``comok predict`` both order with
:func:`order_candidates`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from comok.action import ActionChain
from comok.planning.grasp_check import rank_by_grasp_check
from comok.planning.place_check import demote_blocked


@dataclass(frozen=True)
class Ordered:
    """Attributes: chains in planning order; clearance [m] and blocked flags of those chains, None
    for a check that was off (clearance is that of the grasp-check order, before demotion)."""

    chains: list[ActionChain]
    clearance: list[float] | None
    blocked: list[bool] | None


def order_candidates(
    chains: Sequence[ActionChain],
    cloud: Any,
    env: Sequence[str | None],
    grasp_check: bool = True,
    place_check: bool = True,
) -> Ordered:
    """``chains`` (the policy's ranking) reordered by the grasp check on ``cloud`` (a
    :class:`~comok.sensors.PointCloud` without the robot's points), then with blocked releases
    moved last; ``env[i]`` is stage ``i``'s ``o_env``."""
    ordered, clearance, blocked = list(chains), None, None
    if grasp_check:
        ordered, clearance = rank_by_grasp_check(ordered, cloud.points)
    if place_check:
        ordered, blocked = demote_blocked(ordered, cloud, env)
    return Ordered(ordered, clearance, blocked)

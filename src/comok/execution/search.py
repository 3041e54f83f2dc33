"""Guarded contact moves: a held-object stage's last move that stops short is seen by the arm's own
joints, backed off and tried again a little to the side.

The last straight move of a held-object stage (insert, hang, place) ends in contact on purpose, and
the planner lets the hand touch there. Where the predicted frames are a few millimetres off, the
hand lands on the fixture instead of beside it: in the cable episodes that failed with the shipped
model the fingers came to rest on the clamp's jaws, 17 - 27 mm above the insert frame, while every
insertion that succeeded ended within 2 mm of it (``docs/motion.md``). A position-controlled arm
stays where the contact holds it, so the executor sees it without any sensor beyond its joints:
the TCP at the *measured* joint values lies more than ``stall`` from the TCP at the *commanded*
ones.

It then searches (:func:`search_contact`): back along the move to the stage's previous frame
(``back`` [m] up the move where the stage has one frame only), over by the next offset of
``offsets``, down the same move again, until a move ends within ``stall`` or the offsets are spent.
Offsets are taken in the stage's last action frame ``T_action[-1]`` (its x and y, each made
perpendicular to the move): a rope's insert frame has x along the slot towards the free end, so
``-x`` backs the fingers off the clamp's end and ``y`` crosses the slot. Every search move is
planned like the stage's own straight moves (IK along the line, the arm's links collision-checked,
the hand and what it holds allowed to touch). A search is recorded as a :class:`SearchRecord`
whether or not it reached.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError, MotionError

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class SearchConfig:
    """Attributes: stall [m]: the measured TCP this far from the commanded one at the end of a
    contact move counts as stopped short; offsets [m]: ``(along x, along y)`` of the stage's last
    action frame, tried in order; back [m]: how far up the move to back off when the stage has no
    earlier frame."""

    stall: float = 0.010
    offsets: tuple[tuple[float, float], ...] = (
        (-0.004, 0.0),
        (-0.008, 0.0),
        (-0.004, 0.003),
        (-0.004, -0.003),
    )
    back: float = 0.03

    def __post_init__(self) -> None:
        if not 0 < self.stall <= 0.05:
            raise InvalidInputError("stall", f"must be in (0, 0.05] m, got {self.stall!r}")
        if not 0 < self.back <= 0.2:
            raise InvalidInputError("back", f"must be in (0, 0.2] m, got {self.back!r}")
        for off in self.offsets:
            if len(off) != 2 or not all(np.isfinite(off)) or max(abs(v) for v in off) > 0.03:
                raise InvalidInputError("offsets", f"each must be (x, y) within 0.03 m, got {off!r}")


@dataclass(frozen=True)
class SearchRecord:
    """One search: the stage (0-based, of the whole chain), how far [m] the first move stopped
    short, how many offsets were tried, and the offset that reached (None: none did)."""

    stage: int
    shortfall: float
    tries: int
    reached: tuple[float, float] | None

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def shortfall(executor: Any) -> float:
    """Distance [m] between the TCP at the measured and at the commanded joint values."""
    T_cmd = executor.arm.tcp_pose(executor.q_cmd)
    return float(np.linalg.norm(executor.tcp_now()[:3, 3] - T_cmd[:3, 3]))


def search_axes(T_action: Pose, move: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unit vectors ``(x, y)`` [world] for the offsets: the action frame's x made perpendicular to
    the ``move`` direction (its y where its x lies along the move), and ``move x x``."""
    u = move / max(float(np.linalg.norm(move)), 1e-12)
    axis = T_action[:3, 0] if float(np.linalg.norm(np.cross(T_action[:3, 0], u))) > 1e-3 else T_action[:3, 1]
    x = axis - float(axis @ u) * u
    x = x / np.linalg.norm(x)
    return x, np.cross(u, x)


def search_contact(executor: Any, plan: Any, index: int, cfg: SearchConfig) -> SearchRecord | None:
    """After segment ``index`` of ``plan`` (a held stage's last straight move) has run: None if it
    ended within ``cfg.stall``, else search (module docstring) and say how it went."""
    from comok.planning.motion import plan_cartesian

    short = shortfall(executor)
    if short <= cfg.stall:
        return None
    segment = plan.segments[index]
    stage = segment.stage + plan.first_stage
    frames = plan.chain.ee_targets()[segment.stage]  # T_w_tcp per frame of the stage
    T_end = np.asarray(frames[-1], np.float64)
    if len(frames) > 1:
        T_prev = np.asarray(frames[-2], np.float64)
        move = T_end[:3, 3] - T_prev[:3, 3]
    else:  # the move came from the lead-in: back off ``back`` up it
        move = T_end[:3, 3] - executor.arm.tcp_pose(segment.path[0])[:3, 3]
        T_prev = T_end.copy()
        T_prev[:3, 3] -= cfg.back * move / max(float(np.linalg.norm(move)), 1e-12)
    if float(np.linalg.norm(move)) < 1e-6:
        return SearchRecord(stage, short, 0, None)
    ex, ey = search_axes(np.asarray(plan.chain.stages[segment.stage].T_action_seq[-1]), move)
    tries = 0
    for dx, dy in cfg.offsets:
        d = dx * ex + dy * ey
        up, down = T_prev.copy(), T_end.copy()
        up[:3, 3] += d
        down[:3, 3] += d
        try:
            back = plan_cartesian(
                executor.arm, executor.ik, executor.q_cmd, [T_prev, up], None, executor.config, what="search back-off"
            )
            executor.follow(back, executor.config.cartesian_velocity)
            again = plan_cartesian(
                executor.arm, executor.ik, executor.q_cmd, down, None, executor.config, what="search move"
            )
        except MotionError:
            continue
        tries += 1
        executor.follow(again, executor.config.cartesian_velocity)
        if shortfall(executor) <= cfg.stall:
            return SearchRecord(stage, short, tries, (dx, dy))
    return SearchRecord(stage, short, tries, None)

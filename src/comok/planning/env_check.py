"""Environment check on the observed point cloud: does a candidate move its object *through* the
environment the stage acts on?

A held-object stage moves its object against its ``o_env``: a mug's handle along a rack's stick,
a mug's lip over a container, a rope's end down into a clamp's slot. The object's points, carried
by the candidate's object motion ``T_action(s) @ inv(T_affordance)`` along the stage's straight
moves (every frame, and poses between consecutive frames at most ``step`` [m] of point travel
apart, the keypoint moving straight and turning along the geodesic, as the planner's Cartesian
segments move it), should keep a margin from every point of the ``o_env`` instance. A chain's
*overlap* is the most ``o_env`` points within the margin of its object at any of those poses, over
its checked stages (both point sets thinned to one point per ``voxel`` cube first).

The object's points:

- rigid object: its observed points, margin ``margin``;
- rope (``deformable``): a lifted rope does not keep the shape it had on the table, but its free
  end, held by the patch just behind it, hangs out along the keypoint's +x, the direction the
  chain inserts it in (:mod:`comok.worlds.tasks.cable_insertion`). So the rope is its free end's
  centre line: the keypoint's +x axis from its origin, as far as the observed rope reaches beyond
  the keypoint (``free_end`` bounds it), margin ``line_margin`` (less than the thinnest rope's
  radius plus the slot's play: the rope itself may touch).

Why it is needed: a hang frame a few millimetres off the stick's axis sends the handle bar into
the stick, an insert frame turned off the slot's axis sends the rope end into a jaw; the policy's
own ranking sees neither. On 20 held-out scenes each (``comok eval actions``,
``src/comok/policy/default/actions.md``) the first candidate in the checked order hung the mug in
80% of them and inserted the rope in 90%, the policy's first in 50% and 80% (with the eighth
fine-tune: 95% and 95%, 60% and 95%; with the fifth: 95% and 80%, 55% and 70%; with the fourth,
which put the rope's insert frames at a random yaw: 95% and 50%, 50% and 25%).

:func:`rank_by_env_check` moves the candidates with more than ``max_points`` overlapping points
behind the others, least overlap first, and among the clear ones puts those clear by ``room`` more
first, keeping the given order inside each tier. It needs
instance labels for the held object and the ``o_env`` (a cloud without them leaves every
candidate unchecked, overlap 0) and a cloud without the robot's own points.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain, Stage
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse, so3_exp, so3_log
from comok.planning.place_check import nearest_sq

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class EnvCheckConfig:
    """Attributes: margin [m] the moved object keeps from its ``o_env``; line_margin [m] a rope's
    free-end centre line keeps; room [m]: a candidate also clear at the margin plus this has room
    to spare and goes ahead of those clear only at the margin; free_end: shortest and longest free
    end [m] of a rope's line; max_points of the ``o_env`` allowed within the margin (a candidate
    with more is demoted); step [m]: largest travel of any object point between two checked poses;
    max_poses per move between two frames; voxel [m]: both point sets are first thinned to one
    point per cube of this size, so that counts (and ``max_points``) mean the same for any
    sensor's density, and the check stays fast on dense clouds."""

    margin: float = 0.005
    line_margin: float = 0.003
    room: float = 0.003
    free_end: tuple[float, float] = (0.01, 0.06)
    max_points: int = 0
    step: float = 0.005
    max_poses: int = 32
    voxel: float = 0.0025

    def __post_init__(self) -> None:
        for name in ("margin", "line_margin", "room", "step", "voxel"):
            value = getattr(self, name)
            if not 0 < value <= 0.05:
                raise InvalidInputError(name, f"must be in (0, 0.05] m, got {value!r}")
        low, high = self.free_end
        if not 0 < low <= high <= 0.5:
            raise InvalidInputError(
                "free_end", f"must be (low, high) with 0 < low <= high <= 0.5 m, got {self.free_end!r}"
            )
        for name, low in (("max_points", 0), ("max_poses", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                raise InvalidInputError(name, f"must be an integer >= {low}, got {value!r}")


def voxel_thin(points: NDArray[np.float64], voxel: float) -> NDArray[np.float64]:
    """``points (N, 3)`` keeping the first point in each occupied cube of side ``voxel`` [m], in
    their given order. Shape ``(M, 3)``, ``M <= N``."""
    if len(points) == 0:
        return points
    _, first = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    return points[np.sort(first)]


def interpolate(T0: Pose, T1: Pose, n: int) -> Pose:
    """``n`` poses ``(n, 4, 4)`` from ``T0`` (excluded) to ``T1`` (included), evenly spaced: a
    straight line in translation, the geodesic in rotation (``R0 @ exp(s log(R0^T R1))``)."""
    s = np.arange(1, n + 1, dtype=np.float64) / n
    omega = so3_log(T0[:3, :3].T @ T1[:3, :3])  # (3,) body-frame rotation vector from T0 to T1
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = T0[:3, :3] @ so3_exp(s[:, None] * omega)
    out[:, :3, 3] = (1.0 - s)[:, None] * T0[:3, 3] + s[:, None] * T1[:3, 3]
    return out


def stage_poses(stage: Stage, points: NDArray[np.float64], cfg: EnvCheckConfig) -> list[Pose]:
    """The object motions ``(4, 4)`` checked along ``stage`` for object points ``points (N, 3)``
    (world frame at observation time): at every frame, and between consecutive frames with the
    keypoint moving straight and turning along the geodesic, in steps that move no point further
    than ``step`` (at most ``max_poses`` per move). A point ``q`` from the keypoint moves at most
    ``|dt| + angle * |q|`` over a move, so that many ``step`` s are taken."""
    A_inv = inverse(stage.T_affordance)
    reach = float(np.linalg.norm(points @ A_inv[:3, :3].T + A_inv[:3, 3], axis=1).max(initial=0.0))
    frames = np.asarray(stage.T_action_seq, np.float64)
    out = [frames[0] @ A_inv]
    for T0, T1 in itertools.pairwise(frames):
        angle = float(np.linalg.norm(so3_log(T0[:3, :3].T @ T1[:3, :3])))
        travel = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3])) + angle * reach
        n = min(cfg.max_poses, max(1, math.ceil(travel / cfg.step)))
        out.extend(interpolate(T0, T1, n) @ A_inv)
    return out


def free_end_line(stage: Stage, rope: NDArray[np.float64], cfg: EnvCheckConfig) -> NDArray[np.float64]:
    """A held rope's free end as points ``(M, 3)`` (world frame at observation time): the
    keypoint's +x axis from its origin, every ``voxel``, as long as the furthest observed rope
    point ``rope (N, 3)`` along it, within ``free_end``."""
    A = np.asarray(stage.T_affordance, np.float64)
    reach = float(((rope - A[:3, 3]) @ A[:3, 0]).max(initial=0.0))
    length = min(max(reach, cfg.free_end[0]), cfg.free_end[1])
    s = np.linspace(0.0, length, max(2, math.ceil(length / cfg.voxel) + 1))
    line: NDArray[np.float64] = A[:3, 3] + s[:, None] * A[:3, 0]
    return line


def env_overlaps(
    chains: Sequence[ActionChain], cloud: Any, env: Sequence[str | None], cfg: EnvCheckConfig | None = None
) -> list[tuple[int, int]]:
    """Per chain: the most ``o_env`` points within the margin of the moved object at any checked
    pose, and within the margin plus ``room`` (0, 0 where no stage can be checked). ``cloud`` is a labelled
    :class:`~comok.sensors.PointCloud` without the robot; ``env[i]`` the ``o_env`` of stage ``i``.
    Support-surface points (:func:`comok.policy.observation.support_mask`) never count: setting an
    object down on the table touches it by design, and the release check covers placing."""
    from comok.policy.observation import support_mask

    cfg = cfg or EnvCheckConfig()
    names, instance = tuple(cloud.names), cloud.instance
    points = np.asarray(cloud.points, np.float64)
    support = support_mask(cloud)
    sets: dict[tuple[str, str], tuple[NDArray[np.float64], NDArray[np.float64]]] = {}

    def point_sets(name: str, env_name: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if (name, env_name) not in sets:
            own = instance == names.index(name)
            others = (instance == names.index(env_name)) & ~support & ~own
            sets[name, env_name] = (voxel_thin(points[own], cfg.voxel), voxel_thin(points[others], cfg.voxel))
        return sets[name, env_name]

    out = []
    for chain in chains:
        worst, worst_wide = 0, 0
        for i, stage in enumerate(chain.stages):
            env_name = env[i] if i < len(env) else None
            if stage.is_gripper or env_name is None or env_name not in names or stage.manipulated not in names:
                continue
            own, others = point_sets(stage.manipulated, env_name)
            if len(own) == 0 or len(others) == 0:
                continue
            margin = cfg.margin
            if stage.deformable:
                own, margin = free_end_line(stage, own, cfg), cfg.line_margin
            wide = margin + cfg.room
            for M in stage_poses(stage, own, cfg):
                d2 = nearest_sq(own @ M[:3, :3].T + M[:3, 3], others, wide)
                worst = max(worst, int((d2 <= margin * margin).sum()))
                worst_wide = max(worst_wide, int((d2 <= wide * wide).sum()))
        out.append((worst, worst_wide))
    return out


def env_tier(overlap: tuple[int, int], cfg: EnvCheckConfig) -> tuple[int, int]:
    """``(overlap beyond max_points, 0 with room to spare else 1)``: lower is better."""
    tight, wide = overlap
    return (tight if tight > cfg.max_points else 0, int(wide > cfg.max_points))


def rank_by_env_check(
    chains: Sequence[ActionChain], cloud: Any, env: Sequence[str | None], cfg: EnvCheckConfig | None = None
) -> tuple[list[ActionChain], list[tuple[int, int]]]:
    """``chains`` ordered by :func:`env_tier`: those overlapping their ``o_env`` by more than
    ``max_points`` behind the others (least overlap first), those with room to spare ahead of the
    rest of the clear ones, each tier keeping its order; and the reordered chains' overlaps."""
    cfg = cfg or EnvCheckConfig()
    overlap = env_overlaps(chains, cloud, env, cfg)
    order = sorted(range(len(chains)), key=lambda i: env_tier(overlap[i], cfg))  # stable
    return [chains[i] for i in order], [overlap[i] for i in order]

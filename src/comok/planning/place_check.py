"""Release check on the observed point cloud: does a candidate put the object it lets go of into
another object?

A held-object stage that ends a hold releases its object at the last frame. The object's observed
points, moved by the candidate's object motion ``T_action[-1] @ inv(T_affordance)``, must keep
``margin`` from every point of the *other* objects in the cloud: not the object itself, not the
support surface (the ``table`` instance, else the dominant horizontal plane:
:func:`comok.policy.observation.support_mask`) and not the stage's ``o_env`` (the rack a mug hangs
on is meant to be touched). A candidate whose release has more than ``max_points`` such points
within ``margin`` is *blocked*: it sets the object down on or into an obstacle. On held-out
stable-placement episodes every failure with the object still in the hand at release had its
release blocked this way (``docs/motion.md``).

It needs instance labels for the held object and the stage's environment (a cloud without them
leaves every candidate unblocked), and rigid objects (a rope's stage is not checked). The robot's
own points must be removed first.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse


@dataclass(frozen=True)
class PlaceCheckConfig:
    """Attributes: margin [m] the released object must keep from other objects; max_points of
    other objects allowed within it (sensor noise)."""

    margin: float = 0.005
    max_points: int = 2

    def __post_init__(self) -> None:
        if not 0 < self.margin <= 0.05:
            raise InvalidInputError("margin", f"must be in (0, 0.05] m, got {self.margin!r}")
        if not isinstance(self.max_points, int) or self.max_points < 0:
            raise InvalidInputError("max_points", f"must be an integer >= 0, got {self.max_points!r}")


def near_count(a: NDArray[np.float64], b: NDArray[np.float64], radius: float) -> int:
    """How many points of ``b (M, 3)`` lie within ``radius`` of some point of ``a (N, 3)``."""
    return int(near_mask(a, b, radius).sum())


def near_mask(a: NDArray[np.float64], b: NDArray[np.float64], radius: float) -> NDArray[np.bool_]:
    """Which points of ``b (M, 3)`` lie within ``radius`` of some point of ``a (N, 3)``."""
    mask: NDArray[np.bool_] = nearest_sq(a, b, radius) <= radius * radius
    return mask


def nearest_sq(a: NDArray[np.float64], b: NDArray[np.float64], radius: float) -> NDArray[np.float64]:
    """Per point of ``b (M, 3)``: the squared distance [m^2] to the nearest point of ``a (N, 3)``,
    computed where it can be within ``radius`` (inside ``a``'s box grown by it), else inf."""
    out = np.full(len(b), np.inf)
    if len(a) == 0 or len(b) == 0:
        return out
    lo, hi = a.min(0) - radius, a.max(0) + radius
    box = np.flatnonzero(np.all((b >= lo) & (b <= hi), axis=1))  # only points near the object's box can count
    chunk = max(1, 2_000_000 // len(a))  # about 16 MB of distances at a time
    a2 = (a * a).sum(1)
    for start in range(0, len(box), chunk):
        rows = box[start : start + chunk]
        part = b[rows]
        d2 = (part * part).sum(1)[:, None] + a2[None, :] - 2.0 * part @ a.T  # (chunk, N)
        out[rows] = d2.min(1)
    return out


@dataclass
class _PointSets:
    """The cloud's point sets a release is checked with, computed once per (object, o_env) pair."""

    cloud: Any
    points: NDArray[np.float64] = field(init=False)
    support: NDArray[np.bool_] = field(init=False)
    cache: dict[tuple[str, str | None], tuple[NDArray[np.float64], NDArray[np.float64]]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from comok.policy.observation import support_mask

        self.points = np.asarray(self.cloud.points, np.float64)
        self.support = support_mask(self.cloud)

    def get(self, name: str, env_name: str | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """``(object points, other objects' points)``."""
        if (name, env_name) not in self.cache:
            names, instance = tuple(self.cloud.names), self.cloud.instance
            own = instance == names.index(name)
            keep = ~own & ~self.support & (instance >= 0)
            if env_name in names:
                keep &= instance != names.index(env_name)
            self.cache[name, env_name] = (self.points[own], self.points[keep])
        return self.cache[name, env_name]


def releases(chain: ActionChain, i: int) -> bool:
    """Whether stage ``i`` of ``chain`` lets go of its object at its last frame: a held stage that
    is the last of its hold (the chain ends or a grasp follows)."""
    stages = chain.stages
    return not stages[i].is_gripper and (i + 1 == len(stages) or stages[i + 1].is_gripper)


def release_overlaps(
    chain: ActionChain,
    cloud: Any,
    env: Sequence[str | None],
    cfg: PlaceCheckConfig | None = None,
    _sets: _PointSets | None = None,
) -> list[int]:
    """Per releasing stage of ``chain``: the points of other objects within ``margin`` of its object
    at the release. ``cloud`` is a labelled :class:`~comok.sensors.PointCloud` without the robot;
    ``env[i]`` the ``o_env`` instance of stage ``i`` (or None)."""
    cfg = cfg or PlaceCheckConfig()
    sets = _sets or _PointSets(cloud)
    out = []
    for i, stage in enumerate(chain.stages):
        if not releases(chain, i) or stage.deformable or stage.manipulated not in cloud.names:
            continue
        own, others = sets.get(stage.manipulated, env[i] if i < len(env) else None)
        M = stage.T_action_seq[-1] @ inverse(stage.T_affordance)
        out.append(near_count(own @ M[:3, :3].T + M[:3, 3], others, cfg.margin))
    return out


def release_blocked(
    chain: ActionChain,
    cloud: Any,
    env: Sequence[str | None],
    cfg: PlaceCheckConfig | None = None,
    _sets: _PointSets | None = None,
) -> bool:
    """Whether any release of ``chain`` has more than ``max_points`` other-object points within ``margin``."""
    cfg = cfg or PlaceCheckConfig()
    return any(n > cfg.max_points for n in release_overlaps(chain, cloud, env, cfg, _sets))


def demote_blocked(
    chains: Sequence[ActionChain], cloud: Any, env: Sequence[str | None], cfg: PlaceCheckConfig | None = None
) -> tuple[list[ActionChain], list[bool]]:
    """``chains`` with the blocked ones moved behind the others (each part keeps its order), and
    the reordered chains' blocked flags."""
    sets = _PointSets(cloud)
    blocked = [release_blocked(c, cloud, env, cfg, sets) for c in chains]
    order = sorted(range(len(chains)), key=lambda i: blocked[i])  # stable
    return [chains[i] for i in order], [blocked[i] for i in order]

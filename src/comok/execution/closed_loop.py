"""The closed loop: re-observe a held object before its stage's contact moves and re-target them.

A grasp is planned from the first observation on the assumption that the object moves rigidly
with the hand from the moment the fingers close. It does not quite: closing the fingers pushes it,
and it slides in the fingers while carried (in 50 held-out mug-on-rack episodes the mug was a
median 6.3 mm from where the hand should have carried it when the hanging moves started:
``benchmarks/results/closed_loop/``). So, at the lead-in of a held-object stage (the hand has
carried the object there and the straight moves through the stage's frames are next), the
episode looks again:

1. ``track_held``: the object's points of the first observation, moved with the hand (from the
   TCP at the close to the TCP now), are registered to its points in the new observation
   (:func:`comok.geometry.registration.icp`). The result ``C = icp @ T_w_tcp_now @
   inv(T_w_tcp_close)`` is the object's motion [world] since the first observation, as seen.
2. ``retarget``: the chain's remaining stages with every held stage's keypoint moved by ``C``
   and ``T_w_ee_grasp`` = the TCP now. The conversion ``T_w_ee = T_action @ inv(T_aff) @
   T_w_ee_grasp`` then puts the *observed* keypoint, not the assumed one, through the stage's
   frames; the policy's frames themselves are kept.

The registration is trusted only with enough overlap (``min_inliers`` of the moved points within
the final gate) and a small residual (``max_rms``); otherwise the episode goes on with its plan.
A rope (deformable) is held by its patch and is not tracked.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse, rotation_distance
from comok.geometry.registration import Registration, icp

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class TrackingConfig:
    """Attributes: gate: the search radius [m] for the object's new points around where it is
    expected, and the registration's first pair gate; final_gate [m]: its last; min_inliers:
    share of the moved points that must pair within the final gate; max_rms [m] of those pairs;
    max_points: the first observation's points are thinned to at most this many (speed);
    iterations of the registration."""

    gate: float = 0.03
    final_gate: float = 0.002
    min_inliers: float = 0.15
    max_rms: float = 0.002
    max_points: int = 1500
    iterations: int = 60

    def __post_init__(self) -> None:
        if not 0 < self.final_gate <= self.gate:
            raise InvalidInputError("tracking", f"need 0 < final_gate <= gate, got {self.final_gate}, {self.gate}")
        if not 0 < self.min_inliers <= 1 or self.max_rms <= 0 or self.max_points < 3 or self.iterations < 1:
            raise InvalidInputError(
                "tracking", "need min_inliers in (0, 1], max_rms > 0, max_points >= 3, iterations >= 1"
            )


@dataclass(frozen=True)
class Tracking:
    """What the second look found. Attributes: name of the held object; motion ``C (4, 4)``: its
    observed motion [world] since the first observation (None when not trusted); the
    registration; shift_mm / shift_deg: how far the observed object is from where the hand should
    have carried it; trusted; reason (why not, when not)."""

    name: str
    motion: Pose | None
    registration: Registration | None
    shift_mm: float
    shift_deg: float
    trusted: bool
    reason: str = ""
    truth: dict[str, float] | None = None
    """Simulation only (:func:`truth_errors`): how far the carried and the tracked estimates are
    from the object's true motion."""

    def to_dict(self) -> dict[str, Any]:
        reg = self.registration
        return {
            "name": self.name,
            "trusted": self.trusted,
            "shift_mm": self.shift_mm,
            "shift_deg": self.shift_deg,
            "rms_mm": None if reg is None else 1000 * reg.rms,
            "inliers": None if reg is None else reg.inliers,
            "reason": self.reason,
            **(self.truth or {}),
        }


def instance_points(cloud: Any, name: str) -> NDArray[np.float64]:
    """The points ``(N, 3)`` of instance ``name`` in a labelled cloud (none when unlabelled)."""
    if name not in cloud.names:
        return np.zeros((0, 3))
    return np.asarray(cloud.points[cloud.instance == cloud.names.index(name)], np.float64)


def track_held(
    before: Any,
    now: Any,
    name: str,
    T_w_tcp_close: Pose,
    T_w_tcp_now: Pose,
    config: TrackingConfig | None = None,
) -> Tracking:
    """Register the held object ``name`` between the first observation ``before`` and ``now``
    (both :class:`~comok.sensors.PointCloud`, the robot's points already removed); see the module
    docstring. ``now`` may be unlabelled: its points near the expected object are used."""
    cfg = config or TrackingConfig()
    source = instance_points(before, name)
    if len(source) < 3:
        return Tracking(name, None, None, 0.0, 0.0, False, f"the first observation has no points labelled {name!r}")
    if len(source) > cfg.max_points:
        source = source[np.random.default_rng(0).choice(len(source), cfg.max_points, replace=False)]
    carried = T_w_tcp_now @ inverse(T_w_tcp_close)  # the object's motion if it had not slipped
    expected = source @ carried[:3, :3].T + carried[:3, 3]
    target = instance_points(now, name)
    if len(target) == 0:  # unlabelled: whatever lies near the expected object
        from comok.planning.place_check import near_mask

        points = np.asarray(now.points, np.float64)
        target = points[near_mask(expected, points, cfg.gate)]
    if len(target) < 3:
        return Tracking(name, None, None, 0.0, 0.0, False, "the object is not seen again near the hand")
    reg = icp(expected, target, max_distance=cfg.gate, min_distance=cfg.final_gate, iterations=cfg.iterations)
    shift_mm = 1000 * float(np.linalg.norm(reg.T[:3, 3] + (reg.T[:3, :3] - np.eye(3)) @ expected.mean(0)))
    shift_deg = float(np.degrees(rotation_distance(reg.T, np.eye(4))))
    if reg.inliers < cfg.min_inliers or not reg.rms <= cfg.max_rms:
        reason = f"registration not trusted: {100 * reg.inliers:.0f}% of the points paired, rms {1000 * reg.rms:.1f} mm"
        return Tracking(name, None, reg, shift_mm, shift_deg, False, reason)
    return Tracking(name, reg.T @ carried, reg, shift_mm, shift_deg, True)


def truth_errors(tracking: Tracking, before: Any, C_true: Pose, T_w_tcp_close: Pose, T_w_tcp_now: Pose) -> Tracking:
    """``tracking`` with its estimates compared with the object's true motion ``C_true (4, 4)``
    (known in simulation): the mean distance [mm] between the first observation's object points
    moved by the estimate and by the truth, for the motion carried with the hand
    (``carried_error_mm``) and the one used (``tracked_error_mm``: the tracked motion when
    trusted, else the carried one)."""
    points = instance_points(before, tracking.name)
    if len(points) == 0:
        return tracking

    def error(C: Pose) -> float:
        d = (points @ C[:3, :3].T + C[:3, 3]) - (points @ C_true[:3, :3].T + C_true[:3, 3])
        return 1000 * float(np.linalg.norm(d, axis=1).mean())

    carried = T_w_tcp_now @ inverse(T_w_tcp_close)
    used = tracking.motion if tracking.motion is not None else carried
    return dataclasses.replace(tracking, truth={"carried_error_mm": error(carried), "tracked_error_mm": error(used)})


def retarget(chain: ActionChain, stage: int, motion: Pose, T_w_tcp_now: Pose) -> ActionChain:
    """The chain from ``stage`` (a held-object stage) on, with the keypoints of the stages of this
    hold moved by ``motion`` and the grasp taken as the TCP now (see the module docstring)."""
    stages = list(chain.stages[stage:])
    if not stages or stages[0].is_gripper:
        raise InvalidInputError("retarget", f"stage {stage + 1} does not move a held object")
    for k, s in enumerate(stages):
        if s.is_gripper:
            break
        stages[k] = dataclasses.replace(s, T_affordance=motion @ s.T_affordance)
    return ActionChain(tuple(stages), score=chain.score, T_w_ee_grasp=T_w_tcp_now)

"""Refinement of sampled candidates on the observed point cloud: each grasp moved to the nearest
grasp that is clear, each placement levelled, set on the support and moved off other objects.

The network places a grasp within a few millimetres and degrees of a good one, but a mug's rim or a
box's side leaves less room than that: a pad lands on the wall, or the hand closes across the
box's long side. The refinement keeps what the network chose (where to grasp, from which side, in
what order the candidates are ranked) and corrects the last millimetres with the cloud, the way a
grasp detector's pose refinement does.

**Grasps** (every gripper stage but those that grasp a deformable object, whose keypoint is the
grasped patch itself: moving the grasp would move the keypoint): at the TCP pose where the fingers
close, a set of local offsets in the TCP frame (``y`` the closing axis, ``z`` the approach axis)
is tried: shifts along the closing axis within ``closing_reach``, shifts along the approach in
``depths``, turns about the approach axis in ``yaws_deg``. Each is judged by the grasp check of
:mod:`comok.planning.grasp_check` (the open hand touching no point, points between the pads) at
the margins of its ladder; the refined grasp is the offset clear at the largest margin, the
cheapest of those (cost: shift [m] + ``yaw_cost`` [m/rad] x turn), the candidate's own pose first.
A grasp clear at no offset is kept as it is. The stage's earlier frames (the approach) move with
the grasp by the same world-frame correction. The search runs on the cloud thinned to
``max_points`` as the policy's input is; on a denser cloud the refined grasp must then be clearer
than the one it replaces on the full cloud too, which the candidates are ordered on.

**Placements** (held rigid stages that release their object onto the support, ``o_env`` =
``"table"``): with the object's observed points moved by the stage's object motion
``T_action[-1] @ inv(T_affordance)``,

1. levelling: the object rests on one of its faces when it is observed, so world up and, both
   ways, world down and the two horizontal axes of its footprint are the inward normals of faces it
   can stand on (:func:`resting_axes`; a box's six faces). Of these, the one the motion turns
   nearest to world up is made exactly upright, when it is within ``level_within_deg``: every
   frame turns about the last frame's origin by the smallest rotation that does it (larger tilts
   are left alone: another mode, not an error);
2. settling: the frames move vertically so that the lowest moved point lies on the support
   (the median height of the support's points);
3. clearing: the frames move horizontally by the shortest shift on a grid (``place_step`` up to
   ``place_reach``) at which the moved points' footprint keeps ``place_clearance`` from every point
   of the other objects (not the object, not the support, not the stage's ``o_env``); none: unmoved.

The gripper's grasp on the object is untouched by a placement's refinement: the hand follows the
object. It needs instance labels for placements (a cloud without them refines only the grasps), and
the robot's own points removed first.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain, Stage
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse, so3_exp
from comok.planning.grasp_check import GraspCheckConfig, _hand_bounds, clearance_batch
from comok.planning.place_check import releases

Pose = NDArray[np.float64]
CHUNK = 48  # grasp offsets or placement shifts judged per batch, cheapest first
SUPPORT = "table"  # the o_env name of a placement; comok.policy.observation.SUPPORT (tested equal)


@dataclass(frozen=True)
class RefineConfig:
    """Attributes: grasp: refine gripper stages; closing_reach, closing_step [m]: shifts along the
    closing axis; depths [m]: shifts along the approach (positive = deeper); yaws_deg: turns about
    the approach axis; yaw_cost [m/rad]: how a turn weighs against a shift; place: refine
    placements; place_reach, place_step [m]: the horizontal shift grid; place_clearance [m]: the
    footprint gap kept to other objects; level_within_deg: the largest tilt of a face levelled;
    max_points: the search runs on the cloud thinned to this many points, as the policy's input
    is (:func:`thinned`; a camera's full cloud has some 130 000), and the full cloud then vets
    the grasp it found.

    The defaults were chosen on held-out grasp and stable-placement scenes of the evaluation split
    (``docs/policy.md`` gives the figures)."""

    grasp: bool = True
    closing_reach: float = 0.015
    closing_step: float = 0.0025
    depths: tuple[float, ...] = (-0.006, 0.0, 0.006, 0.012)
    yaws_deg: tuple[float, ...] = (0.0, 90.0, -30.0, 30.0)
    yaw_cost: float = 0.02
    place: bool = True
    place_reach: float = 0.1
    place_step: float = 0.01
    place_clearance: float = 0.01
    level_within_deg: float = 45.0
    max_points: int = 4096

    def __post_init__(self) -> None:
        for name, high in (("closing_reach", 0.05), ("place_reach", 0.2)):
            if not 0.0 <= getattr(self, name) <= high:
                raise InvalidInputError(name, f"must be in [0, {high}] m, got {getattr(self, name)!r}")
        for name in ("closing_step", "place_step", "place_clearance"):
            if not 0.0 < getattr(self, name) <= 0.05:
                raise InvalidInputError(name, f"must be in (0, 0.05] m, got {getattr(self, name)!r}")
        if not self.depths or any(abs(d) > 0.05 for d in self.depths):
            raise InvalidInputError("depths", f"need at least one, each within 0.05 m, got {self.depths!r}")
        if not self.yaws_deg or any(abs(a) > 180.0 for a in self.yaws_deg):
            raise InvalidInputError("yaws_deg", f"need at least one, each within 180 deg, got {self.yaws_deg!r}")
        if self.yaw_cost < 0.0:
            raise InvalidInputError("yaw_cost", f"must be >= 0 m/rad, got {self.yaw_cost!r}")
        if not isinstance(self.max_points, int) or self.max_points < 1:
            raise InvalidInputError("max_points", f"must be an integer >= 1, got {self.max_points!r}")
        if not 0.0 <= self.level_within_deg <= 90.0:
            raise InvalidInputError("level_within_deg", f"must be in [0, 90] deg, got {self.level_within_deg!r}")


@functools.lru_cache(maxsize=8)
def grasp_offsets(cfg: RefineConfig) -> NDArray[np.float64]:
    """The tried TCP-frame offsets ``(P, 4, 4)``, cheapest first, the identity first of all
    (read-only: shared by every call)."""
    n = int(cfg.closing_reach / cfg.closing_step + 1e-9)  # whole steps within the reach
    ys = cfg.closing_step * np.arange(-n, n + 1)  # integer steps: the zero shift is exactly zero
    costs, offsets = [], []
    for yaw in cfg.yaws_deg:
        a = math.radians(yaw)
        c, s = math.cos(a), math.sin(a)
        for y in ys:
            for z in cfg.depths:
                D = np.array([[c, -s, 0.0, 0.0], [s, c, 0.0, float(y)], [0.0, 0.0, 1.0, z], [0.0, 0.0, 0.0, 1.0]])
                costs.append(math.hypot(y, z) + cfg.yaw_cost * abs(a))
                offsets.append(D)
    order = np.argsort(costs, kind="stable")
    out = np.stack(offsets)[order]
    out.flags.writeable = False
    return out


def refine_grasp(
    points_w: NDArray[np.float64],
    T_w_tcp: Pose,
    cfg: RefineConfig | None = None,
    check: GraspCheckConfig | None = None,
) -> tuple[Pose, float]:
    """The refined grasp ``T_w_tcp' (4, 4)`` and its clearance [m] (``-inf``: no offset is clear,
    the grasp comes back unchanged). ``points_w (N, 3)`` [m]: the cloud without the robot."""
    cfg, check = cfg or RefineConfig(), check or GraspCheckConfig()
    T = np.asarray(T_w_tcp, np.float64)
    own = clearance_batch(points_w, T[None], check)[0]
    if own == check.margins[0]:
        return T, float(own)  # clear at the strictest margin: nothing to gain
    offsets = grasp_offsets(cfg)
    low, high = _hand_bounds()
    corner = np.maximum(np.abs(low), np.abs(high)) + check.margins[0]
    reach = float(np.linalg.norm(corner)) + float(np.linalg.norm(offsets[:, :3, 3], axis=1).max())
    pts = np.asarray(points_w, np.float64)
    near = pts[np.linalg.norm(pts - T[:3, 3], axis=1) < reach]  # every point a tried hand can touch
    best, best_pose = float(own), T
    for start in range(0, len(offsets), CHUNK):  # cheapest first: stop at the first strictest-margin clear
        tried = T @ offsets[start : start + CHUNK]
        clearance = clearance_batch(near, tried, check)
        top = float(clearance.max())
        if top > best:
            best, best_pose = top, tried[int(np.argmax(clearance == top))]
        if best == check.margins[0]:
            break
    return best_pose, best


def refine_gripper_stage(
    stage: Stage,
    points_w: NDArray[np.float64],
    cfg: RefineConfig | None = None,
    full_w: NDArray[np.float64] | None = None,
) -> Stage:
    """``stage`` with its grasp refined (:func:`refine_grasp`) on ``points_w``; its other frames
    moved alike. With ``full_w`` (the cloud ``points_w`` was thinned from) the refined grasp is
    kept only if it is clearer there too than the grasp it replaces, so the grasp check that orders
    the candidates on the full cloud never finds it worse. The same stage when the grasp is kept."""
    T_grasp = stage.T_action_seq[-1]
    T_new, _ = refine_grasp(points_w, T_grasp, cfg)
    if T_new is T_grasp:
        return stage
    if full_w is not None and len(full_w) > len(points_w):
        before, after = clearance_batch(full_w, np.stack([T_grasp, T_new]))
        if not after > before:
            return stage
    delta = T_new @ inverse(T_grasp)  # the world-frame correction
    return Stage.gripper(stage.task, delta @ stage.T_action_seq)


def is_placement(chain: ActionChain, i: int, env: Sequence[str | None]) -> bool:
    """Whether stage ``i`` of ``chain`` sets a rigid object down on the support: rigid, releasing
    (:func:`comok.planning.place_check.releases`) and its ``o_env`` the support."""
    return releases(chain, i) and not chain.stages[i].deformable and i < len(env) and env[i] == SUPPORT


def resting_axes(own_w: NDArray[np.float64]) -> NDArray[np.float64]:
    """The directions ``(6, 3)`` that are a face's inward normal of an object resting on the table at
    observation time, seen through its points ``own_w (N, 3)`` [m]: world up (the face it rests on),
    down, and both ways along the two horizontal principal axes of its footprint (a box's sides)."""
    xy = own_w[:, :2] - own_w[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(xy.T @ xy)  # the footprint's axes (columns)
    h = np.column_stack([vectors.T, np.zeros(2)])  # (2, 3)
    up = np.array([0.0, 0.0, 1.0])
    return np.stack([up, -up, h[0], -h[0], h[1], -h[1]])


def turn_upright(T_seq: NDArray[np.float64], axis_w: NDArray[np.float64], within_deg: float) -> NDArray[np.float64]:
    """``T_seq (K, 4, 4)`` turned about the last frame's origin by the smallest rotation taking the
    world direction ``axis_w (3,)`` to world up, when it is at most ``within_deg`` from up; else unchanged."""
    z = np.asarray(axis_w, np.float64) / np.linalg.norm(axis_w)
    cos = float(np.clip(z[2], -1.0, 1.0))
    if math.degrees(math.acos(cos)) > within_deg:
        return T_seq
    axis = np.cross(z, (0.0, 0.0, 1.0))
    sin = float(np.linalg.norm(axis))
    if sin < 1e-12:
        return T_seq
    R = so3_exp(axis / sin * math.atan2(sin, cos))  # the turn about z x up that takes z onto up
    A = np.eye(4)
    A[:3, :3] = R
    A[:3, 3] = T_seq[-1, :3, 3] - R @ T_seq[-1, :3, 3]
    return A @ T_seq


@functools.lru_cache(maxsize=8)
def _place_shifts(reach: float, step: float) -> NDArray[np.float64]:
    """Horizontal shifts ``(S, 2)`` [m] on the grid within ``reach``, shortest first (zero first)."""
    n = int(reach / step + 1e-9)
    g = step * np.arange(-n, n + 1)
    xy = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    xy = xy[np.linalg.norm(xy, axis=1) <= reach + 1e-9]
    out: NDArray[np.float64] = xy[np.argsort(np.linalg.norm(xy, axis=1), kind="stable")]
    out.flags.writeable = False
    return out


def refine_placement(
    stage: Stage,
    own_w: NDArray[np.float64],
    others_w: NDArray[np.float64],
    support_z: float | None,
    cfg: RefineConfig | None = None,
) -> Stage:
    """``stage`` (a placement) levelled, settled on the support at height ``support_z`` [m] (None:
    not settled) and moved off ``others_w (M, 3)`` [m]; ``own_w (N, 3)`` [m]: the object's observed
    points at observation time (none: unchanged)."""
    cfg = cfg or RefineConfig()
    if len(own_w) == 0:
        return stage
    seq = np.array(stage.T_action_seq)
    M = seq[-1] @ inverse(stage.T_affordance)
    ends = resting_axes(own_w) @ M[:3, :3].T  # where the motion turns each face's normal
    seq = turn_upright(seq, ends[int(np.argmax(ends[:, 2]))], cfg.level_within_deg)  # the face nearest below
    M = seq[-1] @ inverse(stage.T_affordance)
    moved = own_w @ M[:3, :3].T + M[:3, 3]
    if support_z is not None:
        dz = support_z - float(moved[:, 2].min())
        seq[:, 2, 3] += dz
        moved[:, 2] += dz
    if len(others_w):
        from scipy.spatial import cKDTree

        tree = cKDTree(others_w[:, :2])  # footprints: the horizontal positions only
        shifts = _place_shifts(cfg.place_reach, cfg.place_step)
        for start in range(0, len(shifts), CHUNK):  # shortest first: stop at the first chunk with a free shift
            tried = shifts[start : start + CHUNK]
            footprints = moved[None, :, :2] + tried[:, None, :]  # (S, N, 2)
            gap, _ = tree.query(footprints.reshape(-1, 2), distance_upper_bound=cfg.place_clearance)
            free = np.isinf(gap).reshape(len(tried), -1).all(axis=1)  # no other point within the clearance
            if free.any():
                seq[:, :2, 3] += tried[int(np.argmax(free))]
                break
    return replace(stage, T_action_seq=seq)


def _refinable(chain: ActionChain, i: int, env: Sequence[str | None], cfg: RefineConfig) -> bool:
    """Whether stage ``i`` of ``chain`` is one ``cfg`` refines: a grasp of a rigid object, or a placement."""
    stages = chain.stages
    if stages[i].is_gripper:
        return cfg.grasp and not (i + 1 < len(stages) and stages[i + 1].deformable)
    return cfg.place and is_placement(chain, i, env)


def thinned(cloud: Any, max_points: int, seed: int = 0) -> Any:
    """``cloud`` with at most ``max_points`` points: farthest-point sampling that caps the support's
    share, as the policy's input is resampled (:func:`comok.data.schema.resample_indices`,
    ``"focus"``); seeded, so the same cloud thins the same way."""
    if len(cloud) <= max_points:
        return cloud
    from comok.data.schema import resample_indices
    from comok.policy.observation import support_mask

    idx = resample_indices(
        len(cloud), max_points, np.random.default_rng(seed), "focus", cloud.points, support_mask(cloud)
    )
    keep = np.zeros(len(cloud), bool)
    keep[idx] = True
    return cloud.select(keep)


def refine_candidates(
    chains: Sequence[ActionChain],
    cloud: Any,
    env: Sequence[str | None],
    cfg: RefineConfig | None = None,
    labelled: Any = None,
) -> list[ActionChain]:
    """``chains`` refined on ``cloud`` (a :class:`~comok.sensors.PointCloud` without the robot's
    points; searched on it thinned to ``cfg.max_points``, a refined grasp kept only if the full
    cloud finds it clearer too), in the same order with the same scores; a chain nothing changed
    is returned itself. ``env[i]``: stage ``i``'s ``o_env``; placements read the instance labels of
    ``labelled`` when given (grounded regions), else ``cloud``'s."""
    from comok.planning.place_check import _PointSets

    cfg = cfg or RefineConfig()
    if not any(_refinable(chain, i, env, cfg) for chain in chains for i in range(len(chain.stages))):
        return list(chains)  # nothing to refine (a rope's chains): no thinning either
    full = np.asarray(cloud.points, np.float64)
    cloud = thinned(cloud, cfg.max_points)
    points = np.asarray(cloud.points, np.float64)
    sets = _PointSets(cloud if labelled is None else thinned(labelled, cfg.max_points))
    support_z = float(np.median(sets.points[sets.support, 2])) if sets.support.any() else None

    out = []
    for chain in chains:
        stages = list(chain.stages)
        for i, stage in enumerate(stages):
            if not _refinable(chain, i, env, cfg):
                continue
            if stage.is_gripper:
                stages[i] = refine_gripper_stage(stage, points, cfg, full)
            elif stage.manipulated in sets.cloud.names:
                own, others = sets.get(stage.manipulated, env[i])
                stages[i] = refine_placement(stage, own, others, support_z, cfg)
        unchanged = all(a is b for a, b in zip(stages, chain.stages, strict=True))
        out.append(chain if unchanged else replace(chain, stages=tuple(stages)))
    return out

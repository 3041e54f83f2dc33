"""Grasp check on the observed point cloud: does a candidate's grasp close on something, with the
open hand touching nothing?

A gripper stage ends where the fingers close. At that TCP pose ``T_w_tcp`` the check looks at the
observed cloud in the TCP frame and at the hand's boxes (:func:`comok.worlds.gripper.hand_boxes_tcp`:
palm, finger links and pads, each grown by ``margin`` on every side: a clearance the
occluded far side of an object and sensor noise ask for) at a range of
pre-grasp openings from fully open down to ``min_opening``. A grasp is *clear* when at some opening

- no more than ``max_collisions`` cloud points lie inside the hand's boxes (the open hand would
  push into the table or the object), and
- at least ``min_points`` cloud points lie in the closing region between the pads (the box the
  pads sweep when they close: ``|x| <= pad half width``, ``|y| < opening / 2``, ``|z| <= pad half height``).

It needs only points: no labels, no meshes, so it runs on any sensor's cloud (the robot's own
points must be removed first). It complements the motion planner, whose straight approach moves
let the hand touch on purpose. A chain's *clearance* is the largest margin of a ladder at which
all its grasps are clear; :func:`rank_by_grasp_check` orders candidates by clearance, keeping the
policy's order among equal ones, so grasps with room to spare are planned first and grasps that
are not clear at all last.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse
from comok.worlds.gripper import MAX_OPENING, PAD_HALF, hand_boxes_tcp

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class GraspCheckConfig:
    """Attributes: margins [m] the hand's boxes grow by, strictest first (the ranking's tiers);
    min_points in the closing region; max_collisions: cloud points allowed inside the hand;
    openings: pre-grasp openings tried, from fully open down to min_opening [m].

    The default ladder was chosen on held-out scenes 0..19 of grasp and stable placement;
    ``benchmarks/bench_grasp_check.py`` measures how it sorts the policy's candidates."""

    margins: tuple[float, ...] = (0.007, 0.004, 0.002, 0.0)
    min_points: int = 3
    max_collisions: int = 0
    openings: int = 9
    min_opening: float = 0.01

    def __post_init__(self) -> None:
        if not self.margins or any(not -PAD_HALF[1] < m <= 0.02 for m in self.margins):
            raise InvalidInputError("margins", f"each must be in (-{PAD_HALF[1]}, 0.02] m, got {self.margins!r}")
        if list(self.margins) != sorted(self.margins, reverse=True):
            raise InvalidInputError("margins", f"must be strictest (largest) first, got {self.margins!r}")
        for name, low in (("min_points", 0), ("max_collisions", 0), ("openings", 1)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < low:
                raise InvalidInputError(name, f"must be an integer >= {low}, got {value!r}")
        if not 0.0 < self.min_opening <= MAX_OPENING:
            raise InvalidInputError("min_opening", f"must be in (0, {MAX_OPENING}] m, got {self.min_opening!r}")


@dataclass(frozen=True)
class GraspCheck:
    """The outcome at one grasp: clear or not, the opening [m] that made it clear (or the widest),
    and the points inside the hand and between the pads at that opening."""

    clear: bool
    opening: float
    colliding: int
    between: int


def check_grasp(
    points_w: NDArray[np.float64], T_w_tcp: Pose, cfg: GraspCheckConfig | None = None, margin: float = 0.0
) -> GraspCheck:
    """Check one grasp: ``points_w (N, 3)`` [m] world-frame cloud without the robot, ``T_w_tcp
    (4, 4)``, the hand's boxes grown by ``margin`` [m]."""
    cfg = cfg or GraspCheckConfig()
    return _check_near(_near_hand(points_w, T_w_tcp, margin), cfg, margin)


def grasp_clearance(points_w: NDArray[np.float64], T_w_tcp: Pose, cfg: GraspCheckConfig | None = None) -> float:
    """The largest of ``cfg.margins`` [m] at which the grasp at ``T_w_tcp`` is clear, ``-inf`` if none."""
    pts = np.asarray(points_w, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError("points_w", f"shape {pts.shape}, expected (N, 3)")
    return float(clearance_batch(pts, np.asarray(T_w_tcp, np.float64)[None], cfg)[0])


def clearance_batch(
    points_w: NDArray[np.float64], T_w_tcp: NDArray[np.float64], cfg: GraspCheckConfig | None = None
) -> NDArray[np.float64]:
    """The grasp check's clearance (:func:`comok.planning.grasp_check.grasp_clearance`) at each of
    the poses ``T_w_tcp (P, 4, 4)``: per pose the largest of ``cfg.margins`` [m] at which it is
    clear, ``-inf`` if none. ``(P,)``.

    Only point-pose pairs inside the hand's box grown by the largest margin are tested. For each
    pair and opening the test computes the margin the hand's boxes would need to reach the point,
    ``min over boxes of max(|dx| - hx, |dy| - hy, |dz| - hz)``; the point is inside the hand grown by
    ``m`` when that is below ``m``, so every margin of the ladder reads the same array."""
    cfg = cfg or GraspCheckConfig()
    T = np.asarray(T_w_tcp, np.float64)
    P = len(T)
    out = np.full(P, -np.inf)
    pts = np.asarray(points_w, np.float64)
    if P == 0 or len(pts) == 0:
        return out
    T_tcp_w = inverse(T)
    p = pts[None] @ T_tcp_w[:, :3, :3].transpose(0, 2, 1) + T_tcp_w[:, None, :3, 3]  # (P, N, 3)
    low, high = _hand_bounds()
    pose, idx = np.nonzero(np.all((p > low - cfg.margins[0]) & (p < high + cfg.margins[0]), axis=-1))
    if len(pose) == 0:
        return out  # nothing near any hand: nothing between the pads either
    q = p[pose, idx]  # (K, 3): the pairs that can touch the hand; pose ascending
    poses, starts = np.unique(pose, return_index=True)
    widths, centres, halves = _opening_boxes(cfg.openings, cfg.min_opening)
    # The hand is mirror-symmetric about its y = 0 plane (hand_boxes_tcp: palm, then the left link
    # and pad, then their mirror images), so a finger box is reached from |y| by its left twin.
    abs_y = np.abs(q[:, 1])[:, None]  # (K, 1)
    palm = (np.abs(q - centres[0, 0]) - halves[0, 0]).max(axis=1)  # (K,): the same at every opening
    need = np.repeat(palm[:, None], len(widths), axis=1)
    for b in (1, 2):
        c, h = centres[:, b], halves[:, b]  # (O, 3); x and z the same at every opening
        xz = np.maximum(np.abs(q[:, 0] - c[0, 0]) - h[0, 0], np.abs(q[:, 2] - c[0, 2]) - h[0, 2])  # (K,)
        np.minimum(need, np.maximum(xz[:, None], np.abs(abs_y - c[:, 1]) - h[:, 1]), out=need)
    slab = (np.abs(q[:, 0]) <= PAD_HALF[0]) & (np.abs(q[:, 2]) <= PAD_HALF[2])
    between = slab[:, None] & (np.abs(q[:, 1])[:, None] < widths / 2)  # (K, O)

    def per_pose(flags: NDArray[np.bool_]) -> NDArray[np.int64]:
        counts = np.zeros((P, flags.shape[1]), np.int64)
        counts[poses] = np.add.reduceat(flags.astype(np.int32), starts, axis=0)
        return counts

    enough = per_pose(between) >= cfg.min_points  # (P, O)
    nearest = np.full((P, len(widths)), np.inf)  # (P, O): with no collision allowed, one minimum per pose
    nearest[poses] = np.minimum.reduceat(need, starts, axis=0)
    for margin in cfg.margins:  # strictest first: a pose keeps the first margin it is clear at
        free = nearest >= margin if cfg.max_collisions == 0 else per_pose(need < margin) <= cfg.max_collisions
        clear = (free & enough).any(axis=1)
        out[clear & np.isinf(out)] = margin
    return out


def _near_hand(points_w: NDArray[np.float64], T_w_tcp: Pose, margin: float) -> NDArray[np.float64]:
    """The points ``(M, 3)`` in the TCP frame that the hand grown by ``margin`` could touch."""
    pts = np.asarray(points_w, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InvalidInputError("points_w", f"shape {pts.shape}, expected (N, 3)")
    T_tcp_w = inverse(np.asarray(T_w_tcp, np.float64))
    p = pts @ T_tcp_w[:3, :3].T + T_tcp_w[:3, 3]
    low, high = _hand_bounds()
    near: NDArray[np.float64] = p[np.all((p > low - margin) & (p < high + margin), axis=1)]
    return near


@functools.lru_cache(maxsize=1)
def _hand_bounds() -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Corners ``(3,)`` [m] of the TCP-frame box that holds the hand at every opening."""
    boxes = [hand_boxes_tcp(w) for w in (0.0, MAX_OPENING)]
    low = np.min([c - h for c, h in boxes], axis=(0, 1))
    high = np.max([c + h for c, h in boxes], axis=(0, 1))
    return low, high


@functools.lru_cache(maxsize=8)
def _opening_boxes(openings: int, min_opening: float) -> tuple[NDArray[np.float64], ...]:
    """The tried openings ``(O,)`` [m], widest first, and the hand's box centres and half extents
    at each ``(O, 5, 3)`` [m] (read-only: shared by every call)."""
    widths = np.linspace(MAX_OPENING, min_opening, openings)
    boxes = [hand_boxes_tcp(float(w)) for w in widths]
    out = (widths, np.stack([c for c, _ in boxes]), np.stack([h for _, h in boxes]))
    for array in out:
        array.flags.writeable = False
    return out


def _check_near(p: NDArray[np.float64], cfg: GraspCheckConfig, margin: float) -> GraspCheck:
    """The check on points ``p (M, 3)`` in the TCP frame: the widest opening that is clear, else
    the figures at the widest opening. All openings are tested in one broadcast."""
    widths, centres, halves = _opening_boxes(cfg.openings, cfg.min_opening)
    inside = np.all(np.abs(p[:, None, None, :] - centres) < halves + margin, axis=-1).any(axis=-1)  # (M, O)
    colliding = inside.sum(axis=0)
    slab = (np.abs(p[:, 0]) <= PAD_HALF[0]) & (np.abs(p[:, 2]) <= PAD_HALF[2])  # the pads' sweep, any opening
    between = (slab[:, None] & (np.abs(p[:, 1])[:, None] < widths / 2)).sum(axis=0)  # (O,)
    clear = (colliding <= cfg.max_collisions) & (between >= cfg.min_points)
    k = int(np.argmax(clear))  # the first (widest) clear opening; 0 when none is clear
    return GraspCheck(bool(clear[k]), float(widths[k]), int(colliding[k]), int(between[k]))


def chain_grasps(chain: ActionChain) -> list[Pose]:
    """The TCP pose where each gripper stage of ``chain`` closes: its last frame. ``[(4, 4), ...]``"""
    return [np.asarray(s.T_action_seq[-1], np.float64) for s in chain.stages if s.is_gripper]


def chain_clearance(chain: ActionChain, points_w: NDArray[np.float64], cfg: GraspCheckConfig | None = None) -> float:
    """The largest of ``cfg.margins`` [m] at which every grasp of ``chain`` is clear; ``-inf`` if
    one is not clear even at the smallest, ``inf`` for a chain without grasps."""
    return min((grasp_clearance(points_w, T, cfg) for T in chain_grasps(chain)), default=math.inf)


def rank_by_grasp_check(
    chains: Sequence[ActionChain], points_w: NDArray[np.float64], cfg: GraspCheckConfig | None = None
) -> tuple[list[ActionChain], list[float]]:
    """``chains`` reordered by their grasps' clearance (largest first), keeping the given order
    among equal clearances; and the reordered chains' clearances [m]."""
    clearance = [chain_clearance(c, points_w, cfg) for c in chains]
    order = sorted(range(len(chains)), key=lambda i: -clearance[i])  # stable: keeps the ranking inside a tier
    return [chains[i] for i in order], [clearance[i] for i in order]

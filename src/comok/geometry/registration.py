"""Rigid registration of two point sets: trimmed point-to-point ICP.

Used by the closed loop (:mod:`comok.execution.closed_loop`) to track a held object: its points
from the first observation, moved with the hand, against its points seen again. Both sets are
partial views of one rigid surface; the overlap is incomplete (the fingers hide some, a new view
shows others), so each iteration keeps only the pairs closer than a gate that shrinks from
``max_distance`` to ``min_distance``, and the update is the least-squares rigid motion of those
pairs (Kabsch: SVD of their cross-covariance, the reflection case folded back into a rotation).
Pairs are taken both ways (each source point's nearest target point and each target point's
nearest source point): one-way pairs let a surface seen from a new side slide over the old view,
pulled by where the two views happen to be sampled densely. On a mug's symmetric body, rotation
about its axis is seen only through the handle, and the two-way pairs hold that rotation better.
``benchmarks/bench_execution.py --closed-loop`` tables the tracking's error against the
simulator's true pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class Registration:
    """Attributes: T: the motion ``(4, 4)`` taking the source onto the target (world frame, applied
    on the left); rms [m] of the kept pairs at the last iteration; inliers: their share of the
    source points; iterations run."""

    T: Pose
    rms: float
    inliers: float
    iterations: int


def kabsch(a: NDArray[np.float64], b: NDArray[np.float64]) -> Pose:
    """The rigid motion ``T (4, 4)`` minimising ``sum |T a_i - b_i|^2`` over pairs ``(N, 3)``."""
    ca, cb = a.mean(0), b.mean(0)
    H = (a - ca).T @ (b - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])  # no reflections
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cb - R @ ca
    return T


def icp(
    source: NDArray[np.float64],
    target: NDArray[np.float64],
    max_distance: float = 0.01,
    min_distance: float = 0.003,
    iterations: int = 30,
    tol: float = 1e-5,
    two_way: bool = True,
) -> Registration:
    """Register ``source (N, 3)`` onto ``target (M, 3)`` [m], starting at the identity (move the
    source to the best prior guess first). The pair gate shrinks geometrically from
    ``max_distance`` to ``min_distance`` [m] over the first half of the iterations; stops when an
    update moves no point by more than ``tol`` [m]. ``two_way``: pairs both ways (see the module
    docstring), else only each source point's nearest target point."""
    src = np.asarray(source, np.float64)
    dst = np.asarray(target, np.float64)
    for name, pts in (("source", src), ("target", dst)):
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
            raise InvalidInputError(f"icp.{name}", f"needs at least 3 points of shape (N, 3), got {pts.shape}")
        if not np.isfinite(pts).all():
            raise InvalidInputError(f"icp.{name}", "holds NaN or infinite points", "drop them first")
    if not 0 < min_distance <= max_distance:
        raise InvalidInputError("icp", f"need 0 < min_distance <= max_distance, got {min_distance}, {max_distance}")
    from scipy.spatial import cKDTree

    tree = cKDTree(dst)
    rows = np.arange(len(dst))
    T = np.eye(4)
    moved = src
    half = max(1, iterations // 2)
    rms, share, it = float("nan"), 0.0, 0
    for it in range(1, iterations + 1):
        gate = max(min_distance, max_distance * (min_distance / max_distance) ** (min(it - 1, half) / half))
        d, j = tree.query(moved, k=1)
        back_d, back_j = cKDTree(moved).query(dst, k=1)
        keep, back = d <= gate, (back_d <= gate) & two_way
        share = float(keep.mean())
        if keep.sum() < 3:
            break
        rms = float(np.sqrt(np.mean(d[keep] ** 2)))
        a = np.concatenate((moved[keep], moved[back_j[back]]))
        b = np.concatenate((dst[j[keep]], dst[rows[back]]))
        step = kabsch(a, b)
        updated = moved @ step[:3, :3].T + step[:3, 3]
        shift = float(np.linalg.norm(updated - moved, axis=1).max())
        moved, T = updated, step @ T
        if shift < tol and gate <= min_distance:
            break
    return Registration(T, rms, share, it)

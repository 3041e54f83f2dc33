"""Synthetic clouds and grasp poses shared by the point-cloud check tests."""

from __future__ import annotations

import numpy as np


def box_surface(
    half: tuple[float, float, float], centre: tuple[float, float, float], n: int, rng: np.random.Generator
) -> np.ndarray:
    """``n`` points drawn by ``rng`` over the faces of an axis-aligned box [m]."""
    h = np.asarray(half)
    p = rng.uniform(-1.0, 1.0, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return p * h + np.asarray(centre)

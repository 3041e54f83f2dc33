"""Rigid registration: Kabsch is exact on noise-free pairs, ICP recovers a small motion of a partial
view, and bad input is refused."""

from __future__ import annotations

import numpy as np
import pytest

from comok.errors import InvalidInputError
from comok.geometry.numpy_api import random_se3
from comok.geometry.registration import icp, kabsch


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def l_shape(n: int, seed: int = 0) -> np.ndarray:
    """Points on two perpendicular plates and a peg: no symmetry an ICP could slide along [m]."""
    rng = np.random.default_rng(seed)
    a = np.column_stack([rng.uniform(0, 0.08, n), rng.uniform(0, 0.04, n), np.zeros(n)])
    b = np.column_stack([np.zeros(n), rng.uniform(0, 0.04, n), rng.uniform(0, 0.06, n)])
    c = np.column_stack(
        [rng.uniform(0.05, 0.06, n // 4), rng.uniform(0.03, 0.035, n // 4), rng.uniform(0, 0.03, n // 4)]
    )
    return np.concatenate([a, b, c])


@pytest.mark.parametrize("seed", range(5))
def test_kabsch_recovers_any_rigid_motion_exactly(seed: int) -> None:
    T = random_se3(1, translation_std=0.5, seed=seed)[0]
    p = np.random.default_rng(seed).normal(size=(50, 3))
    est = kabsch(p, apply(T, p))
    assert np.allclose(est, T, atol=1e-9)
    assert np.linalg.det(est[:3, :3]) == pytest.approx(1.0)


def test_kabsch_never_returns_a_reflection() -> None:
    p = np.random.default_rng(1).normal(size=(30, 3))
    mirrored = p * np.array([1.0, 1.0, -1.0])
    assert np.linalg.det(kabsch(p, mirrored)[:3, :3]) == pytest.approx(1.0)


@pytest.mark.parametrize("two_way", [False, True])
def test_icp_recovers_a_small_motion_between_two_partial_views(two_way: bool) -> None:
    shape = l_shape(800)
    truth = np.eye(4)
    angle = np.radians(6.0)
    truth[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    truth[:3, 3] = [0.006, -0.004, 0.003]
    rng = np.random.default_rng(2)
    source = shape[rng.random(len(shape)) < 0.8]  # two different subsets of the surface
    target = apply(truth, shape[rng.random(len(shape)) < 0.8]) + rng.normal(0, 2e-4, (1, 3))
    reg = icp(source, target, max_distance=0.03, min_distance=0.002, iterations=60, two_way=two_way)
    error = np.linalg.norm(apply(reg.T, shape) - apply(truth, shape), axis=1).mean()
    assert error < 1e-3, error  # [m]
    assert reg.inliers > 0.7 and reg.rms < 2e-3


def test_icp_refuses_bad_input() -> None:
    good = l_shape(20)
    with pytest.raises(InvalidInputError, match="at least 3 points"):
        icp(good[:2], good)
    with pytest.raises(InvalidInputError, match=r"\(N, 3\)"):
        icp(good[:, :2], good)
    bad = good.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        icp(good, bad)
    with pytest.raises(InvalidInputError, match="min_distance"):
        icp(good, good, max_distance=0.001, min_distance=0.01)

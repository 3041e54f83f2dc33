"""The release check on a synthetic labelled cloud: a box set down on free table, on an obstacle,
on its own environment; ordering, ropes and unlabelled clouds."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comok.action import ActionChain, Stage
from comok.action.examples import translation
from comok.errors import InvalidInputError
from comok.planning.place_check import PlaceCheckConfig, demote_blocked, near_count, release_blocked, release_overlaps
from comok.sensors import PointCloud

NAMES = ("box", "obstacle", "rack", "table")


def cube(centre: tuple[float, float, float], half: float, n: int = 6) -> np.ndarray:
    """Surface-and-inside grid points of a cube ``(n^3, 3)``."""
    g = np.linspace(-half, half, n)
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(centre)


def scene() -> PointCloud:
    """A 4 cm box at (0.3, 0, 0.02), a 4 cm obstacle at (0.5, 0, 0.02), a rack post at (0.3, 0.3),
    on a table plane at z = 0."""
    g = np.linspace(0.0, 0.8, 41)
    table = np.stack(np.meshgrid(g, g - 0.4, indexing="ij"), -1).reshape(-1, 2)
    table = np.concatenate([table, np.zeros((len(table), 1))], 1)
    parts = [cube((0.3, 0.0, 0.02), 0.02), cube((0.5, 0.0, 0.02), 0.02), cube((0.3, 0.3, 0.05), 0.01), table]
    instance = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    return PointCloud(np.concatenate(parts).astype(np.float32), instance, NAMES)


def place_at(x: float, y: float, z: float = 0.0, deformable: bool = False) -> ActionChain:
    """Grasp the box, then move its bottom centre (0.3, 0, 0) to ``(x, y, z)`` and let go."""
    grasp = Stage.gripper("grasp the box", np.stack([translation(0.3, 0.0, 0.2), translation(0.3, 0.0, 0.05)]))
    goal = np.stack([translation(x, y, z + 0.05), translation(x, y, z)])
    place = Stage.held("place the box", "box", translation(0.3, 0.0, 0.0), goal, deformable=deformable)
    return ActionChain((grasp, place))


def test_release_on_free_table_is_clear_and_on_the_obstacle_is_blocked() -> None:
    cloud = scene()
    env = [None, "table"]
    assert release_overlaps(place_at(0.1, -0.2), cloud, env) == [0]
    assert not release_blocked(place_at(0.1, -0.2), cloud, env)
    on_obstacle = place_at(0.5, 0.0, 0.04)  # on top of it: the box's bottom layer meets its top layer
    assert release_overlaps(on_obstacle, cloud, env)[0] > 2
    assert release_blocked(on_obstacle, cloud, env)
    assert release_blocked(place_at(0.51, 0.0), cloud, env)  # into it
    # staying where it is touches nothing but the table and itself
    assert not release_blocked(place_at(0.3, 0.0), cloud, env)


def test_the_stage_environment_may_be_touched() -> None:
    cloud = scene()
    onto_rack = place_at(0.3, 0.3, 0.06)
    assert release_blocked(onto_rack, cloud, [None, "table"])
    assert not release_blocked(onto_rack, cloud, [None, "rack"])


def test_margin_decides_what_counts_as_near() -> None:
    cloud = scene()
    beside = place_at(0.457, 0.0)  # box side at 0.477, obstacle side at 0.48: 3 mm apart
    assert release_blocked(beside, cloud, [None, "table"], PlaceCheckConfig(margin=0.005))
    assert not release_blocked(beside, cloud, [None, "table"], PlaceCheckConfig(margin=0.002))


def test_blocked_candidates_go_last_in_order() -> None:
    cloud = scene()
    chains = [place_at(0.5, 0.0, 0.04), place_at(0.1, -0.2), place_at(0.51, 0.0), place_at(0.1, 0.2)]
    ordered, blocked = demote_blocked(chains, cloud, [None, "table"])
    assert [chains.index(c) for c in ordered] == [1, 3, 0, 2]
    assert blocked == [False, False, True, True]


def test_ropes_and_unlabelled_clouds_are_not_checked() -> None:
    cloud = scene()
    assert release_overlaps(place_at(0.51, 0.0, deformable=True), cloud, [None, "table"]) == []
    plain = PointCloud(cloud.points, np.full(len(cloud), -1), ())
    assert release_overlaps(place_at(0.51, 0.0), plain, [None, "table"]) == []


def test_config_is_validated() -> None:
    with pytest.raises(InvalidInputError, match="margin"):
        PlaceCheckConfig(margin=0.0)
    with pytest.raises(InvalidInputError, match="max_points"):
        PlaceCheckConfig(max_points=-1)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.001, 0.2))
def test_near_count_matches_brute_force(seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(-0.2, 0.2, (40, 3)), rng.uniform(-0.3, 0.3, (300, 3))
    brute = int((np.linalg.norm(b[:, None] - a[None], axis=-1).min(1) <= radius).sum())
    assert near_count(a, b, radius) == brute

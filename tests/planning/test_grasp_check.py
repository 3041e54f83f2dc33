"""The point-cloud grasp check: clear grasps, grasps into the table or past a too-wide object,
grasps on nothing, the ranking it gives, and its settings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.errors import InvalidInputError
from comok.planning.grasp_check import (
    GraspCheckConfig,
    chain_clearance,
    chain_grasps,
    check_grasp,
    rank_by_grasp_check,
)
from comok.worlds.gripper import MAX_OPENING

from .clouds import box_surface

RNG = np.random.default_rng(0)


def _box_surface(half: tuple[float, float, float], centre: tuple[float, float, float], n: int = 4000) -> np.ndarray:
    return box_surface(half, centre, n, RNG)


def _table(z: float = 0.0, step: float = 0.004) -> np.ndarray:
    g = np.arange(-0.15, 0.15, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def _top_down(x: float, y: float, z: float) -> np.ndarray:
    """TCP pose pointing down (approach -z of the world), fingers closing along world y."""
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


# A 4 cm wide, 10 cm tall box standing on the table at the origin.
BOX = _box_surface((0.02, 0.02, 0.05), (0.0, 0.0, 0.05))
SCENE = np.concatenate([BOX, _table()])


def test_a_grasp_around_the_box_is_clear() -> None:
    result = check_grasp(SCENE, _top_down(0.0, 0.0, 0.08))
    assert result.clear and result.colliding == 0 and result.between >= 3
    assert result.opening == pytest.approx(MAX_OPENING)


def test_fingers_in_the_table_or_in_the_object_are_not_clear() -> None:
    into_table = check_grasp(SCENE, _top_down(0.0, 0.0, 0.005))  # pads reach 7.5 mm below the table top
    assert not into_table.clear and into_table.colliding > 0
    off_centre = check_grasp(SCENE, _top_down(0.0, 0.04, 0.08))  # the left finger lands inside the box
    assert not off_centre.clear and off_centre.colliding > 0


def test_a_box_wider_than_the_stroke_or_no_object_is_not_clear() -> None:
    wide = np.concatenate([_box_surface((0.02, 0.06, 0.05), (0.0, 0.0, 0.05)), _table()])
    assert not check_grasp(wide, _top_down(0.0, 0.0, 0.08)).clear
    empty_air = check_grasp(SCENE, _top_down(0.3, 0.3, 0.2))
    assert not empty_air.clear and empty_air.between == 0


def test_a_narrower_opening_clears_a_neighbour() -> None:
    # A second box 3.5 cm beside the first: the fully open left finger would hit it; a narrower one does not.
    neighbour = _box_surface((0.02, 0.005, 0.05), (0.0, 0.062, 0.05))
    result = check_grasp(np.concatenate([SCENE, neighbour]), _top_down(0.0, 0.0, 0.08))
    assert result.clear and result.opening < MAX_OPENING


def test_margin_makes_the_check_stricter() -> None:
    low = np.concatenate([_box_surface((0.02, 0.02, 0.015), (0.0, 0.0, 0.015)), _table()])
    T = _top_down(0.0, 0.0, 0.018)  # the finger links' tips end 3 mm above the table top
    assert check_grasp(low, T).clear
    assert not check_grasp(low, T, margin=0.005).clear


def test_ranking_puts_clear_grasps_first_and_keeps_the_order_within_groups() -> None:
    def grasp_chain(T: np.ndarray, score: float) -> ActionChain:
        pre = T.copy()
        pre[2, 3] += 0.1
        return ActionChain((Stage.gripper("grasp the box", np.stack([pre, T])),), score=score)

    # Into the table; clear with room to spare; clear with only 3 mm beside the finger link tips.
    bad, good, tight = _top_down(0.0, 0.0, 0.005), _top_down(0.0, 0.0, 0.03), _top_down(0.0, 0.0, 0.018)
    scene = np.concatenate([_box_surface((0.02, 0.02, 0.015), (0.0, 0.0, 0.015)), _table()])
    scores = (5.0, 4.0, 3.0, 2.0, 1.0)
    chains = [grasp_chain(T, s) for T, s in zip((bad, tight, good, bad, good), scores, strict=True)]
    ranked, clearance = rank_by_grasp_check(chains, scene)
    assert [c.score for c in ranked] == [3.0, 1.0, 4.0, 5.0, 2.0]
    assert clearance[0] == clearance[1] == 0.007 and clearance[2] == 0.002
    assert clearance[3] == clearance[4] == -math.inf
    np.testing.assert_allclose(chain_grasps(chains[2])[0], good)
    no_grasp = ActionChain((Stage.held("place", "box", np.eye(4), np.eye(4)[None]),), T_w_ee_grasp=np.eye(4))
    assert chain_clearance(no_grasp, scene) == math.inf


def test_held_stages_are_not_grasps() -> None:
    T = _top_down(0.0, 0.0, 0.08)
    chain = ActionChain((Stage.gripper("grasp", T[None]), Stage.held("place", "box", np.eye(4), np.eye(4)[None])))
    assert len(chain_grasps(chain)) == 1


@pytest.mark.parametrize(
    "kwargs",
    [
        {"margins": (-0.01,)},
        {"margins": (0.5,)},
        {"margins": (0.0, 0.004)},
        {"margins": ()},
        {"min_points": -1},
        {"max_collisions": 1.5},
        {"openings": 0},
        {"min_opening": 0.0},
    ],
)
def test_bad_settings_name_the_setting(kwargs: dict[str, object]) -> None:
    with pytest.raises(InvalidInputError, match=next(iter(kwargs))):
        GraspCheckConfig(**kwargs)  # type: ignore[arg-type]


def test_bad_points_are_refused() -> None:
    with pytest.raises(InvalidInputError, match="points_w"):
        check_grasp(np.zeros((5, 2)), np.eye(4))

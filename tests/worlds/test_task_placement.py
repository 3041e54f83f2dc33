"""The stable-placement task world: expert and perturbed chains, ground-truth frames, sampling.

Held-out scenes 0 (a box on a side face), 3 (a tripod) and 7 (a bottle), each with five obstacles,
are executed with the floating gripper.
"""

from __future__ import annotations

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.action.examples import translation
from comok.errors import ComokError
from comok.worlds.tasks import run_expert, stable_placement
from comok.worlds.tasks.base import TaskScene

Truth = tuple[TaskScene, list[ActionChain]]

SEEDS = (0, 3, 7)


@pytest.fixture(scope="module", params=SEEDS)
def scene_and_truth(request: pytest.FixtureRequest) -> Truth:
    scene = stable_placement.sample(request.param)
    return scene, stable_placement.ground_truth(scene)


def test_expert_succeeds_and_perturbed_chain_fails(scene_and_truth: Truth) -> None:
    scene, chains = scene_and_truth
    assert chains, "no ground-truth chain"
    rng = np.random.default_rng(scene.seed)
    chain = chains[int(rng.integers(len(chains)))]
    result = run_expert(stable_placement.sample(scene.seed), chain)
    assert result.success, result.reason
    perturbed = run_expert(stable_placement.sample(scene.seed), stable_placement.perturb(chain, rng))
    assert not perturbed.success, perturbed.reason


def test_ground_truth_frames_lie_on_the_geometry(scene_and_truth: Truth) -> None:
    scene, chains = scene_and_truth
    obj, info = scene.info["object"], scene.info
    stable = info["T_w_obj"] @ scene.world.objects[obj].frame("stable").reshape(-1, 4, 4)
    check = scene.world.scratch()
    assert 0 < len(chains) <= stable_placement.MAX_CHAINS
    assert stable_placement.placement_set(scene).size_bound() >= len(chains)
    for chain in chains[:60]:
        assert chain.describe() == f"gripper(K=2) -> {obj}(K=2)"
        place = chain.stages[1]
        # the keypoint is one of the object's stable frames at scene time
        assert min(np.abs(place.T_affordance - T).max() for T in stable) < 1e-9
        T_pre, T_place = place.T_action_seq
        assert abs(T_place[2, 3]) < 1e-12 and np.allclose(T_place[:3, 2], (0.0, 0.0, 1.0))  # on the table, z up
        np.testing.assert_allclose(T_pre, translation(0.0, 0.0, stable_placement.PRE_PLACE) @ T_place, atol=1e-12)
        # moved by dT, the object stands on the table on that face, clear of the obstacles
        check.set_pose(obj, place.object_motion()[1] @ info["T_w_obj"])
        assert abs(check.lowest_point(obj)) < 2e-3
        assert not check.contacts(obj, info["obstacles"])


def test_three_criteria_judge_placements_without_physics(scene_and_truth: Truth) -> None:
    scene, chains = scene_and_truth
    rng = np.random.default_rng(scene.seed)
    scratch = scene.world.scratch()
    T_before = scene.world.pose(scene.info["object"])
    for chain in chains[:20]:
        result = stable_placement.placement_criteria(scene, chain, scratch)
        assert result.success, result.reason
        assert stable_placement.criterion_failed(result) is None
        assert result.figures["height_m"] < 1e-9 and result.figures["tilt_deg"] < 1e-3
        wrong = stable_placement.placement_criteria(scene, stable_placement.perturb(chain, rng))
        assert not wrong.success
        # a box perturbed is moved off the table, the others tilted over and raised
        expected = {"off the table"} if scene.info["object"] == "box" else {"tilt", "height"}
        assert stable_placement.criterion_failed(wrong) in expected
    np.testing.assert_array_equal(scene.world.pose(scene.info["object"]), T_before)  # the scene is not disturbed
    grasp, place = chains[0].stages
    lifted = Stage.held(place.task, place.manipulated, place.T_affordance, translation(0, 0, 0.02) @ place.T_action_seq)
    result = stable_placement.placement_criteria(scene, ActionChain((grasp, lifted)))
    assert not result.success and "does not stand" in result.reason
    assert stable_placement.criterion_failed(result) == "height"
    stay = Stage.held(place.task, place.manipulated, place.T_affordance, place.T_affordance[None])
    result = stable_placement.placement_criteria(scene, ActionChain((grasp, stay)))
    assert not result.success and "not placed" in result.reason
    assert stable_placement.criterion_failed(result) == "not placed"
    # onto an obstacle's spot, the object's lowest primitive on the obstacle's centre (a tripod's leg,
    # not the gap between its legs): the placement point on the table, the object inside the obstacle
    ox, oy, _ = scene.info["obstacle_discs"][0]
    T_w_placed = place.object_motion()[-1] @ scene.info["T_w_obj"]
    centres = np.array([(T_w_placed @ g.T_obj_geom)[:3, 3] for g in scene.world.objects[place.manipulated].geoms])
    T_place = translation(*(np.array([ox, oy]) - centres[np.argmin(centres[:, 2]), :2]), 0.0) @ place.T_action_seq[-1]
    onto = Stage.held(place.task, place.manipulated, place.T_affordance, T_place[None])
    result = stable_placement.placement_criteria(scene, ActionChain((grasp, onto)))
    assert not result.success and "penetrates an obstacle" in result.reason
    assert stable_placement.criterion_failed(result) == "obstacle"


def test_leaving_the_object_where_it_stands_is_no_placement() -> None:
    scene = stable_placement.sample(3)
    result = stable_placement.check_success(scene)
    assert not result.success and "not placed" in result.reason


def test_sampling_is_reproducible() -> None:
    a, b, c = (stable_placement.sample(s, gripper=False) for s in (5, 5, 6))
    assert a.info["obstacles"] == b.info["obstacles"] and len(a.info["obstacles"]) == stable_placement.NUM_OBSTACLES
    for name in (a.info["object"], *a.info["obstacles"]):
        np.testing.assert_array_equal(a.world.pose(name), b.world.pose(name))
    assert not np.allclose(a.info["T_w_obj"], c.info["T_w_obj"])


@pytest.mark.parametrize(("seed", "split"), [(-3, "heldout"), ("1", "heldout"), (0, "validation")])
def test_bad_arguments_raise(seed: object, split: str) -> None:
    with pytest.raises(ComokError):
        stable_placement.sample(seed, split)  # type: ignore[arg-type]

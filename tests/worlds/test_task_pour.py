"""The pour task world: reproducible scenes, frames on the geometry, the ground-truth set, and the
physics check (an expert ground-truth chain pours and places; perturbed chains do not pour).

Scenes are held-out seeds 3 (mug 5, container 2) and 9 (mug 10, container 0).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.action.examples import rotation
from comok.errors import InvalidInputError
from comok.worlds.tasks import pour, run_expert, sample_scene
from comok.worlds.tasks.base import TaskScene

SEEDS = (3, 9)


@pytest.fixture(scope="module")
def scenes() -> dict[int, TaskScene]:
    return {seed: pour.sample(seed) for seed in SEEDS}


@pytest.fixture(scope="module")
def truths(scenes: dict[int, TaskScene]) -> dict[int, list[ActionChain]]:
    return {seed: pour.ground_truth(scene) for seed, scene in scenes.items()}


def test_sampling_is_reproducible(scenes: dict[int, TaskScene]) -> None:
    a, b = scenes[3], sample_scene("pour", 3)
    assert (a.info["mug_index"], a.info["container_index"]) == (b.info["mug_index"], b.info["container_index"])
    np.testing.assert_allclose(a.info["T_w_mug"], b.info["T_w_mug"], atol=1e-12)
    np.testing.assert_allclose(a.info["place_xy"], b.info["place_xy"])
    for name in a.info["drops"]:
        np.testing.assert_allclose(a.world.pose(name), b.world.pose(name), atol=1e-12)
    assert len(a.info["drops"]) == pour.NUM_DROPS
    assert a.task == "pour" and len(a.stage_texts) == 3 and a.manipulated == ("gripper", "mug", "mug")
    c = pour.sample(4, split="train")
    assert c.split == "train" and not np.allclose(c.info["T_w_mug"], a.info["T_w_mug"])


def test_frames_lie_on_the_geometry(scenes: dict[int, TaskScene]) -> None:
    for scene in scenes.values():
        mug = scene.world.objects["mug"]
        p = mug.params
        T_mug_lip = mug.frame("rim")[0]
        # the lip: on the rim top, mid-wall, opposite the handle (+x), z along the mug axis
        assert T_mug_lip[2, 3] == pytest.approx(p["height"])
        assert math.hypot(*T_mug_lip[:2, 3]) == pytest.approx(p["radius"] + p["taper"] - p["wall"] / 2)
        assert T_mug_lip[0, 3] < 0 and T_mug_lip[1, 3] == pytest.approx(0.0)
        T_w_mug = scene.info["T_w_mug"]
        assert (T_w_mug @ T_mug_lip)[2, 3] == pytest.approx(p["height"], abs=2e-3)  # the mug stands
        assert pour.tilt_of(T_w_mug @ mug.frame("bottom")[0]) < math.radians(1.0)
        container = scene.world.objects["container"]
        T_w_opening = scene.info["T_w_opening"]
        assert T_w_opening[2, 3] == pytest.approx(container.params["height"])
        np.testing.assert_allclose(T_w_opening[:2, 3], scene.info["T_w_container"][:2, 3])
        for xy in scene.info["place_xy"]:  # free table area, away from the container
            assert np.linalg.norm(xy - T_w_opening[:2, 3]) > 0.2


def test_ground_truth_is_a_valid_set(scenes: dict[int, TaskScene], truths: dict[int, list[ActionChain]]) -> None:
    for seed, scene in scenes.items():
        chains = truths[seed]
        assert 20 <= len(chains) <= pour.MAX_CHAINS
        mug = scene.world.objects["mug"]
        T_w_mug, T_w_opening = scene.info["T_w_mug"], scene.info["T_w_opening"]
        T_w_lip, T_w_bottom = T_w_mug @ mug.frame("rim")[0], T_w_mug @ mug.frame("bottom")[0]
        tilts, yaws = set(), set()
        for chain in chains:
            assert chain.describe() == "gripper(K=2) -> mug(K=2) -> mug(K=2)"
            grasp, pouring, place = chain.stages
            assert pour.pour_grasp(np.linalg.inv(T_w_mug) @ grasp.T_action_seq[-1], mug.frame("rim")[0])
            np.testing.assert_allclose(pouring.T_affordance, T_w_lip, atol=1e-12)
            np.testing.assert_allclose(place.T_affordance, T_w_bottom, atol=1e-12)
            pre, act = pouring.T_action_seq
            assert pour.tilt_of(pre) < 1e-9 and pour.tilt_of(act) >= pour.POUR_ANGLE
            assert pour.lip_over_opening(act[:3, 3], T_w_opening, scene.info["opening_radius"])
            assert act[2, 3] - T_w_opening[2, 3] == pytest.approx(pour.POUR_HEIGHT)
            pre_place, on_table = place.T_action_seq
            assert on_table[2, 3] == pytest.approx(0.0) and pour.tilt_of(on_table) < 1e-9
            assert pre_place[2, 3] == pytest.approx(pour.PLACE_STANDOFF)
            tilts.add(round(math.degrees(pour.tilt_of(act))))
            yaws.add(round(math.degrees(math.atan2(act[1, 1], act[0, 1]))))
        assert len(tilts) >= 2 and len(yaws) >= 4  # a set of pour poses, not one


@pytest.mark.parametrize(("seed", "mode"), [(3, "shift"), (9, "tilt")])
def test_expert_pours_and_perturbed_chain_fails(truths: dict[int, list[ActionChain]], seed: int, mode: str) -> None:
    chains = truths[seed]
    chain = chains[len(chains) // 2]
    result = run_expert(pour.sample(seed), chain)
    assert result.success, result.reason
    assert result.figures["pour_tilt_deg"] >= math.degrees(pour.POUR_ANGLE)
    assert result.figures["stand_tilt_deg"] < 15.0
    assert result.figures["drops_in_container"] >= pour.NUM_DROPS // 2

    bad = pour.perturb(chain, np.random.default_rng(seed), mode=mode)
    act = bad.stages[1].T_action_seq[-1]
    scene = pour.sample(seed)
    if mode == "shift":
        assert not pour.lip_over_opening(act[:3, 3], scene.info["T_w_opening"], scene.info["opening_radius"])
    else:
        assert pour.tilt_of(act) < pour.POUR_ANGLE
    result = run_expert(scene, bad)
    assert not result.success and "did not pour" in result.reason


def test_perturbation_draws_both_modes(truths: dict[int, list[ActionChain]]) -> None:
    chain = truths[3][0]
    rng = np.random.default_rng(0)
    moved = {bool(np.allclose(pour.perturb(chain, rng).stages[1].T_action_seq[0], chain.stages[1].T_action_seq[0]))
             for _ in range(20)}  # fmt: skip
    assert moved == {True, False}


def test_lip_over_opening_definition() -> None:
    T_w_opening = np.eye(4)
    T_w_opening[:3, 3] = (0.5, 0.2, 0.1)
    centre = T_w_opening[:3, 3]
    assert pour.lip_over_opening(centre + np.array([0.0, 0.0, 0.03]), T_w_opening, 0.05)
    assert not pour.lip_over_opening(centre + np.array([0.051, 0.0, 0.03]), T_w_opening, 0.05)
    assert not pour.lip_over_opening(centre + np.array([0.0, 0.0, -0.01]), T_w_opening, 0.05)  # below the rim
    assert not pour.lip_over_opening(centre + np.array([0.0, 0.0, pour.OVER_HEIGHT + 0.01]), T_w_opening, 0.05)
    frames = pour.pour_frames(T_w_opening, 0.3, math.radians(120.0), 0.1)
    assert pour.tilt_of(frames[1]) == pytest.approx(math.radians(120.0))
    assert frames[1][2, 2] < 0 and frames[1][2, 0] > 0  # z tips out over the lip; the mug (+x) stays above it


def test_bad_arguments_raise_comok_errors(truths: dict[int, list[ActionChain]]) -> None:
    with pytest.raises(InvalidInputError):
        pour.sample(-1)
    with pytest.raises(InvalidInputError):
        pour.sample(0, split="test")
    with pytest.raises(InvalidInputError):
        pour.ground_truth(pour.sample(0, gripper=False))
    chain = truths[3][0]
    with pytest.raises(InvalidInputError):
        pour.perturb(ActionChain(chain.stages[:2]), np.random.default_rng(0))
    with pytest.raises(InvalidInputError):
        pour.perturb(chain, np.random.default_rng(0), mode="sideways")


def test_pour_point_is_the_rims_lowest_point() -> None:
    T_mug_lip = np.eye(4)
    T_mug_lip[:3, 3] = (-0.04, 0.0, 0.1)  # rim radius 4 cm, 10 cm up
    upright = np.eye(4)
    assert np.allclose(pour.pour_point(T_mug_lip, upright), T_mug_lip[:3, 3])
    for angle, yaw in ((math.radians(110), 0.0), (math.radians(60), 2.0), (math.radians(130), -2.5)):
        T_w_mug = rotation((0, 0, 1), yaw) @ rotation((0, 1, 0), angle)
        p = pour.pour_point(T_mug_lip, T_w_mug)
        a = np.linspace(0, 2 * math.pi, 720, endpoint=False)
        rim = np.stack([0.04 * np.cos(a), 0.04 * np.sin(a), np.full_like(a, 0.1), np.ones_like(a)], 1) @ T_w_mug.T
        assert p[2] == pytest.approx(rim[:, 2].min(), abs=1e-5)
        assert np.linalg.norm(rim[:, :3] - p, axis=1).min() < 2e-4  # on the rim
    towards = rotation((0, 1, 0), -math.radians(110))  # z tips towards -x: towards the lip
    assert np.allclose(pour.pour_point(T_mug_lip, towards), (towards @ T_mug_lip)[:3, 3])


def test_pouring_over_another_rim_point_pours(truths: dict[int, list[ActionChain]]) -> None:
    """The ground truth's pour frames with the keypoint moved to the rim point opposite the lip:
    the mug tips over that point, the drops run into the container, and the check says so."""
    grasp, pour_stage, place = truths[9][0].stages
    scene = pour.sample(9)
    T_mug_other = rotation((0, 0, 1), math.pi) @ scene.world.objects["mug"].frame("rim")[0]
    keypoint = scene.info["T_w_mug"] @ T_mug_other
    other = Stage.held(pour_stage.task, pour_stage.manipulated, keypoint, pour_stage.T_action_seq)
    result = run_expert(scene, ActionChain((grasp, other, place)))
    assert result.success, result.reason
    assert result.figures["drops_in_container"] >= pour.NUM_DROPS // 2

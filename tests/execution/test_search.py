"""The guarded contact move: a held stage's last move that stops short is found from the joints,
backed off and tried again to the side."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from comok.action import ActionChain
from comok.errors import InvalidInputError
from comok.execution.arm_executor import ArmExecutor
from comok.execution.search import SearchConfig, search_axes
from comok.planning.arm import ArmScene
from comok.planning.chain_motion import select_plan
from comok.planning.ik import IKSolver
from comok.worlds.tasks import ground_truth, sample_scene, task_module

pytest.importorskip("mujoco")


def test_search_axes_are_orthonormal_and_perpendicular_to_the_move() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        move = rng.normal(size=3)
        x, y = search_axes(T, move)
        u = move / np.linalg.norm(move)
        assert np.allclose([x @ x, y @ y, x @ y, x @ u, y @ u], [1, 1, 0, 0, 0], atol=1e-9)
        assert x @ T[:3, 0] >= 0  # the frame's own x, made perpendicular


def test_search_axes_for_a_vertical_insert_are_the_frame_axes() -> None:
    T = np.eye(4)  # x along the slot, the move straight down
    x, y = search_axes(T, np.array([0.0, 0.0, -0.06]))
    assert np.allclose(x, [1, 0, 0]) and np.allclose(np.abs(y), [0, 1, 0])
    along = np.eye(4)[:, [2, 1, 0, 3]]  # x along the move: the frame's y is taken
    x, _ = search_axes(along, np.array([0.0, 0.0, -0.06]))
    assert np.allclose(np.abs(x), [0, 1, 0])


@pytest.mark.parametrize(
    ("field", "value"),
    [("stall", 0.0), ("stall", 0.2), ("back", -0.01), ("offsets", ((0.05, 0.0),)), ("offsets", ((np.nan, 0.0),))],
)
def test_search_config_is_validated(field: str, value: object) -> None:
    with pytest.raises(InvalidInputError, match=field):
        SearchConfig(**{field: value})


def test_an_insert_that_lands_on_the_clamp_is_backed_off_and_reaches() -> None:
    """The expert's insert frames moved 14 mm along the slot towards the clamp put the fingers on
    its jaws, about 2 cm above the insert frame; the search backs them off along -x."""

    def towards_clamp(chain: ActionChain) -> ActionChain:
        insert = chain.stages[1]
        T = insert.T_action_seq.copy()
        T[:, :3, 3] += 0.014 * T[-1, :3, 0]
        return ActionChain((chain.stages[0], dataclasses.replace(insert, T_action_seq=T)))

    chains = [towards_clamp(c) for c in ground_truth(sample_scene("cable_insertion", 0))[:4]]
    scene = sample_scene("cable_insertion", 0, arm=True)
    assert scene.world.robot is not None and scene.gripper is not None
    arm = ArmScene(scene.world, scene.world.robot, scene.gripper)
    ik = IKSolver(scene.world.robot, arm.T_w_base)
    plan = select_plan(arm, ik, chains, arm.current_joints()).plan
    assert plan is not None
    cfg = SearchConfig()
    executor = ArmExecutor(arm, ik, on_grip=scene.info.get("on_grip"), search=cfg)
    executor.execute(plan)
    [record] = executor.searches
    assert record.stage == 1 and record.shortfall > cfg.stall
    assert record.reached is not None and record.reached[0] < 0  # backed off the clamp
    assert record.tries == cfg.offsets.index(record.reached) + 1
    assert task_module("cable_insertion").check_success(scene, executor).success

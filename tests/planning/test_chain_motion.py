"""Whole-chain planning: a grasp whose fingers touch the object at every opening is refused."""

from __future__ import annotations

import pytest

from comok.action import ActionChain, Stage
from comok.errors import InCollisionError
from comok.planning.arm import ArmScene
from comok.planning.chain_motion import plan_chain
from comok.planning.ik import IKSolver
from comok.worlds.tasks import ground_truth, sample_scene

pytest.importorskip("mujoco")


def test_a_grasp_inside_the_object_is_in_collision_not_a_closed_hand() -> None:
    """The TCP moved to a box's origin puts a pad inside the box at every opening: the fingers
    would arrive closed and close on nothing, so the plan is refused as in collision (held-out
    grasp scene 3 holds a box); the expert's own grasp plans."""
    twin = sample_scene("grasp", 3)
    assert twin.info["family"] == "box"
    scene = sample_scene("grasp", 3, arm=True)
    assert scene.world.robot is not None and scene.gripper is not None
    arm = ArmScene(scene.world, scene.world.robot, scene.gripper)
    ik = IKSolver(scene.world.robot, arm.T_w_base)
    grasp = ground_truth(twin)[0].stages[0]
    plan = plan_chain(arm, ik, ActionChain((grasp,)), arm.current_joints())
    opening = next(s.opening for s in plan.segments if s.kind == "open")
    assert opening is not None and opening > 0
    T = grasp.T_action_seq.copy()
    T[:, :3, 3] += scene.world.pose("box")[:3, 3] - T[-1, :3, 3]
    with pytest.raises(InCollisionError, match="every opening"):
        plan_chain(arm, ik, ActionChain((Stage.gripper(grasp.task, T),)), arm.current_joints())

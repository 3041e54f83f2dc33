"""Whole episodes with the arm: the expert's chains executed end to end, typed planning failures,
the policy-driven loop, and ``comok run``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.cli.main import main
from comok.errors import InvalidInputError
from comok.execution.arm_executor import SETTLE_TOL, ArmExecutor
from comok.execution.episode import OUTCOMES, TIMING_KEYS, EpisodeConfig, run_episode, without_robot
from comok.planning.arm import ArmScene
from comok.planning.chain_motion import select_plan
from comok.planning.env_check import EnvCheckConfig, env_overlaps, env_tier
from comok.planning.grasp_check import chain_clearance
from comok.planning.ik import IKSolver
from comok.planning.place_check import release_blocked
from comok.worlds.floating import RELEASE_HOLD
from comok.worlds.tasks import ground_truth, sample_scene, task_module
from comok.worlds.tasks.base import TaskScene

pytest.importorskip("mujoco")


def arm_scene(task: str, seed: int) -> tuple[TaskScene, ArmScene, IKSolver]:
    """A held-out scene with the arm, its planning scene and an IK solver."""
    scene = sample_scene(task, seed, arm=True)
    assert scene.world.robot is not None and scene.gripper is not None
    arm = ArmScene(scene.world, scene.world.robot, scene.gripper)
    return scene, arm, IKSolver(scene.world.robot, arm.T_w_base)


def test_expert_episode_with_the_arm_succeeds_within_a_minute() -> None:
    start = time.perf_counter()
    result = run_episode("mug_on_rack", 0, EpisodeConfig(source="expert"))
    assert result.success, result.reason
    assert time.perf_counter() - start < 60
    assert result.chosen is not None and result.sim_seconds > 1.0
    assert set(result.timings) == set(TIMING_KEYS) and result.timings["execution"] > 0
    # The mug was in the hand after the lift and at the release.
    assert [(h.when, h.held) for h in result.holds] == [("after lift", True), ("before release", True)]


def test_far_candidates_fail_as_unreachable_and_the_feasible_one_is_chosen() -> None:
    twin = sample_scene("grasp", 3)
    good = ground_truth(twin)[:4]
    shift = np.eye(4)
    shift[0, 3] = 1.5  # 1.5 m further out: beyond the arm's reach
    far = [ActionChain(tuple(Stage.gripper(s.task, shift @ s.T_action_seq) for s in c.stages)) for c in good[:2]]
    _, arm, ik = arm_scene("grasp", 3)
    selection = select_plan(arm, ik, [*far, *good], arm.current_joints())
    assert [i for i, _ in selection.failures][:2] == [0, 1]
    assert all(err.kind == "unreachable" for _, err in selection.failures[:2])
    assert selection.plan is not None and selection.index is not None and selection.index >= 2
    only_far = select_plan(arm, ik, far, arm.current_joints())
    assert only_far.plan is None and only_far.dominant_failure == "unreachable"


def test_the_best_check_tier_wins_over_a_shorter_path() -> None:
    chains = ground_truth(sample_scene("grasp", 3))[:3]
    _, arm, ik = arm_scene("grasp", 3)
    q0 = arm.current_joints()
    plain = select_plan(arm, ik, chains, q0)
    assert plain.feasible == 3 and plain.index is not None
    worse = [(0, 0, 0) if i != plain.index else (0, 0, 1) for i in range(3)]  # demote the shortest path's candidate
    tiered = select_plan(arm, ik, chains, q0, tiers=worse)
    assert tiered.index is not None and tiered.index != plain.index and worse[tiered.index] == (0, 0, 0)
    with pytest.raises(InvalidInputError, match="tiers"):
        select_plan(arm, ik, chains, q0, tiers=[(0, 0)])


def test_a_held_stage_ends_in_a_release_that_first_holds_still() -> None:
    chains = ground_truth(sample_scene("mug_on_rack", 0))[:4]
    scene, arm, ik = arm_scene("mug_on_rack", 0)
    plan = select_plan(arm, ik, chains, arm.current_joints()).plan
    assert plan is not None
    kinds = [segment.kind for segment in plan.segments]
    # preshape, reach, grasp, lift; reach, hang; release, retreat
    assert kinds == ["open", "free", "straight", "close", "straight", "free", "straight", "release", "straight"]
    executor = ArmExecutor(arm, ik, on_grip=scene.info.get("on_grip"))
    for segment in plan.segments:
        before = scene.world.data.time
        executor.run_segment(segment)
        if segment.kind in ("open", "release"):
            waited = scene.world.data.time - before
            settle = 0.4  # ArmExecutor.grip's default
            expected = settle + (RELEASE_HOLD if segment.kind == "release" else 0.0)
            assert waited == pytest.approx(expected, abs=2 * scene.world.model.opt.timestep)
    assert task_module("mug_on_rack").check_success(scene, executor).success


def test_a_long_free_move_ends_on_its_target_before_the_next_segment() -> None:
    """A base swing streamed at 2 rad/s, twice what the shoulder's torque limit allows against its
    damping, ends far behind the streamed targets; the executor waits for the arm to catch up."""
    scene, arm, ik = arm_scene("mug_on_rack", 0)
    q0 = arm.current_joints()
    q1 = q0.copy()
    q1[0] += 2.5  # [rad]
    executor = ArmExecutor(arm, ik)
    executor.follow(np.stack([q0, q1]), velocity=2.0)
    q = scene.world.data.qpos[executor.robot.qpos_indices(scene.world.model)]
    assert np.max(np.abs(q - q1)) < SETTLE_TOL


def plan_grasping_air() -> tuple[TaskScene, ArmScene, IKSolver, Any]:
    """Mug scene 0 and a plan of the expert's chains with every grasp 8 cm higher: the fingers
    close above the mug."""
    up = np.eye(4)
    up[2, 3] = 0.08
    chains = [
        ActionChain((Stage.gripper(c.stages[0].task, up @ c.stages[0].T_action_seq), *c.stages[1:]))
        for c in ground_truth(sample_scene("mug_on_rack", 0))[:4]
    ]
    scene, arm, ik = arm_scene("mug_on_rack", 0)
    plan = select_plan(arm, ik, chains, arm.current_joints()).plan
    assert plan is not None
    return scene, arm, ik, plan


def test_a_grasp_that_closes_on_air_is_found_empty_after_the_lift() -> None:
    scene, arm, ik, plan = plan_grasping_air()
    executor = ArmExecutor(arm, ik, on_grip=scene.info.get("on_grip"))
    executor.execute(plan)
    assert [(h.stage, h.name, h.when, h.held) for h in executor.holds] == [
        (1, "mug", "after lift", False),
        (1, "mug", "before release", False),
    ]
    assert executor.lost is executor.holds[0] and "after lift" in executor.lost.describe()
    assert not task_module("mug_on_rack").check_success(scene, executor).success


def test_a_grasp_that_closed_on_air_is_tried_again_from_a_new_look() -> None:
    """The expert's grasps 8 cm too high close on air; the fingers end closed (no contact sensing
    needed), so the arm goes back to where it first looked, looks again, samples with the shipped
    policy, plans from there and grasps again: this time the fingers stop on the mug."""
    from comok.execution.episode import EpisodeResult, _first_lift, _grasp_until_held, hand_empty
    from comok.policy.checkpoint import load_default_policy

    scene, arm, ik, plan = plan_grasping_air()
    lift = _first_lift(plan)
    assert lift is not None and plan.segments[lift - 1].kind == "close"
    executor = ArmExecutor(arm, ik, on_grip=scene.info.get("on_grip"))
    result = EpisodeResult("mug_on_rack", 0, "no_path", "", dict.fromkeys(TIMING_KEYS, 0.0))
    cfg = EpisodeConfig(regrasps=1)
    policy = load_default_policy()
    new_plan, first, observed = _grasp_until_held(scene, executor, plan, None, cfg, policy, None, result)
    assert result.regrasps == 1 and new_plan is not plan and observed is not None
    assert not hand_empty(executor) and first == _first_lift(new_plan) + 1
    assert result.timings["sampling"] > 0 and result.timings["planning"] > 0
    executor.execute(new_plan, first=first)
    assert executor.lost is None  # the hold checks of the new plan found the mug in the hand


def test_policy_episode_reports_an_outcome_and_timings() -> None:
    result = run_episode("mug_on_rack", 1, EpisodeConfig(candidates=8, steps=4, max_tries=2))
    assert result.outcome in OUTCOMES
    assert len(result.candidates) == 8
    assert result.timings["perception"] > 0 and result.timings["sampling"] > 0
    # The candidates were planned in the order of their grasps' clearance on the observed cloud,
    # within tiers: those with a blocked release last, before that those moving the mug through
    # the rack (the env check's tiers).
    cloud = without_robot(result.cloud)
    env = [None, "rack"]
    cfg = EnvCheckConfig()
    overlap = env_overlaps(result.candidates, cloud, env, cfg)
    tiers = [
        (int(release_blocked(c, cloud, env)), *env_tier(o, cfg))
        for c, o in zip(result.candidates, overlap, strict=True)
    ]
    assert tiers == sorted(tiers)
    for tier in set(tiers):
        part_chains = [c for c, t in zip(result.candidates, tiers, strict=True) if t == tier]
        clearance = [chain_clearance(c, cloud.points) for c in part_chains]
        assert clearance == sorted(clearance, reverse=True)
    record = result.to_dict()
    assert json.loads(json.dumps(record))["outcome"] == result.outcome


def test_comok_run_writes_record_and_video(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    video, record = tmp_path / "episode.gif", tmp_path / "episode.json"
    rc = main(["run", "--task", "hang the cup on the hook", "--seed", "0", "--source", "expert",
               "--render", str(video), "--json", str(record)])  # fmt: skip
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "mug_on_rack" in out and "perception" in out and "execution" in out
    saved = json.loads(record.read_text())
    assert saved["success"] is True and saved["searches"] == [] and saved["regrasps"] == 0  # nothing stopped short
    assert video.read_bytes()[:6] in (b"GIF89a", b"GIF87a")


def test_comok_run_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--task", "hang the mug on the rack", "--render", str(tmp_path / "x.avi")]) == 2
    assert ".gif or .mp4" in capsys.readouterr().err
    assert main(["run", "--task", "hang the mug on the rack", "--seed", "-1"]) == 2
    assert "seed" in capsys.readouterr().err
    assert main(["run", "--task", "compose a symphony for strings", "--source", "expert"]) == 2
    assert "known tasks" in capsys.readouterr().err


def test_episode_config_is_validated() -> None:
    with pytest.raises(InvalidInputError, match="regrasps"):
        EpisodeConfig(regrasps=-1)
    with pytest.raises(ValueError, match="source"):
        EpisodeConfig(source="oracle")
    with pytest.raises(ValueError, match="max_tries"):
        EpisodeConfig(max_tries=0)


def test_policy_episode_on_grounded_regions() -> None:
    from comok.execution.episode import unlabelled

    result = run_episode("mug_on_rack", 2, EpisodeConfig(candidates=4, steps=3, max_tries=1, regions="grounding"))
    assert result.outcome in OUTCOMES and result.outcome != "perception_failed", result.reason
    assert result.cloud is not None and result.cloud.names == () and len(result.candidates) >= 4
    scene = sample_scene("mug_on_rack", 2, arm=True)
    from comok.worlds.world import default_cameras

    plain = unlabelled(scene.world.observe(default_cameras()))
    assert plain.names == () and (plain.instance == -1).all()
    with pytest.raises(ValueError, match="regions"):
        EpisodeConfig(regions="oracle")


def test_closed_loop_episode_looks_again_and_tracks_the_held_mug() -> None:
    result = run_episode("mug_on_rack", 0, EpisodeConfig(closed_loop=True))
    assert len(result.tracking) == 1, result.reason
    look = result.tracking[0]
    assert look.name == "mug" and look.trusted, look.reason
    assert look.truth is not None and look.truth["tracked_error_mm"] < look.truth["carried_error_mm"]
    # the re-planned rest of the chain ended in the release, the mug in the hand until then
    assert [(h.stage, h.when, h.held) for h in result.holds] == [(1, "after lift", True), (1, "before release", True)]
    assert json.loads(json.dumps(result.to_dict()))["tracking"][0]["trusted"]
    open_loop = run_episode("mug_on_rack", 0)  # the default
    assert open_loop.tracking == [] and open_loop.outcome in OUTCOMES

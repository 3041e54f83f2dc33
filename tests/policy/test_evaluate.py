"""The errors of `comok eval actions`: closest ground-truth chain, realised and keypoint errors."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.policy.evaluate import ERROR_KEYS, closest_errors


def chain(T_aff: np.ndarray, T_goal: np.ndarray) -> ActionChain:
    grasp = Stage.gripper("grasp the mug", np.stack([translation(0.5, 0.0, 0.2), translation(0.5, 0.0, 0.1)]))
    return ActionChain((grasp, Stage.held("hang the mug on the rack", "mug", T_aff, T_goal[None])))


def test_errors_are_to_the_closest_truth() -> None:
    aff = translation(0.5, 0.0, 0.05)
    goal = translation(0.6, 0.2, 0.3)
    flipped = rotation((0, 0, 1), math.pi)  # the other hanging direction: both keypoint and goal turn
    truth = [chain(aff, goal), chain(aff @ flipped, goal @ flipped)]
    # a candidate near the second truth: goal 4 mm off, keypoint 10 deg off about its own z
    off = rotation((0, 0, 1), math.radians(10))
    cand = chain(aff @ flipped @ off, goal @ flipped @ translation(0.004, 0.0, 0.0))
    errors = closest_errors([truth[0], cand], truth)
    assert set(errors) == set(ERROR_KEYS) and all(len(v) == 2 for v in errors.values())
    assert all(v[0] == pytest.approx(0.0, abs=1e-6) for v in errors.values())  # a true chain is exact
    assert errors["t_mm"][1] == pytest.approx(4.0) and errors["r_deg"][1] == pytest.approx(0.0, abs=1e-5)
    assert errors["keypoint_t_mm"][1] == pytest.approx(0.0, abs=1e-9)
    assert errors["keypoint_r_deg"][1] == pytest.approx(10.0)
    # realised: the candidate's motion applied to the true keypoint turns it by -10 deg at the goal
    assert errors["realised_r_deg"][1] == pytest.approx(10.0)


def test_observed_cloud_leaves_out_the_robot() -> None:
    from comok.data.schema import SampleRecord
    from comok.policy.evaluate import observed_cloud

    points = np.arange(12.0).reshape(4, 3)
    record = SampleRecord.__new__(SampleRecord)
    object.__setattr__(record, "points", points)
    object.__setattr__(record, "instance", np.array([0, 1, 2, -1]))
    object.__setattr__(record, "names", ("mug", "gripper/base", "table"))
    cloud = observed_cloud(record)
    assert np.array_equal(cloud.points, points[[0, 2, 3]])
    assert [cloud.names[i] for i in cloud.instance[:2]] == ["mug", "table"] and cloud.instance[2] == -1


def evaluate_one(tmp_path: Path, task: str) -> dict[str, Any]:
    """The shipped model evaluated on one generated held-out scene of ``task`` (8 candidates, 4
    steps, 3 executed): the task's report entry."""
    from comok.cli.main import main
    from comok.policy.checkpoint import load_default_policy
    from comok.policy.evaluate import EvalConfig, evaluate_actions

    data = tmp_path / "data"
    assert main(["generate", "--task", task, "--split", "heldout", "--num", "1", "--out", str(data),
                 "--workers", "1", "--no-progress"]) == 0  # fmt: skip
    cfg = EvalConfig(scenes=1, candidates=8, check=3, steps=4)
    report = evaluate_actions(load_default_policy(), data, tmp_path / "eval", cfg, progress=False)
    entry: dict[str, Any] = report["tasks"][task]
    return entry


@pytest.mark.slow
def test_dense_task_valid_ratios_in_both_orders(tmp_path: Path) -> None:
    """One held-out grasp scene: the valid ratios of the network's, the refined and the checked
    candidates are reported."""
    task = evaluate_one(tmp_path, "grasp")
    assert task["checked"] == 3
    for key in ("valid_ratio", "valid_ratio_refined", "valid_ratio_checked", "top1_success", "top1_success_checked"):
        assert task[key] in (0.0, 1 / 3, 2 / 3, 1.0), (key, task[key])
    assert "valid, checked order" in (tmp_path / "eval" / "actions.md").read_text()
    (name, per), *rest = task["valid_by_object"].items()  # one scene: one object, its ratios the task's
    assert not rest and name in ("bottle", "box", "tripod", "mug") and per["scenes"] == 1
    assert all(per[k] == task[k] for k in ("valid_ratio", "valid_ratio_refined", "valid_ratio_checked"))


@pytest.mark.slow
def test_sparse_task_top1_in_both_orders(tmp_path: Path) -> None:
    """One held-out mug scene: errors for every candidate, and the executed first candidate in
    the policy's order and in the checked order."""
    task = evaluate_one(tmp_path, "mug_on_rack")
    assert len(task["raw"]["t_mm"]) == 8 and task["t_mm"]["median"] >= 0.0
    assert task["top1_success"] in (0.0, 1.0) and task["top1_success_checked"] in (0.0, 1.0)
    assert "top-1, checked order" in (tmp_path / "eval" / "actions.md").read_text()


def test_placement_valid_ratio_by_the_three_criteria(tmp_path: Path) -> None:
    """Every candidate of a placement scene is judged by the three criteria (no physics): true
    chains pass, perturbed ones fail, and the report shows the ratio in its own column."""
    from types import SimpleNamespace

    from comok.policy.evaluate import placement_criteria_met, placement_failures, write_report
    from comok.worlds.tasks import stable_placement

    scene = stable_placement.sample(7)
    truth = stable_placement.ground_truth(scene, max_chains=4)
    rng = np.random.default_rng(0)
    record = SimpleNamespace(task=scene.task, seed=scene.seed, split=scene.split)
    ok = placement_criteria_met(record, truth + [stable_placement.perturb(c, rng) for c in truth])  # type: ignore[arg-type]
    assert ok == [True] * len(truth) + [False] * len(truth)
    entry = {"scenes": 1, "candidates": 8, "valid_ratio_criteria": 0.5, "judged": 8, "valid_ratio": 1 / 3,
             "valid_ratio_criteria_refined": 0.75, "valid_ratio_refined": 2 / 3}  # fmt: skip
    report = {"checkpoint": "m", "step": 1, "split": "heldout", "seed": 0, "config": {}, "commit": "abc",
              "tasks": {"stable_placement": entry}}  # fmt: skip
    write_report(tmp_path, report, {})
    header, _, row = (tmp_path / "actions.md").read_text().splitlines()[4:7]
    cells = dict(zip(header.split("|"), row.split("|"), strict=True))
    assert cells[" valid, three criteria "].strip() == "50%" and cells[" valid ratio "].strip() == "33%"
    assert cells[" three criteria, refined "].strip() == "75%" and cells[" valid, refined "].strip() == "67%"
    # where they fail, by object: the perturbed chains fail one criterion each
    failed = placement_failures(record, [stable_placement.perturb(c, rng) for c in truth])  # type: ignore[arg-type]
    assert len(failed) == len(truth) and None not in failed and set(failed) <= set(stable_placement.CRITERIA_FAILURES)
    entry["criteria_by_object"] = {"bottle": {"met": 3, "obstacle": 1}}
    write_report(tmp_path, report, {})
    text = (tmp_path / "actions.md").read_text()
    assert "| bottle | 4 | 75% | 0% | 0% | 0% | 0% | 0% | 25% |" in text


def test_valid_ratios_by_object_get_their_own_table(tmp_path: Path) -> None:
    from comok.policy.evaluate import write_report

    by_object = {"box": {"scenes": 2, "valid_ratio": 0.5, "valid_ratio_refined": 1.0},
                 "mug": {"scenes": 1, "valid_ratio": 0.25}}  # fmt: skip
    entry = {"scenes": 3, "candidates": 8, "valid_ratio": 0.4, "valid_by_object": by_object}
    report = {"checkpoint": "m", "step": 1, "split": "heldout", "seed": 0, "config": {}, "commit": "abc",
              "tasks": {"grasp": entry}}  # fmt: skip
    write_report(tmp_path, report, {})
    text = (tmp_path / "actions.md").read_text()
    assert "| grasp | box | 2 | 50% | 100% | - |" in text
    assert "| grasp | mug | 1 | 25% | - | - |" in text

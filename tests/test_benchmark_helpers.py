"""Pure helpers of the benchmark scripts (the scripts themselves run models and worlds)."""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from types import ModuleType

import numpy as np

BENCHMARKS = Path(__file__).parents[1] / "benchmarks"


def load(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def frame(x: float, y: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    T[:2, :2] = [[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]]
    T[:2, 3] = (x, y)
    return T


def test_cable_placement_figures_a_ring_and_the_slot() -> None:
    placement = load("cable_candidates").placement
    e, slot = 0.04, math.radians(30.0)  # the slot's ends 4 cm either side of (0.5, 0.1) along 30 deg
    c = np.array([0.5, 0.1])
    ends = [c - e * np.array([math.cos(slot), math.sin(slot)]), c + e * np.array([math.cos(slot), math.sin(slot)])]
    truth = np.stack([frame(*ends[0], slot), frame(*ends[1], slot + math.pi)])  # each points into the slot
    # candidates on the ring, each pointing at the centre, at angles 0, 10, 70, 100 deg from the slot
    offsets = np.radians([0.0, 10.0, 70.0, 100.0])
    cands = np.stack([frame(*(c - e * np.array([math.cos(slot + a), math.sin(slot + a)])), slot + a) for a in offsets])
    got = placement(cands, truth)
    assert np.allclose(got["ring_mm"], 40.0) and np.allclose(got["end_mm"], 40.0)
    assert np.allclose(got["facing_deg"], 0.0, atol=1e-6)
    assert np.allclose(got["yaw_deg"], [0.0, 10.0, 70.0, 80.0])  # the slot is an axis: 100 deg is 80 from it
    # a frame at the centre's other side, facing away: 180 deg
    away = placement(np.stack([frame(*(c + np.array([0.0, 0.02])), math.pi / 2)]), truth)
    assert np.allclose(away["facing_deg"], 180.0)


def test_yaw_to_axis_treats_the_true_frames_as_axes() -> None:
    yaw_to_axis = load("cable_candidates").yaw_to_axis
    truth = np.stack([frame(0.0, 0.0, math.radians(20.0))])
    frames = np.stack([frame(1.0, 2.0, math.radians(a)) for a in (20.0, 35.0, 200.0, -60.0, 110.0)])
    assert np.allclose(yaw_to_axis(frames, truth), [0.0, 15.0, 0.0, 80.0, 90.0])


def test_off_axes_is_the_angle_to_the_nearest_of_a_frames_four_axes() -> None:
    off_axes_deg = load("scene_frame").off_axes_deg
    turn = frame(0.0, 0.0, math.radians(10.0))[:3, :3]
    for deg, want in ((10.0, 0.0), (100.0, 0.0), (-80.0, 0.0), (40.0, 30.0), (60.0, 40.0), (200.0, 10.0)):
        d = np.array([[math.cos(math.radians(deg)), math.sin(math.radians(deg)), 0.3]])  # the tilt does not count
        assert math.isclose(off_axes_deg(d, turn), want, abs_tol=1e-9)
    # the median over the labels
    ds = np.array([[math.cos(math.radians(a)), math.sin(math.radians(a)), 0.0] for a in (10.0, 12.0, 55.0)])
    assert math.isclose(off_axes_deg(ds, turn), 2.0, abs_tol=1e-9)


def test_execution_summary_counts_searches_and_regrasps() -> None:
    bench = load("bench_execution")
    timings = dict.fromkeys(("perception", "sampling", "ik", "planning", "execution"), 1.0)
    search = {"stage": 1, "shortfall": 0.02, "tries": 1, "reached": [-0.004, 0.0]}
    rows = [
        {"task": "cable_insertion", "seed": 0, "outcome": "success", "success": True, "timings": timings,
         "searches": [search], "regrasps": 0},
        {"task": "cable_insertion", "seed": 1, "outcome": "task_failed", "success": False, "timings": timings,
         "searches": [{**search, "reached": None}], "regrasps": 1},
        {"task": "cable_insertion", "seed": 2, "outcome": "success", "success": True, "timings": timings},
    ]  # fmt: skip
    s = bench.summarise(rows, ["cable_insertion"])["cable_insertion"]
    assert s["success_rate"] == 2 / 3 and s["failed_seeds"] == [1]
    assert s["searches"] == {"episodes": 2, "reached": 1, "succeeded": 1}
    assert s["regrasped"] == {"episodes": 1, "succeeded": 0}
    meta = {"source": "policy", "first_seed": 0, "episodes": 3, "commit": "x", "config": {}, "machine": "m"}
    table = bench.markdown({"cable_insertion": s}, meta)
    head, rule, row = [line for line in table.splitlines() if line.startswith("|")]
    assert head.endswith("| searched / reached / succeeded | regrasped / succeeded |")
    assert head.count("|") == rule.count("|") == row.count("|")
    assert row.endswith("| 2 / 1 / 1 | 1 / 0 |")


def test_the_policy_benchmark_samples_a_real_held_out_scene() -> None:
    """``--scene heldout``: a generated held-out mug-on-rack scene, read as the evaluator reads
    it: one scene of 4096 points, a gripper stage of two frames then the mug's stage of three."""
    from comok.policy.checkpoint import load_policy

    bench = load("bench_policy")
    x = bench.heldout_inputs(load_policy(bench.DEFAULT_MODEL), 0)
    assert tuple(x.points.shape) == (1, 4096, 3) and bool(x.point_mask.all())
    assert x.stage_mask[0].tolist()[:3] == [True, True, False]
    assert x.is_gripper[0, :2].tolist() == [True, False]
    assert x.frame_mask[0, :2].sum(-1).tolist() == [2, 3]
    assert bool(x.manipulated[0, 1].any()) and bool(x.env[0, 1].any())  # the mug and the rack

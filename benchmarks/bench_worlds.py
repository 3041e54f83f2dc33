"""Validation of the task worlds with the scripted expert, and simulation speed.

For every task and ``--scenes`` seeded held-out scenes: the floating-gripper expert executes one
ground-truth chain (drawn with the scene seed) and must pass the success check; the task's
deliberately wrong chain (``perturb``) must fail it. Also measured per task: physics steps per
second and point-cloud rendering time per scene.

Run: ``.venv/bin/python benchmarks/bench_worlds.py [--scenes 100] [--workers 2]``. Per-scene
results are appended to ``benchmarks/results/worlds_runs.jsonl`` as they finish, so an interrupted
run resumes where it stopped; the table goes to ``benchmarks/results/worlds.md`` and the figures to
``benchmarks/results/worlds.json``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import subprocess
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from comok.fileio import atomic_write_text
from comok.tasks import TASK_NAMES

RESULTS = Path(__file__).parent / "results"


def run_scene(job: tuple[str, int, str]) -> dict[str, Any]:
    """One scene: expert with a ground-truth chain, then the perturbed chain in a fresh copy."""
    from comok.worlds.tasks import ground_truth, run_expert, sample_scene, task_module

    task, seed, split = job
    start = time.perf_counter()
    scene = sample_scene(task, seed, split)
    chains = ground_truth(scene)
    gt_seconds = time.perf_counter() - start
    record: dict[str, Any] = {"task": task, "seed": seed, "split": split, "num_chains": len(chains)}
    if not chains:
        record.update(expert=False, expert_reason="empty ground truth", wrong=False, wrong_reason="-")
    else:
        rng = np.random.default_rng(seed)
        chain = chains[int(rng.integers(len(chains)))]
        ok = run_expert(scene, chain)
        bad = run_expert(sample_scene(task, seed, split), task_module(task).perturb(chain, rng))
        record.update(expert=ok.success, expert_reason=ok.reason, wrong=bad.success, wrong_reason=bad.reason)
    record.update(ground_truth_s=gt_seconds, seconds=time.perf_counter() - start)
    return record


def speed(task: str, split: str) -> dict[str, float]:
    """Physics steps per second and point-cloud time of one scene of ``task``."""
    from comok.worlds.tasks import sample_scene
    from comok.worlds.world import default_cameras

    scene = sample_scene(task, 0, split)
    world = scene.world
    start = time.perf_counter()
    world.step(2000)
    steps_per_s = 2000 / (time.perf_counter() - start)
    cameras = default_cameras()
    world.observe(cameras)
    start = time.perf_counter()
    repeats = 5
    for _ in range(repeats):
        cloud = world.observe(cameras)
    return {
        "physics_steps_per_s": steps_per_s,
        "realtime_factor": steps_per_s * world.model.opt.timestep,
        "pointcloud_ms": 1000 * (time.perf_counter() - start) / repeats,
        "pointcloud_points": float(len(cloud)),
        "rays_per_scene": float(sum(c.width * c.height for c in cameras)),
    }


def load_done(path: Path) -> dict[tuple[str, int, str], dict[str, Any]]:
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                done[(r["task"], r["seed"], r["split"])] = r
    return done


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=list(TASK_NAMES), choices=TASK_NAMES)
    parser.add_argument("--scenes", type=int, default=100)
    parser.add_argument("--split", default="heldout", choices=("train", "heldout"))
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--fresh", action="store_true", help="ignore earlier per-scene results")
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    runs_path = RESULTS / "worlds_runs.jsonl"
    if args.fresh:
        runs_path.unlink(missing_ok=True)
    done = load_done(runs_path)
    jobs = [(t, s, args.split) for t in args.tasks for s in range(args.scenes) if (t, s, args.split) not in done]
    with runs_path.open("a") as log, mp.get_context("spawn").Pool(args.workers) as pool:
        for record in tqdm(pool.imap_unordered(run_scene, jobs), total=len(jobs), desc="scenes", unit="scene"):
            log.write(json.dumps(record) + "\n")
            log.flush()
            done[(record["task"], record["seed"], record["split"])] = record
    summary: dict[str, Any] = {
        "split": args.split,
        "scenes_per_task": args.scenes,
        "commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip(),
        "tasks": {},
    }
    columns = ["task", "expert success", "wrong chain fails", "s / scene", "GT chains", "steps/s", "cloud [ms]"]
    rows = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    complete = [t for t in TASK_NAMES if all((t, s, args.split) in done for s in range(args.scenes))]
    for task in complete:  # every task with all its scenes done, not only this run's
        recs = [done[(task, s, args.split)] for s in range(args.scenes)]
        fig = speed(task, args.split)
        entry = {
            "expert_success_rate": float(np.mean([r["expert"] for r in recs])),
            "wrong_chain_failure_rate": float(np.mean([not r["wrong"] for r in recs])),
            "seconds_per_scene": float(np.mean([r["seconds"] for r in recs])),
            "median_ground_truth_chains": float(np.median([r["num_chains"] for r in recs])),
            "expert_failures": dict(Counter(r["expert_reason"] for r in recs if not r["expert"]).most_common(5)),
            "wrong_chain_successes": dict(Counter(r["wrong_reason"] for r in recs if r["wrong"]).most_common(5)),
            **fig,
        }
        summary["tasks"][task] = entry
        rows.append(
            f"| {task} | {entry['expert_success_rate']:.0%} | {entry['wrong_chain_failure_rate']:.0%} | "
            f"{entry['seconds_per_scene']:.1f} | {entry['median_ground_truth_chains']:.0f} | "
            f"{fig['physics_steps_per_s']:.0f} | {fig['pointcloud_ms']:.1f} |"
        )
    table = "\n".join(rows)
    header = (
        f"# Task worlds: scripted expert\n\n{args.scenes} {args.split} scenes per task, commit {summary['commit']}\n\n"
    )
    atomic_write_text(RESULTS / "worlds.md", header + table + "\n")
    atomic_write_text(RESULTS / "worlds.json", json.dumps(summary, indent=2) + "\n")
    print(table)


if __name__ == "__main__":
    main()

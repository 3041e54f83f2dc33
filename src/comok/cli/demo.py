"""``comok demo``: the main job on embedded data: one held-out episode of each task, end to end.

For each task a held-out scene (with the arm) is observed (ray-cast point cloud), the task planner
reads the task sentence, the shipped policy samples candidate chains, the motion layer turns them
into collision-free arm motions and picks one (feasible first, then the shortest joint path), the
arm executes it in MuJoCo and the task's success check decides. A table is printed and a report
folder is written: the table, the point cloud with the executed chain's frames, the chain file
and a GIF of each execution. ``--source expert`` runs the same loop on the scene's ground-truth
chains instead of the policy's (the motion and execution layers alone).
"""

from __future__ import annotations

import argparse
import importlib.util
import time
from pathlib import Path
from typing import Any

from comok.tasks import TASK_NAMES


def register(sub: Any) -> None:
    p = sub.add_parser("demo", help="run the main pipeline on embedded data and write a report")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="report folder (default runs/demo)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=None, help="tasks (default: all)")
    p.add_argument("--source", choices=("policy", "expert"), default="policy",
                   help="candidate chains from the shipped policy (default) or the ground truth")  # fmt: skip
    p.add_argument("--no-video", action="store_true", help="skip the GIFs (faster)")
    p.set_defaults(run=run)


def available_tasks() -> list[str]:
    """The task names whose world is implemented in this installation."""
    return [t for t in TASK_NAMES if importlib.util.find_spec(f"comok.worlds.tasks.{t}") is not None]


def demo_episode(task: str, seed: int, out: Path, video: bool, source: str, policy: Any) -> dict[str, Any]:
    """One held-out episode of ``task``; writes its pictures and returns the table row."""
    from comok.action import CandidateSet, save_chains
    from comok.execution.episode import EpisodeConfig, run_episode
    from comok.worlds.render import plot_cloud
    from comok.worlds.tasks import sample_scene
    from comok.worlds.world import default_cameras

    start = time.perf_counter()
    result = run_episode(
        task, seed, EpisodeConfig(source=source), policy, render=out / f"{task}.gif" if video else None
    )
    cloud = result.cloud
    if cloud is None:
        cloud = sample_scene(task, seed, arm=True).world.observe(default_cameras())
    chosen = result.candidates[result.chosen] if result.chosen is not None else None
    frames = [T for stage in chosen.stages for T in stage.T_action_seq] if chosen is not None else []
    label = "executed chain" if chosen is not None else "no feasible chain"
    plot_cloud(out / f"{task}_cloud.png", cloud, frames, f"{task} (held-out seed {seed}): {label}")
    if result.candidates:
        ranked = ([chosen] if chosen is not None else []) + [c for c in result.candidates if c is not chosen]
        save_chains(out / f"{task}_chains.json", CandidateSet(tuple(ranked), task))
    return {
        "task": task,
        "success": result.success,
        "outcome": result.outcome,
        "seconds": time.perf_counter() - start,
        "reason": result.reason,
        "timing": result.timing_line(),
        "candidates": len(result.candidates),
        "chosen": result.chosen,
    }


def run(args: argparse.Namespace) -> int:
    from comok.fileio import atomic_write_text

    tasks = args.tasks or available_tasks()
    out: Path = args.out
    policy = None
    if args.source == "policy":
        from comok.policy.checkpoint import load_default_policy

        policy = load_default_policy()
    rows = []
    for task in tasks:
        row = demo_episode(task, args.seed, out, not args.no_video, args.source, policy)
        rows.append(row)
        status = "success" if row["success"] else "FAILED"
        print(f"{task:<18} {status:<8} {row['seconds']:6.1f} s  {row['outcome']}: {row['reason']}")
    lines = ["| task | success | seconds | outcome | candidates | executed | check |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['task']} | {'yes' if r['success'] else 'no'} | {r['seconds']:.1f} | {r['outcome']} | "
            f"{r['candidates']} | {'#' + str(r['chosen']) if r['chosen'] is not None else '-'} | {r['reason']} |"
        )
    timing = "\n".join(f"- {r['task']}: {r['timing']}" for r in rows)
    pictures = "\n".join(
        f"- {r['task']}: `{r['task']}_cloud.png`, `{r['task']}.gif`, `{r['task']}_chains.json`" for r in rows
    )
    source = "the shipped policy" if args.source == "policy" else "the ground-truth label set"
    report = (
        f"# comok demo\n\nHeld-out scenes, seed {args.seed}. Candidate chains come from {source}; the arm "
        f"executes the selected one in MuJoCo and each task's success check decides.\n\n" + "\n".join(lines)
        + f"\n\nTime per step of the loop:\n\n{timing}\n\nFiles:\n\n{pictures}\n"
    )  # fmt: skip
    atomic_write_text(out / "report.md", report)
    done = sum(r["success"] for r in rows)
    print(f"{done}/{len(rows)} tasks succeeded; report in {out / 'report.md'}")
    return 0

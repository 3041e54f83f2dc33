"""How well the point-cloud grasp check (:mod:`comok.planning.grasp_check`) tells the policy's
good grasps from its bad ones.

For ``--scenes`` held-out scenes per task (seeds ``--first-seed`` ..): the scene is observed, the
planner reads its sentence, the policy samples ``--candidates`` chains (:func:`predict_cloud`, as
in an episode) and the first ``--execute`` of them in the policy's order are executed with the
floating gripper, each in a fresh copy of the scene, and checked. Reported per task: the share of
executed candidates that succeed, overall and per clearance tier (the largest margin of the
ladder at which the grasps are clear, ``-inf``: not clear at all), and the success of the first
executed candidate in the policy's order and in the clearance order (among the executed ones).

Run: ``.venv/bin/python benchmarks/bench_grasp_check.py [--tasks grasp stable_placement]
[--scenes 20] [--execute 16] [--model DIR] [--out DIR]``. Writes ``grasp_check.json`` and
``grasp_check.md`` into ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from comok.fileio import atomic_write_text
from comok.tasks import TASK_NAMES

RESULTS = Path(__file__).parent / "results"


def scene_rows(task: str, seed: int, policy: Any, candidates: int, execute: int) -> list[dict[str, Any]]:
    """One scene: per executed candidate, its rank, clearance [m] and success."""
    from comok.planning.grasp_check import chain_clearance
    from comok.planning.task_planner import SentencePlanner
    from comok.policy.predict import predict_cloud
    from comok.policy.sampler import SamplerConfig
    from comok.worlds.tasks import run_expert, sample_scene
    from comok.worlds.world import default_cameras

    scene = sample_scene(task, seed, "heldout")
    cloud = scene.world.observe(default_cameras())
    plan = SentencePlanner(texts=policy.texts).plan(scene.task_text, objects=cloud.names)
    chains = predict_cloud(policy, cloud, plan, SamplerConfig(num_candidates=candidates), seed)
    points = cloud.without_robot().points
    rows = []
    for rank, chain in enumerate(chains[:execute]):
        ok = run_expert(sample_scene(task, seed, "heldout"), chain).success
        rows.append({"task": task, "seed": seed, "rank": rank, "clearance": chain_clearance(chain, points), "ok": ok})
    return rows


def summarise(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    by_seed: dict[int, list[dict[str, Any]]] = defaultdict(list)
    tiers: dict[str, list[bool]] = defaultdict(list)
    for r in rows:
        by_seed[r["seed"]].append(r)
        tiers[f"{1000 * r['clearance']:g} mm" if math.isfinite(r["clearance"]) else "not clear"].append(r["ok"])
    first = [min(v, key=lambda r: r["rank"])["ok"] for v in by_seed.values()]
    checked = [min(v, key=lambda r: (-r["clearance"], r["rank"]))["ok"] for v in by_seed.values()]
    return {
        "scenes": len(by_seed),
        "executed": len(rows),
        "success_all": sum(r["ok"] for r in rows) / max(len(rows), 1),
        "success_by_clearance": {k: {"n": len(v), "success": sum(v) / len(v)} for k, v in sorted(tiers.items())},
        "first_policy_order": sum(first) / max(len(first), 1),
        "first_clearance_order": sum(checked) / max(len(checked), 1),
    }


def markdown(summary: dict[str, dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Grasp check: success of the policy's candidates by clearance",
        "",
        f"Held-out seeds {meta['first_seed']}..{meta['first_seed'] + meta['scenes'] - 1}; the first "
        f"{meta['execute']} of {meta['candidates']} candidates executed per scene (floating gripper); "
        f"model {meta['model']}; commit {meta['commit'][:7]}.",
        "",
        "| task | scenes | executed | all | per clearance (n): success | first, policy order | first, by clearance |",
        "|---|---|---|---|---|---|---|",
    ]
    for task, s in summary.items():
        tiers = "; ".join(f"{k} ({v['n']}): {v['success']:.0%}" for k, v in s["success_by_clearance"].items())
        lines.append(
            f"| {task} | {s['scenes']} | {s['executed']} | {s['success_all']:.0%} | {tiers} "
            f"| {s['first_policy_order']:.0%} | {s['first_clearance_order']:.0%} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", choices=TASK_NAMES, default=["grasp", "stable_placement"])
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--candidates", type=int, default=32)
    ap.add_argument("--execute", type=int, default=16)
    ap.add_argument("--model", help="model or run folder (default: the shipped model)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    from comok.policy.checkpoint import load_default_policy, load_policy

    policy = load_policy(args.model) if args.model else load_default_policy()
    summary = {}
    for task in args.tasks:
        rows: list[dict[str, Any]] = []
        for seed in tqdm(range(args.first_seed, args.first_seed + args.scenes), desc=task, unit="scene"):
            rows += scene_rows(task, seed, policy, args.candidates, args.execute)
        summary[task] = summarise(rows)
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    meta = {**{k: getattr(args, k) for k in ("scenes", "first_seed", "candidates", "execute")}, "commit": commit}
    meta["model"] = args.model or "shipped default"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "grasp_check.json", json.dumps({**meta, "tasks": summary}, indent=1))
    atomic_write_text(args.out / "grasp_check.md", markdown(summary, meta))
    print(markdown(summary, meta))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Cost of refining the policy's candidates on the cloud (:mod:`comok.planning.refine`).

Run: ``.venv/bin/python benchmarks/bench_refine.py --data DIR... [--scenes 20] [--model DIR]``.

On the held-out grasp and stable-placement scenes of ``--data`` (records written by ``comok
generate``), the shipped model (or ``--model``) samples 32 candidates per scene (8 steps, not
timed); then the refinement of all of them on the scene's cloud without the robot is timed: median
and 90th percentile per scene [ms], the share of grasps it moved and of placements it moved.
Writes ``benchmarks/results/refine.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from comok.data.loader import collate
from comok.fileio import atomic_write_text
from comok.planning.refine import refine_candidates
from comok.policy.checkpoint import load_default_policy, load_policy
from comok.policy.evaluate import eval_dataset, observed_cloud, task_indices
from comok.policy.predict import predict_batch
from comok.policy.sampler import SamplerConfig

RESULTS = Path(__file__).parent / "results" / "refine.json"
TASKS = ("grasp", "stable_placement")


def moved(before: Any, after: Any) -> list[bool]:
    """Per stage: whether the refinement moved its frames (by more than a micrometre)."""
    pairs = zip(before.stages, after.stages, strict=True)
    return [not np.allclose(a.T_action_seq, b.T_action_seq, rtol=0.0, atol=1e-6) for a, b in pairs]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="dataset folder(s) with held-out records")
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--model", help="model or run folder (default: the shipped model)")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    policy = load_policy(args.model) if args.model else load_default_policy()
    dataset, present = eval_dataset(policy, args.data, "heldout")
    results: dict[str, Any] = {"machine": platform.processor() or platform.machine(), "tasks": {}}
    for task in (t for t in TASKS if t in present):
        times, grasps, places = [], [], []
        for i in task_indices(dataset, task, args.scenes):
            record = dataset.record(i)
            gen = torch.Generator().manual_seed(i)
            chains = predict_batch(policy, collate([dataset[i]]), [record.stage_manipulated], SamplerConfig(), gen)[0]
            cloud = observed_cloud(record)
            start = time.perf_counter()
            refined = refine_candidates(chains, cloud, record.stage_env)
            times.append(1000 * (time.perf_counter() - start))
            for a, b in zip(chains, refined, strict=True):
                flags = moved(a, b)
                grasps.append(flags[0])
                if len(flags) > 1:
                    places.append(flags[-1])
        entry = {
            "scenes": len(times),
            "candidates": SamplerConfig().num_candidates,
            "ms_per_scene_median": statistics.median(times),
            "ms_per_scene_p90": float(np.percentile(times, 90)),
            "grasps_moved": float(np.mean(grasps)),
        }
        if places:
            entry["placements_moved"] = float(np.mean(places))
        results["tasks"][task] = entry
        print(task, json.dumps(entry))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=False).stdout.strip()
    results.update(commit=commit, threads=args.threads, model=str(policy.path))
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS, json.dumps(results, indent=1) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()

"""Dataset generation speed and size: samples per second per task with 1 and 2 workers, bytes per
sample, and the projected time for 10,000 samples per task.

Run: ``.venv/bin/python benchmarks/bench_data.py [--num 20] [--tasks mug_on_rack ...]``. Per task
it generates ``--num`` samples (train split, seed 0) into temporary folders three times:

- ``cold``, one worker, with an empty per-object grasp cache: every new object instance pays its
  physics-checked grasp set, as the first pass of a fresh job does;
- ``warm`` with each worker count, the same seeds with the disk cache of the cold pass: the steady
  state of a long job, in which each instance's grasp set (24 mugs, 20 bottles, ... per split) has
  been computed once and hundreds of scenes reuse it.

The projection for 10,000 samples per task is ``instances x cold cost per instance + 10,000 / warm
rate`` (cold cost per instance = (cold time - warm time) / instances seen). Prints a table and
writes ``benchmarks/results/data.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from comok.data.generate import generate
from comok.data.store import DatasetStore
from comok.fileio import atomic_write_text
from comok.tasks import TASK_NAMES
from comok.worlds.tasks.cache import using_cache_dir

RESULTS = Path(__file__).parent / "results" / "data.json"
PROJECT = 10_000


def num_instances_of(task: str, split: str) -> int:
    """Object instances a task draws from on ``split`` (the grasp sets a long job computes once)."""
    from comok.worlds.objects import num_instances

    families = {
        "grasp": ("bottle", "box", "tripod", "mug"),
        "stable_placement": ("bottle", "box", "tripod"),
        "mug_on_rack": ("mug",),
        "pour": ("mug",),
        "cable_insertion": (),
    }[task]
    return sum(num_instances(f, split) for f in families)


def available(task: str) -> bool:
    """The task's world module exists (tasks are added one by one)."""
    return importlib.util.find_spec(f"comok.worlds.tasks.{task}") is not None


def measure(task: str, num: int, workers: int, split: str, num_points: int, cache: Path) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="bench_data_") as tmp, using_cache_dir(cache):
        out = Path(tmp) / "ds"
        start = time.perf_counter()
        generate(task=task, split=split, num=num, out=out, workers=workers, num_points=num_points, progress=False)
        seconds = time.perf_counter() - start
        store = DatasetStore(out)
        shard_bytes = sum(info.nbytes for info in store.manifest.shards.values())
        chains = sum(info.num_chains for info in store.manifest.shards.values())
        metas = [m for shard in store.manifest.shards for m in store.sample_metas(shard)]
        instances = len({json.dumps(sorted(m["objects"].values())) for m in metas})
    return {
        "seconds": seconds,
        "samples_per_s": num / seconds,
        "bytes_per_sample": shard_bytes / num,
        "chains_per_sample": chains / num,
        "object_sets": instances,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--num", type=int, default=20, help="samples per task and worker count (default 20)")
    parser.add_argument("--tasks", nargs="+", default=None, choices=TASK_NAMES, help="default: every task present")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="worker counts (default 1 2)")
    parser.add_argument("--split", default="train", choices=("train", "heldout"))
    parser.add_argument("--points", type=int, default=4096, help="points per sample (default 4096)")
    args = parser.parse_args()
    tasks = args.tasks or [t for t in TASK_NAMES if available(t)]
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    results: dict[str, Any] = {
        "machine": platform.machine(),
        "commit": commit,
        "num_per_task": args.num,
        "split": args.split,
        "num_points": args.points,
        "tasks": {},
    }
    print(f"{'task':<18} {'run':>8} {'samples/s':>10} {'kB/sample':>10} {'chains':>7} {'h per 10k':>10}")
    for task in tasks:
        entry: dict[str, Any] = {}
        with tempfile.TemporaryDirectory(prefix="bench_cache_") as cache_dir:
            cache = Path(cache_dir)
            entry["cold_workers_1"] = measure(task, args.num, 1, args.split, args.points, cache)
            for workers in args.workers:
                entry[f"warm_workers_{workers}"] = measure(task, args.num, workers, args.split, args.points, cache)
        cold, warm1 = entry["cold_workers_1"], entry["warm_workers_1"]
        instances = num_instances_of(task, args.split)
        per_instance = max(cold["seconds"] - warm1["seconds"], 0.0) / max(cold["object_sets"], 1)
        for key, fig in entry.items():
            fig["projected_hours_10k"] = (instances * per_instance + PROJECT / fig["samples_per_s"]) / 3600
            if key.startswith("cold"):
                fig["projected_hours_10k"] = PROJECT / fig["samples_per_s"] / 3600  # every sample cold
            print(
                f"{task:<18} {key.replace('_workers_', ' w'):>8} {fig['samples_per_s']:>10.3f} "
                f"{fig['bytes_per_sample'] / 1e3:>10.1f} {fig['chains_per_sample']:>7.1f} "
                f"{fig['projected_hours_10k']:>10.2f}"
            )
        entry["instances_in_split"] = instances
        entry["cold_seconds_per_instance"] = per_instance
        results["tasks"][task] = entry
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(RESULTS, json.dumps(results, indent=2) + "\n")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()

"""How the sampler's settings (steps, ``eta``) change the accuracy of the sampled candidates.

For each ``--settings`` pair ``steps,eta`` the policy samples ``--candidates`` chains on the first
``--scenes`` held-out scenes per task (generator seed = scene index, as ``comok eval actions``):

- mug on rack, cable insertion: median translation [mm] and rotation [deg] error of every
  candidate's action to the closest ground-truth chain, and the median realised translation error
  (:func:`comok.policy.evaluate.closest_errors`);
- pour: the share of candidates whose pour frame tilts the mug at least the pouring angle
  (``comok.worlds.tasks.pour.POUR_ANGLE``), the first thing the pour check asks.

No execution, so it runs in a minute or two per setting on 2 cores.

Run: ``.venv/bin/python benchmarks/bench_sampler.py --data runs/data5/heldout-sparse
runs/data5/heldout-dense [--settings 8,0 8,1 12,1] [--model DIR] [--out DIR]``. Writes
``sampler.json`` and ``sampler.md`` into ``--out`` (default ``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from comok.fileio import atomic_write_text

RESULTS = Path(__file__).parent / "results"
TASKS = ("mug_on_rack", "cable_insertion", "pour")


def tilt_deg(T: np.ndarray) -> float:
    """Angle [deg] between a frame's z axis and world up."""
    return math.degrees(math.acos(float(np.clip(T[2, 2], -1.0, 1.0))))


def measure(
    policy: Any, dataset: Any, task: str, scenes: int, steps: int, eta: float, candidates: int
) -> dict[str, float]:
    from comok.data.loader import collate
    from comok.policy.evaluate import closest_errors
    from comok.policy.predict import predict_batch
    from comok.policy.sampler import SamplerConfig
    from comok.worlds.tasks.pour import POUR_ANGLE

    sampler = SamplerConfig(num_candidates=candidates, steps=steps, eta=eta)
    indices = [i for i in range(len(dataset)) if dataset.meta(i)["task"] == task][:scenes]
    errors: dict[str, list[float]] = {"t_mm": [], "r_deg": [], "realised_t_mm": []}
    tilted: list[bool] = []
    for i in tqdm(indices, desc=f"{task} steps {steps} eta {eta}", leave=False):
        record = dataset.record(i)
        gen = torch.Generator().manual_seed(i)
        chains = predict_batch(policy, collate([dataset[i]]), [record.stage_manipulated], sampler, gen)[0]
        if task == "pour":
            tilted += [tilt_deg(c.stages[1].T_action_seq[-1]) >= math.degrees(POUR_ANGLE) for c in chains]
        else:
            found = closest_errors(chains, record.chains)
            for key in errors:
                errors[key] += found[key].tolist()
    if task == "pour":
        return {"scenes": len(indices), "tilted_share": float(np.mean(tilted)) if tilted else math.nan}
    medians = {f"{k}_median": float(np.median(v)) if v else math.nan for k, v in errors.items()}
    return {"scenes": len(indices), **medians}


def main(argv: list[str] | None = None) -> int:
    from comok.data.loader import ComokDataset, LoaderConfig
    from comok.policy.checkpoint import DEFAULT_MODEL, load_policy

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="held-out dataset folders")
    p.add_argument("--settings", nargs="+", default=["8,0", "8,1", "12,0", "12,1"], help="steps,eta pairs")
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--model", default=str(DEFAULT_MODEL))
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    policy = load_policy(args.model)
    dataset = ComokDataset(args.data, LoaderConfig(splits=("heldout",), augment=None, s_max=policy.model.cfg.s_max))
    rows = []
    for setting in args.settings:
        steps_text, eta_text = setting.split(",")
        steps, eta = int(steps_text), float(eta_text)
        row: dict[str, Any] = {"steps": steps, "eta": eta}
        for task in TASKS:
            row[task] = measure(policy, dataset, task, args.scenes, steps, eta, args.candidates)
        rows.append(row)
        print(json.dumps(row), flush=True)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    meta = {"model": args.model, "data": args.data, "scenes": args.scenes, "candidates": args.candidates,
            "commit": commit, "split": "heldout", "seed": "scene index"}  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "sampler.json", json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    lines = [
        "# Sampler settings against accuracy (held-out scenes)",
        "",
        f"Model `{args.model}`, {args.scenes} scenes per task, {args.candidates} candidates, commit {commit}; "
        f"data {', '.join(args.data)}.",
        "",
        "| steps | eta | mug t [mm] | mug rot [deg] | mug realised t [mm] | cable t [mm] | cable rot [deg] "
        "| cable realised t [mm] | pour tilted past the pouring angle |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        m, c = r["mug_on_rack"], r["cable_insertion"]
        lines.append(
            f"| {r['steps']} | {r['eta']:g} | {m['t_mm_median']:.1f} | {m['r_deg_median']:.1f} "
            f"| {m['realised_t_mm_median']:.1f} | {c['t_mm_median']:.1f} | {c['r_deg_median']:.1f} "
            f"| {c['realised_t_mm_median']:.1f} | {100 * r['pour']['tilted_share']:.0f}% |"
        )
    atomic_write_text(out / "sampler.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

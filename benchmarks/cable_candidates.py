"""Where a policy puts its cable-insertion candidates relative to the clamp's slot.

For the first ``--scenes`` held-out cable scenes (generator seed = scene index, as ``comok eval
actions``) each model samples ``--candidates`` chains; per candidate, its insert frame (the last
frame of the last stage) against the scene's ground-truth insert frames, whose positions are the
slot's two ends:

- ``ring_mm``: horizontal distance [mm] of the frame from the slot's centre (the midpoint of the
  two ends), next to ``end_mm``, the ends' own distance from it;
- ``facing_deg``: angle [deg] between the frame's x axis (horizontal part) and the direction from
  the frame to the slot's centre;
- ``yaw_deg``: the frame's yaw [deg] to the nearer of the slot's two directions (0 - 90; a
  candidate with a random yaw scores 45 in the median), and ``yaw_within_15``: the share within
  15 deg (random: 1/6).

Per scene, also ``canonical_axis_deg``: the yaw [deg] of the frame the network sees the scene in
with ``PolicyConfig.canonical_yaw`` (``comok.policy.model.scene_turn`` in the model's
``canonical_frame``: the principal horizontal axis of the clamp's mean patch shape, or that axis
turned onto the clamp's faces; whether or not the model has ``canonical_yaw`` on) to the nearer
slot direction, and ``canonical_within_10``, the share within 10 deg.

A candidate set with ``ring_mm`` near ``end_mm``, small ``facing_deg`` and a random ``yaw_deg``
lies on a ring around the slot, each frame pointing at its centre from a random side
(``docs/policy.md``, "Where a pose's place comes from").

Run: ``.venv/bin/python benchmarks/cable_candidates.py --data runs/data5/heldout-sparse
[--models DIR ...] [--out DIR]``. Writes ``cable_candidates.json`` into ``--out`` (default
``benchmarks/results``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from comok.fileio import atomic_write_text

RESULTS = Path(__file__).parent / "results"


def placement(candidates: np.ndarray, truth: np.ndarray) -> dict[str, np.ndarray]:
    """Per candidate insert frame ``(N, 4, 4)`` against the true ones ``(G, 4, 4)`` [m]: the
    figures of the module docstring (``end_mm`` per true frame)."""
    centre = truth[:, :2, 3].mean(0)
    to_centre = centre - candidates[:, :2, 3]
    ring = np.linalg.norm(to_centre, axis=1)
    x = candidates[:, :2, 0] / np.linalg.norm(candidates[:, :2, 0], axis=1, keepdims=True)
    facing = np.degrees(np.arccos(np.clip((x * to_centre).sum(1) / np.maximum(ring, 1e-9), -1.0, 1.0)))
    end = np.linalg.norm(truth[:, :2, 3] - centre, axis=1)
    return {
        "ring_mm": 1000 * ring,
        "end_mm": 1000 * end,
        "facing_deg": facing,
        "yaw_deg": yaw_to_axis(candidates, truth),
    }


def yaw_to_axis(frames: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per frame ``(N, 4, 4)`` (its x axis), the yaw [deg] to the nearest of the true frames'
    ``(G, 4, 4)`` x axes taken as axes (0 - 90)."""
    yaw, yaw_true = (np.arctan2(T[:, 1, 0], T[:, 0, 0]) for T in (frames, truth))
    # the slot's direction is an axis: compare doubled angles, then halve
    err: np.ndarray = np.degrees(np.abs(np.angle(np.exp(2j * (yaw[:, None] - yaw_true[None])))) / 2).min(1)
    return err


def measure(model: str, data: list[str], scenes: int, candidates: int) -> dict[str, Any]:
    from comok.data.loader import collate
    from comok.policy.checkpoint import load_policy
    from comok.policy.evaluate import eval_dataset, task_indices
    from comok.policy.model import scene_turn
    from comok.policy.objective import inputs_from_batch
    from comok.policy.predict import predict_batch
    from comok.policy.sampler import SamplerConfig

    policy = load_policy(model)
    dataset, _ = eval_dataset(policy, data, "heldout")
    found: dict[str, list[float]] = {}
    sampler = SamplerConfig(num_candidates=candidates)
    for i in tqdm(task_indices(dataset, "cable_insertion", scenes), desc=model, leave=False):
        record = dataset.record(i)
        batch = collate([dataset[i]])
        chains = predict_batch(policy, batch, [record.stage_manipulated], sampler, torch.Generator().manual_seed(i))[0]
        truth = np.stack([c.stages[-1].T_action_seq[-1] for c in record.chains])
        figures = placement(np.stack([c.stages[-1].T_action_seq[-1] for c in chains]), truth)
        x = inputs_from_batch(batch, policy.texts)
        turn = np.eye(4)[None]
        turn[0, :3, :3] = scene_turn(x, policy.model.cfg.canonical_frame)[0].numpy()
        figures["canonical_axis_deg"] = yaw_to_axis(turn, truth)
        for key, values in figures.items():
            found.setdefault(key, []).extend(values.tolist())
    out: dict[str, Any] = {k: float(np.median(v)) for k, v in found.items()}
    out["ring_mm_p10_p90"] = [float(np.percentile(found["ring_mm"], q)) for q in (10, 90)]
    out["yaw_within_15"] = float(np.mean(np.asarray(found["yaw_deg"]) < 15))
    out["canonical_within_10"] = float(np.mean(np.asarray(found["canonical_axis_deg"]) < 10))
    return out


def main(argv: list[str] | None = None) -> int:
    from comok.policy.checkpoint import DEFAULT_MODEL

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="held-out dataset folders with cable scenes")
    p.add_argument("--models", nargs="+", default=[str(DEFAULT_MODEL)])
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report: dict[str, Any] = {"meta": {"data": args.data, "scenes": args.scenes, "candidates": args.candidates,
                                       "commit": commit, "split": "heldout", "seed": "scene index"}}  # fmt: skip
    repo = Path(__file__).resolve().parents[1]
    for model in args.models:
        path = Path(model).resolve()
        name = str(path.relative_to(repo)) if path.is_relative_to(repo) else model
        report[name] = measure(model, args.data, args.scenes, args.candidates)
        print(name, json.dumps(report[name]), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "cable_candidates.json", json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""How well the frame the network sees a scene in lines up with the scene's labels, for both
``PolicyConfig.canonical_frame`` values (``docs/policy.md``, "A box's faces").

Per scene (the first ``--scenes`` of each kind in ``--data``), the frame of
:func:`comok.policy.model.scene_turn` (``"axis"``: the principal horizontal axis of the last
stage's o_env; ``"faces"``: that axis turned onto the region's faces where they stand square to
each other) against a label direction that should lie along one of the frame's axes:

- grasp scenes about ``--object`` (a box by default): each label's closing axis (the grasp
  frame's y);
- cable insertion: each label's insert frame's x axis (the slot's direction).

``off_axes_deg`` is the median over a scene's labels of the angle [deg] from that direction's
horizontal part to the nearest of the frame's axes (0 - 45; a random frame scores 22.5), and the
report gives its median over the scenes and the share of scenes over 10 deg. Every task's
``strength`` (:func:`comok.policy.pointcloud.faces_yaw` of the region; the faces frame applies
at :data:`comok.policy.pointcloud.FACES_MIN_STRENGTH` or more) comes with its range and the share
of scenes at or over it, by the object a scene is about.

Run: ``.venv/bin/python benchmarks/scene_frame.py --data runs/data6/train --split train
[--scenes 60] [--object box] [--out DIR]``. Writes ``scene_frame.json`` into ``--out`` (default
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
FRAMES = ("axis", "faces")


def off_axes_deg(directions: np.ndarray, turn: np.ndarray) -> float:
    """Median angle [deg] from the horizontal parts of ``directions (N, 3)`` to the nearest axis
    of the frame turned by ``turn (3, 3)`` about z."""
    frame = np.degrees(np.arctan2(turn[1, 0], turn[0, 0]))
    angle = np.degrees(np.arctan2(directions[:, 1], directions[:, 0]))
    return float(np.median(np.abs((angle - frame + 45) % 90 - 45)))


def measure(data: list[str], split: str, scenes: int, obj: str) -> dict[str, Any]:
    from comok.data.loader import collate
    from comok.policy.checkpoint import load_default_policy
    from comok.policy.evaluate import eval_dataset, task_indices
    from comok.policy.model import region_turn, scene_region_shapes
    from comok.policy.objective import inputs_from_batch
    from comok.policy.pointcloud import FACES_MIN_STRENGTH, faces_yaw

    policy = load_default_policy()  # for the stage layout and the text embeddings only
    dataset, _ = eval_dataset(policy, data, split)
    picked: dict[str, list[int]] = {}  # the first scenes of each task, of each grasped object
    for task in ("grasp", "stable_placement", "cable_insertion", "mug_on_rack", "pour"):
        for i in task_indices(dataset, task, len(dataset)):
            name = f"grasp {dataset.scene_object(i)}" if task == "grasp" else task
            if len(picked.setdefault(name, [])) < scenes:
                picked[name].append(i)
    column = {f"grasp {obj}": 1, "cable_insertion": 0}  # the label axis that should lie along the frame's
    off: dict[str, dict[str, list[float]]] = {kind: {f: [] for f in FRAMES} for kind in column}
    by_kind: dict[str, list[float]] = {}
    for name, indices in picked.items():
        for i in tqdm(indices, desc=name, leave=False):
            shapes = scene_region_shapes(inputs_from_batch(collate([dataset[i]]), policy.texts))  # once per scene
            by_kind.setdefault(name, []).append(float(faces_yaw(shapes[0].double())[1]))
            if name in column:
                chains = dataset.record(i).chains
                directions = np.stack([c.stages[-1].T_action_seq[-1][:3, column[name]] for c in chains])
                for f in FRAMES:
                    off[name][f].append(off_axes_deg(directions, region_turn(shapes, f)[0].double().numpy()))
    out: dict[str, Any] = {"alignment": {}, "strength": {}}
    for kind, per_frame in off.items():
        out["alignment"][kind] = {
            f: {"scenes": len(v), "median_deg": float(np.median(v)), "over_10_deg": float(np.mean(np.asarray(v) > 10))}
            for f, v in per_frame.items()
        }
    out["strength"] = {
        k: {
            "scenes": len(v),
            "min": min(v),
            "max": max(v),
            "faces_share": float(np.mean(np.asarray(v) >= FACES_MIN_STRENGTH)),
        }
        for k, v in sorted(by_kind.items())
    }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", nargs="+", required=True, help="dataset folders")
    p.add_argument("--split", default="train")
    p.add_argument("--scenes", type=int, default=60, help="scenes per task (and per grasped object)")
    p.add_argument("--object", default="box", help="the grasped object whose closing axes are measured")
    p.add_argument("--out", default=str(RESULTS))
    args = p.parse_args(argv)
    torch.set_num_threads(2)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    report = {
        "meta": {
            "data": args.data,
            "split": args.split,
            "scenes": args.scenes,
            "object": args.object,
            "commit": commit,
        },
        **measure(args.data, args.split, args.scenes, args.object),
    }
    print(json.dumps(report, indent=1), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "scene_frame.json", json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

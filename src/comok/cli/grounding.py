"""``comok grounding train|eval``: the region-grounding network (stage text + cloud -> region masks)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
from pathlib import Path
from typing import Any


def register(sub: Any) -> None:
    p = sub.add_parser("grounding", help="train or evaluate the region-grounding network")
    gsub = p.add_subparsers(dest="grounding_command", metavar="ACTION", required=True)
    t = gsub.add_parser("train", help="train on dataset folders (instance-label masks)")
    t.add_argument("--data", nargs="+", required=True, metavar="DIR")
    t.add_argument("--out", required=True, metavar="DIR", help="output folder (model/, checkpoint/, metrics)")
    t.add_argument("--steps", type=int, help="optimizer steps (default 1500)")
    t.add_argument("--batch-size", type=int, help="scenes per step (default 8)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint")
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(run=run_train)
    e = gsub.add_parser("eval", help="mean IoU of the predicted regions per task and role")
    e.add_argument("--model", metavar="DIR", help="model or output folder (default: the shipped model)")
    e.add_argument("--data", nargs="+", required=True, metavar="DIR")
    e.add_argument("--split", default="heldout", choices=("train", "heldout"))
    e.add_argument("--per-task", type=int, default=50, help="samples per task (default 50)")
    e.add_argument("--out", metavar="DIR", help="report folder (default: the model folder)")
    e.set_defaults(run=run_eval)


def run_train(args: argparse.Namespace) -> int:
    from comok.policy.grounding_train import DEFAULT_TRAIN, train_grounding

    overrides = {k: v for k, v in (("steps", args.steps), ("batch_size", args.batch_size)) if v is not None}
    cfg = dataclasses.replace(DEFAULT_TRAIN, seed=args.seed, **overrides)
    out = train_grounding(args.data, args.out, train_cfg=cfg, resume=args.resume, progress=not args.no_progress)
    print(f"trained: {out / 'model'} (metrics in {out / 'metrics.jsonl'})")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from comok.policy.grounding_train import (
        DEFAULT_GROUNDING,
        evaluate_grounding,
        load_grounding,
        write_grounding_report,
    )

    model = load_grounding(args.model)
    results = evaluate_grounding(model, args.data, args.split, args.per_task)
    out = Path(args.out) if args.out else Path(args.model or DEFAULT_GROUNDING)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    meta = {"split": args.split, "per_task": args.per_task, "data": args.data, "commit": commit,
            "step": model.config.get("step")}  # fmt: skip
    write_grounding_report(results, out, meta)
    print((out / "grounding.md").read_text("utf-8"))
    print(json.dumps(results["all"]))
    return 0

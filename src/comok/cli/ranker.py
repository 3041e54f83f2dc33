"""``comok ranker label|fit``: the learned ranking head (:mod:`comok.policy.ranker`)."""

from __future__ import annotations

import argparse
import json
from typing import Any

from comok.tasks import TASK_NAMES

RANKING_HELP = (
    "ranking score: auto (default: the model's ranking head where it knows the task, else renoise), "
    "learned, renoise or last_step"
)


def register(sub: Any) -> None:
    p = sub.add_parser("ranker", help="label the policy's candidates by execution and fit its ranking head")
    rsub = p.add_subparsers(dest="ranker_command", metavar="ACTION", required=True)
    lab = rsub.add_parser("label", help="sample candidates on training scenes and execute each (resumable)")
    lab.add_argument("--checkpoint", required=True, metavar="DIR", help="model folder or run folder")
    lab.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s) holding the split")
    lab.add_argument("--tasks", nargs="+", required=True, choices=TASK_NAMES)
    lab.add_argument("--scenes", type=int, required=True, help="scenes per task (the first of the data)")
    lab.add_argument("--first", type=int, default=0, help="skip this many scenes of each task first (default 0)")
    lab.add_argument("--candidates", type=int, default=16, help="candidates per scene (default 16)")
    lab.add_argument("--split", default="train", choices=("train", "heldout"))
    lab.add_argument("--seed", type=int, default=0)
    lab.add_argument("--out", required=True, metavar="DIR", help="labels folder (jobs on other tasks may share it)")
    lab.add_argument("--no-progress", action="store_true")
    lab.set_defaults(run=run_label)
    fit = rsub.add_parser(
        "fit",
        help="fit a head on labelled candidates of some tasks; writes ranker.json beside the weights, "
        "keeping the heads of other tasks",
    )
    fit.add_argument("--checkpoint", required=True, metavar="DIR", help="the model folder that labelled them")
    fit.add_argument(
        "--labels", nargs="+", required=True, metavar="DIR", help="what `comok ranker label` wrote (one or more jobs)"
    )
    fit.add_argument(
        "--tasks",
        nargs="+",
        choices=TASK_NAMES,
        help="fit one head on these tasks' scenes (default: every task labelled)",
    )
    fit.add_argument("--steps", type=int, help="optimizer steps (default 3000)")
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument("--no-progress", action="store_true")
    fit.set_defaults(run=run_fit)


def run_label(args: argparse.Namespace) -> int:
    from comok.policy.checkpoint import load_policy
    from comok.policy.ranker_train import label_candidates

    policy = load_policy(args.checkpoint)
    done = label_candidates(
        policy, args.data, args.out, args.tasks, args.scenes, args.candidates, args.split, args.seed,
        progress=not args.no_progress, first=args.first,
    )  # fmt: skip
    print(f"labelled {done} scenes into {args.out}")
    return 0


def run_fit(args: argparse.Namespace) -> int:
    import dataclasses

    from comok.policy.checkpoint import load_policy
    from comok.policy.ranker import (
        RANKER_CONFIG,
        Ranker,
        RankerConfig,
        RankerError,
        load_ranker,
        save_ranker,
        weights_digest,
    )
    from comok.policy.ranker_train import fit_ranker

    policy = load_policy(args.checkpoint, ranker=False)
    try:
        ranker = load_ranker(policy.path, policy.model) or Ranker([], weights_digest(policy.path))
    except RankerError as exc:  # a stale head is replaced, not a reason to stop
        print(f"replacing the model's ranking heads: {exc}")
        ranker = Ranker([], weights_digest(policy.path))
    cfg = RankerConfig(seed=args.seed)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, steps=args.steps)
    head = fit_ranker(policy, args.labels, cfg, progress=not args.no_progress, tasks=args.tasks)
    ranker, replaced = ranker.with_head(head)
    save_ranker(policy.path, ranker)
    print(json.dumps(head.figures, indent=2))
    for tasks in replaced:
        print(f"replaced the head of {', '.join(tasks)}")
    heads = "; ".join(", ".join(h.tasks) for h in ranker.heads)
    print(f"ranking heads: {policy.path / RANKER_CONFIG} ({heads})")
    return 0

"""``comok train`` and ``comok eval actions``: train the policy, evaluate its action distribution."""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

from comok.cli.ranker import RANKING_HELP
from comok.errors import InvalidInputError
from comok.tasks import TASK_NAMES


def register(sub: Any) -> None:
    p = sub.add_parser("train", help="train the policy on dataset folders (one process, or under torchrun)")
    p.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s) from comok generate")
    p.add_argument("--out", required=True, metavar="RUN", help="run folder (checkpoints, metrics, model)")
    p.add_argument("--config", metavar="JSON", help="config file with sections policy / train / augment")
    p.add_argument("--steps", type=int, help="override train.steps (with --resume: move the run's end)")
    p.add_argument("--batch-size", type=int, help="override train.batch_size")
    p.add_argument("--workers", type=int, help="override train.workers (DataLoader processes)")
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.add_argument(
        "--init",
        metavar="MODEL",
        help="start from this model's weights (model, run or checkpoint folder; 'default': the shipped one)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(run=run_train)

    e = sub.add_parser("eval", help="evaluate a trained policy")
    esub = e.add_subparsers(dest="what", metavar="WHAT", required=True)
    a = esub.add_parser("actions", help="errors / valid ratios of sampled candidates on held-out instances")
    a.add_argument("--checkpoint", required=True, metavar="RUN", help="run folder, model folder or checkpoint")
    a.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s) holding the split")
    a.add_argument("--split", default="heldout", choices=("train", "heldout"))
    a.add_argument("--tasks", nargs="+", choices=TASK_NAMES, help="default: every task in the data")
    a.add_argument("--scenes", type=int, default=20, help="scenes per task (default 20)")
    a.add_argument("--candidates", type=int, default=32, help="candidates per scene (default 32)")
    a.add_argument("--check", type=int, default=8, help="candidates executed per scene, dense tasks (default 8)")
    a.add_argument("--steps", type=int, default=8, help="sampler steps (default 8)")
    a.add_argument(
        "--eta", type=float, help="sampler: share of fresh noise per step, 0 .. 1 (default: the sampler's, 1)"
    )
    a.add_argument(
        "--ranking",
        help=RANKING_HELP,
    )
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--no-execute", action="store_true", help="do not execute top candidates of sparse tasks")
    a.add_argument(
        "--no-grasp-check",
        action="store_true",
        help="skip the valid ratio and top-1 success in checked order (the order `comok predict` writes)",
    )
    a.add_argument(
        "--no-refine", action="store_true", help="skip the valid ratios of the candidates refined on the cloud"
    )
    a.add_argument("--out", metavar="DIR", help="report folder (default RUN/eval-<split>)")
    a.add_argument("--no-progress", action="store_true")
    a.set_defaults(run=run_eval)
    d = esub.add_parser(
        "denoising", help="denoising error per pose slot, component and noise level (what the model has learnt)"
    )
    d.add_argument("--checkpoint", required=True, metavar="RUN", help="run folder, model folder or checkpoint")
    d.add_argument("--data", nargs="+", required=True, metavar="DIR", help="dataset folder(s) holding the split")
    d.add_argument("--split", default="heldout", choices=("train", "heldout"))
    d.add_argument("--tasks", nargs="+", choices=TASK_NAMES, help="default: every task in the data")
    d.add_argument("--scenes", type=int, default=32, help="scenes per task (default 32)")
    d.add_argument(
        "--levels", nargs="+", type=float, default=None, help="noise levels s in (0, 1] (default 0.01 0.03 0.1 0.3)"
    )
    d.add_argument("--draws", type=int, default=8, help="noise draws per scene and level (default 8)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument(
        "--objects", nargs="+", metavar="NAME", help="only the scenes about these objects (e.g. box: a grasp's object)"
    )
    d.add_argument("--out", metavar="DIR", help="report folder (default RUN/denoising-<split>)")
    d.set_defaults(run=run_eval_denoising)


def run_train(args: argparse.Namespace) -> int:
    from comok.policy.trainer import load_run_config, train

    cfg = load_run_config(args.config)
    horizon = args.steps if args.resume else None
    overrides = {
        k: v
        for k, v in (("steps", args.steps), ("batch_size", args.batch_size), ("workers", args.workers))
        if v is not None
    }
    workers = None
    if args.resume:
        # the schedule and the batches come from the checkpoint; the number of loader processes
        # changes nothing but speed (each batch is drawn from its step's seed), so it may change
        overrides.pop("steps", None)
        workers = overrides.pop("workers", None)
    if overrides:
        if args.resume:
            raise InvalidInputError("--resume", "takes its config from the checkpoint", "drop --batch-size")
        cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **overrides))
    init = None
    if args.init is not None:
        from comok.policy.checkpoint import DEFAULT_MODEL

        init = DEFAULT_MODEL if args.init == "default" else args.init
    run = train(
        args.data,
        args.out,
        cfg,
        resume=args.resume,
        progress=not args.no_progress,
        horizon=horizon,
        workers=workers,
        init=init,
    )
    print(f"trained: {run / 'model'} (metrics in {run / 'metrics.jsonl'})")
    return 0


def run_eval(args: argparse.Namespace) -> int:
    from comok.policy.checkpoint import load_policy
    from comok.policy.evaluate import EvalConfig, evaluate_actions

    policy = load_policy(args.checkpoint)
    cfg = EvalConfig(
        scenes=args.scenes,
        candidates=args.candidates,
        check=args.check,
        steps=args.steps,
        eta=EvalConfig.eta if args.eta is None else args.eta,
        ranking=args.ranking or EvalConfig.ranking,
        seed=args.seed,
        execute_sparse=not args.no_execute,
        grasp_check=not args.no_grasp_check,
        refine=not args.no_refine,
    )
    out = Path(args.out) if args.out else Path(args.checkpoint) / f"eval-{args.split}"
    report = evaluate_actions(policy, args.data, out, cfg, args.split, args.tasks, progress=not args.no_progress)
    print((out / "actions.md").read_text("utf-8"))
    print(json.dumps({t: {k: v for k, v in r.items() if k != "raw"} for t, r in report["tasks"].items()}, indent=1))
    return 0


def run_eval_denoising(args: argparse.Namespace) -> int:
    from comok.policy.checkpoint import load_policy
    from comok.policy.denoising_report import LEVELS, evaluate_denoising

    policy = load_policy(args.checkpoint)
    out = Path(args.out) if args.out else Path(args.checkpoint) / f"denoising-{args.split}"
    levels = tuple(args.levels or LEVELS)
    evaluate_denoising(
        policy, args.data, out, args.split, args.tasks, args.scenes, levels, args.draws, args.seed, args.objects
    )
    print((out / "denoising.md").read_text("utf-8"))
    return 0

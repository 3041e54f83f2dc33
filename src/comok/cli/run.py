"""``comok run``: one episode of the full loop in a simulated world with the arm (observe, plan the
stages, sample chains, plan the arm's motion, execute, check), with a per-step timing line."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from comok.cli.ranker import RANKING_HELP


def register(sub: Any) -> None:
    p = sub.add_parser("run", help="run one episode end to end in a simulated world with the arm")
    p.add_argument("--task", required=True, metavar="SENTENCE", help='e.g. "hang the mug on the rack"')
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--split", default="heldout", choices=("train", "heldout"), help="object instances")
    p.add_argument("--source", default="policy", choices=("policy", "expert"),
                   help="candidate chains from the policy (default) or the scene's ground truth")  # fmt: skip
    p.add_argument("--model", metavar="DIR", help="model or run folder (default: the shipped model)")
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--steps", type=int, default=8, help="sampler steps (default 8)")
    p.add_argument(
        "--ranking",
        help=RANKING_HELP,
    )
    p.add_argument("--closed-loop", action="store_true",
                   help="look again at a held object before its stage, re-target the stage")  # fmt: skip
    p.add_argument("--no-search", action="store_true",
                   help="release where a held stage's last move stopped short (no back-off and retry)")  # fmt: skip
    p.add_argument("--no-refine", action="store_true",
                   help="plan the policy's candidates unrefined by the observed cloud")  # fmt: skip
    p.add_argument("--render", metavar="VIDEO", help="write the execution as a .gif or .mp4")
    p.add_argument("--json", metavar="FILE", help="write the episode record as JSON")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from comok.execution.episode import EpisodeConfig, run_episode
    from comok.execution.search import SearchConfig
    from comok.fileio import atomic_write_text
    from comok.planning.refine import RefineConfig
    from comok.planning.task_planner import SentencePlanner
    from comok.policy.checkpoint import load_default_policy, load_policy
    from comok.worlds.recording import check_video_path
    from comok.worlds.tasks.base import check_seed

    check_seed(args.seed)
    if args.render:
        check_video_path(args.render)
    cfg = EpisodeConfig(
        split=args.split,
        source=args.source,
        candidates=args.candidates,
        steps=args.steps,
        ranking=args.ranking or EpisodeConfig.ranking,
        closed_loop=args.closed_loop,
        search=None if args.no_search else SearchConfig(),
        refine=None if args.no_refine else RefineConfig(),
    )
    policy = None
    if args.source == "policy":
        policy = load_policy(args.model) if args.model else load_default_policy()
    planner = SentencePlanner(texts=policy.texts) if policy is not None else SentencePlanner()
    spec, similarity = planner.match(args.task)
    result = run_episode(spec.name, args.seed, cfg, policy, render=args.render, sentence=args.task)
    status = "success" if result.success else f"FAILED ({result.outcome})"
    print(f"{spec.name} (matched {similarity:.2f}), {args.split} scene {args.seed}: {status}: {result.reason}")
    print(f"candidates {len(result.candidates)}, executed #{result.chosen}; " + result.timing_line())
    for look in result.tracking:
        done = "re-targeted" if look.trusted and not look.reason else f"kept the plan: {look.reason}"
        off = f"{look.shift_mm:.1f} mm / {look.shift_deg:.1f} deg"
        print(f"closed loop: the {look.name} was {off} from where the hand carried it; {done}")
    if result.regrasps:
        print(f"regrasp: the fingers closed on nothing; looked and planned again {result.regrasps} time(s)")
    for sr in result.searches:
        how = (
            f"reached at offset {sr.reached[0] * 1000:+.0f}, {sr.reached[1] * 1000:+.0f} mm"
            if sr.reached
            else "did not reach"
        )
        print(
            f"search: stage {sr.stage + 1}'s last move stopped {sr.shortfall * 1000:.0f} mm short;"
            f" {sr.tries} tries, {how}"
        )
    if args.render:
        print(f"video: {args.render}")
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(result.to_dict(), indent=1))
    return 0 if result.success else 1

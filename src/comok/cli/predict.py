"""``comok predict``: task sentence + a user's point cloud -> candidate chains (chain JSON) for a
robot's own planner. Runs the task planner, the region masks (from the cloud's labels) and the policy,
refines each candidate's grasps and placements on the cloud (:mod:`comok.planning.refine`), then
orders the candidates by the point-cloud grasp check (:mod:`comok.planning.grasp_check`),
moves those whose held object passes through its ``o_env`` behind (:mod:`comok.planning.env_check`)
and those whose release puts the object into another object behind the rest
(:mod:`comok.planning.place_check`; both read the cloud's labels, or the grounded regions). The
cloud should not hold the robot's own points."""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path
from typing import Any

from comok.cli.ranker import RANKING_HELP


def register(sub: Any) -> None:
    p = sub.add_parser("predict", help="predict candidate chains for a point cloud and a task sentence")
    p.add_argument("--cloud", required=True, metavar="NPZ", help="points (N, 3) [m], world z up; instance + names")
    p.add_argument("--task", required=True, metavar="SENTENCE", help='e.g. "hang the mug on the rack"')
    p.add_argument("--out", required=True, metavar="JSON", help="chain file to write (comok.chains/1)")
    p.add_argument("--model", metavar="DIR", help="model or run folder (default: the shipped model)")
    p.add_argument("--held", metavar="OBJECT", help="object already in the gripper (its grasp stage is skipped)")
    p.add_argument("--grounding", metavar="DIR", help="region-grounding model (default: the shipped one)")
    p.add_argument("--candidates", type=int, default=32)
    p.add_argument("--steps", type=int, default=8, help="sampler steps (default 8)")
    p.add_argument(
        "--ranking",
        help=RANKING_HELP,
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-refine", action="store_true", help="write the policy's candidates unrefined by the cloud")
    p.add_argument("--no-grasp-check", action="store_true", help="keep the policy's order (no point-cloud grasp check)")
    p.add_argument("--no-place-check", action="store_true", help="do not demote candidates with a blocked release")
    p.add_argument("--no-env-check", action="store_true", help="do not demote candidates moving through their o_env")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from comok.action import CandidateSet, save_chains
    from comok.planning.ordering import order_candidates
    from comok.planning.refine import refine_candidates
    from comok.planning.task_planner import SentencePlanner
    from comok.policy.checkpoint import load_default_policy, load_policy
    from comok.policy.grounding_train import default_grounder
    from comok.policy.predict import predict_cloud
    from comok.policy.sampler import SamplerConfig
    from comok.sensors import load_point_cloud

    start = time.perf_counter()
    cloud = load_point_cloud(args.cloud)
    policy = load_policy(args.model) if args.model else load_default_policy()
    plan = SentencePlanner(texts=policy.texts).plan(args.task, objects=cloud.names, held=args.held)
    grounder = default_grounder(args.grounding)
    t_plan = time.perf_counter()
    sampler = SamplerConfig(
        num_candidates=args.candidates, steps=args.steps, ranking=args.ranking or SamplerConfig.ranking
    )
    regions: list[Any] = []
    chains = predict_cloud(policy, cloud, plan, sampler, args.seed, grounder, regions)
    env = [stage.env for stage in plan.stages]
    labelled = regions[0] if regions else None  # the grounded regions, for the placements and the checks
    if not args.no_refine:
        chains = refine_candidates(chains, cloud, env, labelled=labelled)
    ordered = order_candidates(
        chains, cloud, env, not args.no_grasp_check, not args.no_place_check, not args.no_env_check, labelled
    )
    chains, checked = ordered.chains, ""
    if ordered.clearance is not None:
        checked = f"; grasp check: {sum(c > -math.inf for c in ordered.clearance)} clear"
    if ordered.overlap is not None:
        checked += f"; env check: {sum(n > 0 for n, _ in ordered.overlap)} through their o_env"
    if ordered.blocked is not None:
        checked += f"; release check: {sum(ordered.blocked)} blocked"
    t_policy = time.perf_counter()
    path = save_chains(Path(args.out), CandidateSet(tuple(chains), task=args.task))
    print(
        f"{plan.task} ({plan.similarity:.2f}): {len(plan.stages)} stage(s) "
        f"{' -> '.join(s.text for s in plan.stages)}; {len(chains)} candidates{checked}, "
        f"first's score {chains[0].score:.3g}"
    )
    print(f"wrote {path}  (load + plan {t_plan - start:.2f} s, policy {t_policy - t_plan:.2f} s)")
    return 0

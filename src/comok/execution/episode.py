"""One episode of the full loop in a simulated world, with the arm:

observe (ray-cast point cloud) -> task planner -> policy (candidate chains) -> grasp and release
checks on the cloud -> end-effector targets, IK, collision-free paths and candidate selection -> execution by
the position-controlled arm -> the task's success check. With ``closed_loop`` (opt-in) the arm stops at the
lead-in of a held-object stage, looks again and re-targets the rest of the chain to where the
object is seen in the hand (:mod:`comok.execution.closed_loop`). Two recoveries are on by
default: when the fingers closed on nothing at the first grasp of a rigid object (seen from their
opening after the lift), the arm goes back, looks again and the task is sampled and planned anew
(``regrasps``); when a held stage's last move stops short in contact, the executor backs off and
tries again to the side (``search``, :mod:`comok.execution.search`).

``source="expert"`` replaces the perception and policy steps by the scene's ground-truth label set
(computed in a floating-gripper twin of the same seeded scene, shuffled by the seed): it measures
the motion and execution layers alone.

Outcomes (the failure taxonomy of the execution benchmark): ``success``; ``perception_failed``
(the planner or the observation could not give the policy its input); ``unreachable``,
``in_collision``, ``no_path`` (no candidate could be planned; the most common reason among the
tried candidates); ``grasp_slip`` (executed and failed, and a held object had left the hand
after the lift or before the release: :class:`~comok.execution.arm_executor.HoldCheck`);
``task_failed`` (executed, the objects stayed in the hand, but the success check failed).
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from comok.action import ActionChain
from comok.errors import MOTION_FAILURES, ComokError, InvalidInputError, MotionError
from comok.execution.closed_loop import Tracking, TrackingConfig
from comok.execution.search import SearchConfig, SearchRecord
from comok.planning.motion import MotionConfig
from comok.planning.refine import RefineConfig

SOURCES = ("policy", "expert")
REGION_SOURCES = ("labels", "grounding")
OUTCOMES = ("success", "perception_failed", *MOTION_FAILURES, "grasp_slip", "task_failed")
TIMING_KEYS = ("perception", "sampling", "ik", "planning", "execution")
EMPTY_OPENING = 0.001  # [m]
"""Closed fingers nearer than this hold nothing: after a mug's grasp the fingers stay 6.8 - 7.0 mm
apart (held-out mug episodes 0 and 1), where they closed on nothing they came to 0.0 mm (24, 38)."""


@dataclass(frozen=True)
class EpisodeConfig:
    """Settings of :func:`run_episode`.

    Attributes:
        split: Which object instances the scene draws (``"heldout"`` or ``"train"``).
        source: ``"policy"`` (the shipped or given model) or ``"expert"`` (ground-truth chains).
        candidates: Chains sampled by the policy.
        steps: Sampler steps.
        eta: The sampler's share of fresh noise per step (:class:`~comok.policy.sampler.SamplerConfig`).
        ranking: The sampler's ranking score (:data:`~comok.policy.sampler.RANKINGS`).
        max_tries: Candidates planned at most (ranked order).
        enough: Stop planning once this many are feasible; the shortest joint path among them wins,
            compared inside the best tier of the cloud checks (:class:`~comok.planning.ordering.Ordered`).
        grasp_check: Plan the policy's candidates in the order of their grasps' clearance on the
            observed cloud (:mod:`comok.planning.grasp_check`; its time counts as planning);
            off: in the policy's order.
        place_check: Then move the candidates whose release puts the object into another object
            (:mod:`comok.planning.place_check`) behind the others.
        env_check: Move the candidates whose held object passes through its stage's ``o_env``
            (:mod:`comok.planning.env_check`) behind the others, before the release check.
        closed_loop: Re-observe the held object at the lead-in of its stage and re-target the
            stage to where it is seen (policy source; rigid objects); ``tracking`` sets how. Off
            by default: it did not raise the success rates measured so far (``docs/motion.md``).
        regions: Where the stage regions come from: ``"labels"`` (the simulator's instance labels)
            or ``"grounding"`` (the learned grounding model on a cloud stripped of object labels,
            as a real sensor gives it; the robot's own points are still removed first). With
            grounding, the env and release checks read the grounded regions (one instance per
            region; with several they see no labels).
        motion: Motion generation settings.
        regrasps: When the fingers closed on nothing at the first grasp of a rigid object (seen
            from their opening after the lift, :func:`hand_empty`), look again and sample and plan
            the task anew from there, at most this many times (policy source; 0: never).
        search: When a held stage's last move (insert, hang, place) stops short of its target,
            back off and try again a little to the side (:mod:`comok.execution.search`); None: off.
        refine: Refine the policy's grasps and placements on the observed cloud before they are
            ordered (:mod:`comok.planning.refine`; its time counts as planning); None: off.
    """

    split: str = "heldout"
    source: str = "policy"
    candidates: int = 32
    steps: int = 8
    eta: float = 1.0
    ranking: str = "auto"
    max_tries: int = 16
    enough: int = 3
    grasp_check: bool = True
    place_check: bool = True
    env_check: bool = True
    closed_loop: bool = False
    regions: str = "labels"
    motion: MotionConfig = field(default_factory=MotionConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    search: SearchConfig | None = field(default_factory=SearchConfig)
    regrasps: int = 1
    refine: RefineConfig | None = field(default_factory=RefineConfig)

    def __post_init__(self) -> None:
        if self.split not in ("train", "heldout"):
            raise InvalidInputError("split", f"unknown split {self.split!r}", "choose train or heldout")
        if self.source not in SOURCES:
            raise InvalidInputError("source", f"unknown source {self.source!r}", f"choose one of {', '.join(SOURCES)}")
        if self.regions not in REGION_SOURCES:
            raise InvalidInputError(
                "regions", f"unknown {self.regions!r}", f"choose one of {', '.join(REGION_SOURCES)}"
            )
        if not 0.0 <= self.eta <= 1.0:
            raise InvalidInputError("eta", f"must be in [0, 1], got {self.eta!r}")
        if not isinstance(self.regrasps, int) or self.regrasps < 0:
            raise InvalidInputError("regrasps", f"must be an integer >= 0, got {self.regrasps!r}")
        for name in ("candidates", "steps", "max_tries", "enough"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InvalidInputError(name, f"must be a positive integer, got {value!r}")


@dataclass
class EpisodeResult:
    """What happened in one episode: outcome (see :data:`OUTCOMES`), the check's or the planner's
    reason, wall-clock seconds per step of the loop (:data:`TIMING_KEYS`), the candidates and the
    index of the executed one."""

    task: str
    seed: int
    outcome: str
    reason: str
    timings: dict[str, float]
    candidates: list[ActionChain] = field(default_factory=list)
    chosen: int | None = None
    sim_seconds: float = 0.0
    figures: dict[str, float] = field(default_factory=dict)
    failures: dict[str, int] = field(default_factory=dict)
    holds: list[Any] = field(default_factory=list)  # HoldCheck per check while executing
    tracking: list[Tracking] = field(default_factory=list)  # the closed loop's second looks
    searches: list[SearchRecord] = field(default_factory=list)  # contact moves that stopped short
    regrasps: int = 0  # new tries after the fingers closed on nothing
    cloud: Any = None  # the observed PointCloud (policy source)

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    def timing_line(self) -> str:
        parts = [f"{k} {self.timings.get(k, 0.0):.2f} s" for k in TIMING_KEYS]
        return " | ".join(parts) + f"  (simulated {self.sim_seconds:.1f} s)"

    def to_dict(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "seed": self.seed,
            "outcome": self.outcome,
            "success": self.success,
            "reason": self.reason,
            "timings": self.timings,
            "candidates": len(self.candidates),
            "chosen": self.chosen,
            "sim_seconds": self.sim_seconds,
            "figures": self.figures,
            "failures": self.failures,
            "holds": [{"stage": h.stage, "when": h.when, "held": h.held} for h in self.holds],
            "tracking": [tr.to_dict() for tr in self.tracking],
            "searches": [sr.to_dict() for sr in self.searches],
            "regrasps": self.regrasps,
        }


def run_episode(
    task: str,
    seed: int,
    config: EpisodeConfig | None = None,
    policy: Any = None,
    render: str | Path | None = None,
    sentence: str | None = None,
) -> EpisodeResult:
    """Run one episode of ``task`` on scene ``seed`` (see the module docstring); ``policy`` is a
    loaded policy (default: the shipped model), ``render`` a ``.gif`` or ``.mp4`` to write and
    ``sentence`` the task sentence the planner reads (default: the scene's own)."""
    from comok.execution.arm_executor import ArmExecutor
    from comok.planning.arm import ArmScene
    from comok.planning.ik import IKSolver
    from comok.worlds.recording import Recorder
    from comok.worlds.tasks import sample_scene, task_module

    cfg = config or EpisodeConfig()
    timings = dict.fromkeys(TIMING_KEYS, 0.0)
    start = time.perf_counter()
    scene = sample_scene(task, seed, cfg.split, arm=True)
    robot = scene.world.robot
    assert robot is not None and scene.gripper is not None
    if cfg.source == "policy":
        if policy is None:
            from comok.policy.checkpoint import load_default_policy

            policy = load_default_policy()
        try:
            chains, cloud, env, labelled = _policy_candidates(
                scene, sentence or scene.task_text, cfg, policy, timings, start
            )
        except ComokError as err:
            return EpisodeResult(task, seed, "perception_failed", str(err), timings)
    else:
        chains, cloud, env, labelled = _expert_candidates(task, seed, cfg.split), None, [], None
        timings["sampling"] = time.perf_counter() - start
    result = EpisodeResult(task, seed, "no_path", "", timings, chains, cloud=cloud)
    arm = ArmScene(scene.world, robot, scene.gripper)
    ik = IKSolver(robot, arm.T_w_base)
    selection, observed = _select(arm, ik, chains, cloud, env, labelled, arm.current_joints(), cfg, result)
    if selection.plan is None:
        return result
    result.chosen = selection.index

    t = time.perf_counter()
    counted = sum(timings.values())  # the closed loop and a new grasp add to them while executing
    executor = ArmExecutor(arm, ik, cfg.motion, on_grip=scene.info.get("on_grip"), search=cfg.search)
    recorder = Recorder(scene.world) if render is not None else None
    with recorder if recorder is not None else contextlib.nullcontext():
        try:
            plan, first = selection.plan, 0
            held = {s.manipulated for s in plan.chain.stages if not s.is_gripper and not s.deformable}
            looked = {name: scene.world.pose(name) for name in held}  # simulation-only truth figures
            if cfg.source == "policy" and cfg.regrasps > 0:
                plan, first, observed = _grasp_until_held(
                    scene, executor, plan, observed, cfg, policy, sentence, result, looked
                )
            if cfg.closed_loop and observed is not None:
                result.tracking = execute_closed_loop(scene, executor, plan, observed, cfg, timings, first, looked)
            else:
                executor.execute(plan, first=first)
            check = task_module(task).check_success(scene, executor)
            result.outcome = "success" if check.success else "task_failed"
            result.reason, result.figures = check.reason, dict(check.figures)
            lost = executor.lost
            if lost is not None and not check.success:
                result.outcome, result.reason = "grasp_slip", f"{lost.describe()}; {check.reason}"
        except MotionError as err:  # a move inside the success check (lift and shake) was not possible
            result.outcome, result.reason = "task_failed", f"success check could not move the hand: {err}"
    loop = sum(timings.values()) - counted
    timings["execution"] = time.perf_counter() - t - loop
    result.sim_seconds = executor.sim_seconds
    result.holds = list(executor.holds)
    result.searches = list(executor.searches)
    if recorder is not None and render is not None:
        recorder.save(render)
    return result


def _select(
    arm: Any,
    ik: Any,
    chains: list[ActionChain],
    cloud: Any,
    env: list[str | None],
    labelled: Any,
    q_start: Any,
    cfg: EpisodeConfig,
    result: EpisodeResult,
) -> tuple[Any, Any]:
    """Refine ``chains`` on the cloud, order them by the cloud checks and select a plan from
    ``q_start``; the planning time (IK apart) is added to ``result.timings``, the ordered
    candidates and failures are recorded, and without a feasible plan ``result`` gets the failure.
    Returns the selection and the cloud without the robot's points (None for expert chains)."""
    from comok.planning.chain_motion import select_plan
    from comok.planning.ordering import order_candidates
    from comok.planning.refine import refine_candidates

    t = time.perf_counter()
    ik_before = ik.seconds
    observed = cloud.without_robot() if cloud is not None else None
    tiers = None
    if observed is not None:
        if cfg.refine is not None:
            chains = refine_candidates(chains, observed, env, cfg.refine, labelled)
        ordered = order_candidates(chains, observed, env, cfg.grasp_check, cfg.place_check, cfg.env_check, labelled)
        chains, tiers = ordered.chains, ordered.tiers
    result.candidates = chains
    selection = select_plan(arm, ik, chains, q_start, cfg.motion, cfg.max_tries, cfg.enough, tiers)
    result.timings["ik"] += ik.seconds - ik_before
    result.timings["planning"] += time.perf_counter() - t - (ik.seconds - ik_before)
    result.failures = dict(Counter(failure.kind for _, failure in selection.failures))
    if selection.plan is None:
        result.outcome = selection.dominant_failure or "no_path"
        first = selection.failures[0][1] if selection.failures else None
        result.reason = f"no feasible candidate among {selection.tried}" + (f"; first: {first}" if first else "")
    return selection, observed


def _grasp_until_held(
    scene: Any, executor: Any, plan: Any, observed: Any, cfg: EpisodeConfig, policy: Any, sentence: str | None,
    result: EpisodeResult, looked: dict[str, Any] | None = None,
) -> tuple[Any, int, Any]:  # fmt: skip
    """Execute ``plan`` up to the lift after its first grasp of a rigid object; while the fingers
    then closed on nothing (:func:`hand_empty`), move the arm back to where it first looked, look
    again, and sample and plan the whole task anew from there, at most ``cfg.regrasps`` times.
    Returns the plan in force, the index of its next segment (past its end when the hand is empty
    and no new plan was found: nothing of it is left to do) and its observed cloud;
    ``result.regrasps`` counts the new tries. ``looked``: true object poses by name (simulation
    only), updated to those at the new look."""
    lift = _first_lift(plan)
    while lift is not None:
        executor.execute(plan, stop=lift + 1)
        if not hand_empty(executor) or result.regrasps >= cfg.regrasps:
            return plan, lift + 1, observed
        result.regrasps += 1
        again = _look_again(scene, executor, plan, cfg, policy, sentence, result, looked)
        if again is None:
            return plan, len(plan.segments), observed
        executor.holds.clear()  # the hold checks are those of the plan in force
        (plan, result.chosen), observed = again
        lift = _first_lift(plan)
    return plan, 0, observed


def _look_again(
    scene: Any, executor: Any, plan: Any, cfg: EpisodeConfig, policy: Any, sentence: str | None,
    result: EpisodeResult, looked: dict[str, Any] | None,
) -> tuple[tuple[Any, int | None], Any] | None:  # fmt: skip
    """The arm back where ``plan`` started (out of the cameras' way), a new observation, the
    policy's candidates and a plan from there: ``((plan, index), observed)``, or None when any
    step fails (``result`` keeps the first selection's candidates and failures then)."""
    from comok.planning.motion import plan_free

    start = time.perf_counter()
    try:
        executor.arm.refresh()
        home = plan_free(executor.arm, executor.q_cmd, plan.q_start, None, cfg.motion, what="back to look again")
    except MotionError:
        return None
    result.timings["planning"] += time.perf_counter() - start
    executor.follow(home, cfg.motion.velocity)
    if looked is not None:
        looked.update({name: scene.world.pose(name) for name in looked})
    start = time.perf_counter()
    try:
        chains, cloud, env, labelled = _policy_candidates(
            scene, sentence or scene.task_text, cfg, policy, result.timings, start
        )
    except ComokError:
        return None
    first = result.candidates, result.failures
    selection, seen = _select(executor.arm, executor.ik, chains, cloud, env, labelled, executor.q_cmd, cfg, result)
    if selection.plan is None:
        result.candidates, result.failures = first
        return None
    return (selection.plan, selection.index), seen


def _first_lift(plan: Any) -> int | None:
    """Index of the lift that follows ``plan``'s first grasp when a rigid held stage comes next."""
    stages = plan.chain.stages
    for i, segment in enumerate(plan.segments[:-1]):
        if segment.kind == "close":
            nxt = segment.stage + 1
            if nxt < len(stages) and not stages[nxt].is_gripper and not stages[nxt].deformable:
                return i + 1
            return None
    return None


def hand_empty(executor: Any) -> bool:
    """Whether the closed fingers hold nothing: their opening [m] is under :data:`EMPTY_OPENING`
    (the arm's own finger joints, no contact sensing)."""
    from comok.worlds.gripper import gripper_opening

    return gripper_opening(executor.world.model, executor.world.data, executor.handles) < EMPTY_OPENING


def execute_closed_loop(
    scene: Any,
    executor: Any,
    plan: Any,
    observed: Any,
    cfg: EpisodeConfig,
    timings: dict[str, float],
    first: int = 0,
    looked: dict[str, Any] | None = None,
) -> list[Tracking]:
    """Execute ``plan``, stopping at the lead-in of its first rigid held-object stage to look
    again and re-plan the rest from there (:mod:`comok.execution.closed_loop`); falls back to the
    plan's own moves when the object is not seen well enough or the re-targeted rest cannot be
    planned. ``observed``: the first cloud without the robot's points. The second look's time is
    added to ``timings["perception"]``, the re-planning's to ``timings["planning"]``. ``first``:
    the plan's segments before it have run; ``looked``: the held objects' true poses when
    ``observed`` was taken (simulation only, for the truth figures; default: now)."""
    from comok.execution.closed_loop import retarget, track_held, truth_errors
    from comok.geometry.numpy_api import inverse
    from comok.planning.arm import Attachment
    from comok.planning.chain_motion import plan_chain
    from comok.worlds.world import default_cameras

    segments = plan.segments
    k = next(
        (
            i
            for i in range(1, len(segments))
            if segments[i].kind == "straight"
            and segments[i - 1].kind == "free"
            and segments[i].stage == segments[i - 1].stage
            and segments[i].stage in plan.held
            and not plan.held[segments[i].stage].deformable
        ),
        None,
    )
    if k is None or k < first:
        executor.execute(plan, first=first)
        return []
    stage = segments[k].stage
    held = plan.held[stage]
    T_w_obj_start = (looked or {}).get(held.name, scene.world.pose(held.name))  # simulation-only truth
    executor.execute(plan, first=first, stop=k)
    t = time.perf_counter()
    now = scene.world.observe(default_cameras()).without_robot()
    T_close = executor.closed_at[max(i for i in executor.closed_at if i < stage)]
    T_now = executor.tcp_now()
    tracking = track_held(observed, now, held.name, T_close, T_now, cfg.tracking)
    C_true = scene.world.pose(held.name) @ inverse(T_w_obj_start)
    tracking = truth_errors(tracking, observed, C_true, T_close, T_now)
    seen = time.perf_counter()
    timings["perception"] += seen - t
    if not tracking.trusted or tracking.motion is None:
        executor.execute(plan, first=k)
        return [tracking]
    opening = next((s.opening for s in segments[k:] if s.kind == "release"), None)
    attached = Attachment(held.name, inverse(T_now) @ tracking.motion @ T_close @ held.T_tcp_obj)
    try:
        rest = plan_chain(
            executor.arm, executor.ik, retarget(plan.chain, stage, tracking.motion, T_now), executor.q_cmd,
            cfg.motion, held=attached, release_opening=opening,
        )  # fmt: skip
    except MotionError as err:
        tracking = dataclasses.replace(tracking, reason=f"re-targeted stage not planned ({err}); kept the plan")
        executor.execute(plan, first=k)
        return [tracking]
    finally:
        timings["planning"] += time.perf_counter() - seen
    rest.first_stage = plan.first_stage + stage
    executor.execute(rest)
    return [tracking]


def _policy_candidates(
    scene: Any, sentence: str, cfg: EpisodeConfig, policy: Any, timings: dict[str, float], start: float
) -> tuple[list[ActionChain], Any, list[str | None], Any]:
    """The candidates of ``policy`` (a loaded policy), the observed cloud, the plan's o_env per
    stage and, with grounded regions, the cloud labelled with them for the checks (None otherwise)."""
    from comok.planning.task_planner import SentencePlanner
    from comok.policy.grounding_train import default_grounder
    from comok.policy.predict import predict_cloud
    from comok.policy.sampler import SamplerConfig
    from comok.worlds.world import default_cameras

    cloud = scene.world.observe(default_cameras())
    grounder = None
    if cfg.regions == "grounding":
        grounder = default_grounder()
        if grounder is None:
            raise InvalidInputError("regions", "no grounding model is installed", "use regions='labels'")
        cloud = unlabelled(cloud)
    plan = SentencePlanner(texts=policy.texts).plan(sentence, objects=cloud.names)
    t = time.perf_counter()
    timings["perception"] += t - start
    sampler = SamplerConfig(num_candidates=cfg.candidates, steps=cfg.steps, eta=cfg.eta, ranking=cfg.ranking)
    regions: list[Any] = []
    chains = predict_cloud(policy, cloud, plan, sampler, scene.seed, grounder, regions)
    timings["sampling"] += time.perf_counter() - t
    return chains, cloud, [stage.env for stage in plan.stages], regions[0] if regions else None


def _expert_candidates(task: str, seed: int, split: str) -> list[ActionChain]:
    from comok.worlds.tasks import ground_truth, sample_scene

    chains = ground_truth(sample_scene(task, seed, split))
    order = np.random.default_rng([seed, 99]).permutation(len(chains))
    return [chains[i] for i in order]


def without_robot(cloud: Any) -> Any:
    """The cloud without the robot's own points (:meth:`comok.sensors.PointCloud.without_robot`)."""
    return cloud.without_robot()


def unlabelled(cloud: Any) -> Any:
    """The cloud as a plain depth sensor gives it: the robot's own points removed, then no
    instance labels at all."""
    from comok.sensors import UNLABELLED, PointCloud

    kept = without_robot(cloud)
    return PointCloud(kept.points, np.full(len(kept), UNLABELLED, np.int32), (), kept.rgb)

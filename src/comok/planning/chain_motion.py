"""A CoMOK chain -> the arm's whole motion: end-effector targets, IK, paths and gripper actions;
and the paper's selection among candidate chains (feasible first, then the shortest joint path).

Per stage, in the order the floating-gripper expert uses (:class:`comok.worlds.floating.FloatingExecutor`):
a gripper stage opens the fingers as wide as the grasp allows (a grasp where every opening touches
the scene is in collision: the fingers would arrive closed), a collision-free free move goes to
the stage's lead-in pose (:func:`comok.worlds.floating.lead_in`, 6 cm before the first frame),
straight moves go through every frame, then the fingers close and the object is lifted
:data:`LIFT` [m]. A held-object stage does the same with the object attached (its pose relative to
the TCP as planned by the grasp), and after the last stage of a hold the fingers open and the hand
backs off :data:`RETREAT` [m] along its approach axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.errors import InCollisionError, InvalidInputError, MotionError
from comok.geometry.numpy_api import inverse
from comok.planning.arm import ArmScene, Attachment
from comok.planning.ik import IKSolver
from comok.planning.motion import MotionConfig, path_length, plan_cartesian, plan_free
from comok.worlds.floating import lead_in
from comok.worlds.gripper import widest_clear_opening

Pose = NDArray[np.float64]
Joints = NDArray[np.float64]
LIFT = 0.05  # [m] straight up after a grasp
RETREAT = 0.10  # [m] back along the approach axis after a release


@dataclass(frozen=True)
class Segment:
    """One step of a plan: a joint path to follow (``kind`` ``"free"`` or ``"straight"``) or a
    gripper action (``"close"``; ``"open"`` to ``opening`` [m] before a grasp; ``"release"``: hold
    still, then open to ``opening``)."""

    kind: str
    stage: int
    path: Joints | None = None
    opening: float | None = None

    @property
    def length(self) -> float:
        return 0.0 if self.path is None else path_length(self.path)


@dataclass
class ChainPlan:
    """The arm's motion for one chain: ``segments`` in order, from ``q_start``; ``held``: the
    attachment in force during each held-object stage (by stage index), as planned;
    ``first_stage``: the index of the chain's first stage in the task's whole chain (a re-planned
    rest of a chain starts later)."""

    chain: ActionChain
    q_start: Joints
    segments: list[Segment] = field(default_factory=list)
    held: dict[int, Attachment] = field(default_factory=dict)
    first_stage: int = 0

    @property
    def joint_length(self) -> float:
        """Joint-space path length [rad] of all moves: the selection criterion."""
        return sum(s.length for s in self.segments)


def plan_chain(
    scene: ArmScene,
    ik: IKSolver,
    chain: ActionChain,
    q_start: Joints,
    config: MotionConfig | None = None,
    held: Attachment | None = None,
    release_opening: float | None = None,
) -> ChainPlan:
    """The whole motion for ``chain`` from ``q_start`` (see the module docstring). A chain that
    starts with its object in hand (``chain.T_w_ee_grasp``) takes that object's attachment as
    ``held`` and the fingers' opening [m] at its release as ``release_opening`` (default: fully
    open).

    Raises:
        MotionError: ``UnreachableError`` / ``InCollisionError`` / ``NoPathError``, naming the stage.
    """
    cfg = config or MotionConfig()
    scene.refresh()
    plan = ChainPlan(chain, np.asarray(q_start, np.float64).copy())
    q = plan.q_start
    tcp_targets = chain.ee_targets()  # T_w_tcp per frame (identity flange offset: the TCP itself)
    attached = held
    release_opening = scene.gripper.open_ctrl if release_opening is None else release_opening
    stages = chain.stages
    for i, (stage, T_w_tcp) in enumerate(zip(stages, tcp_targets, strict=True)):
        name = f"stage {i + 1} ({stage.manipulated})"
        if attached is not None and not stage.is_gripper:
            plan.held[i] = attached

        def collision_free(qq: Joints, att: Attachment | None = attached) -> bool:
            return scene.valid(qq, att)

        q_leads = ik.solutions(lead_in(T_w_tcp), q, accept=collision_free, what=f"{name} lead-in")
        if stage.is_gripper:
            q_grasp = ik.solve(T_w_tcp[-1], q_leads[0], what=f"{name} grasp")
            release_opening = _preshape(scene, q_grasp)
            if release_opening <= 0.0:  # the fingers would arrive closed and close on nothing
                raise InCollisionError(f"{name} grasp", "the fingers touch the scene at every opening")
            plan.segments.append(Segment("open", i, opening=release_opening))
        free, straight = _reach(scene, ik, q, q_leads, T_w_tcp, attached, cfg, name)
        plan.segments += [Segment("free", i, free), Segment("straight", i, straight)]
        q = straight[-1]
        last_of_hold = i + 1 == len(stages) or stages[i + 1].is_gripper
        if stage.is_gripper:
            plan.segments.append(Segment("close", i))
            attached = _attachment(scene, chain, i, q)
            T_lift = scene.tcp_pose(q)
            T_lift[2, 3] += LIFT
            lift = plan_cartesian(scene, ik, q, T_lift, attached, cfg, what=f"{name} lift")
            plan.segments.append(Segment("straight", i, lift))
            q = lift[-1]
        elif last_of_hold:
            if attached is not None:
                scene.set_joints(q, attached)  # leave the object where it is released
            attached = None
            plan.segments.append(Segment("release", i, opening=release_opening))
            T_back = scene.tcp_pose(q) @ _along_z(-RETREAT)
            back = plan_cartesian(scene, ik, q, T_back, None, cfg, what=f"{name} retreat")
            plan.segments.append(Segment("straight", i, back))
            q = back[-1]
    return plan


def _reach(
    scene: ArmScene,
    ik: IKSolver,
    q: Joints,
    q_leads: list[Joints],
    T_w_tcp: Pose,
    attached: Attachment | None,
    cfg: MotionConfig,
    name: str,
) -> tuple[Joints, Joints]:
    """The free move to a stage's lead-in and the straight moves through its frames, trying each
    arm configuration at the lead-in until one gets through; raises the last failure otherwise."""
    error: MotionError | None = None
    for q_lead in q_leads:
        try:
            straight = plan_cartesian(scene, ik, q_lead, T_w_tcp, attached, cfg, what=f"{name} approach")
            free = plan_free(scene, q, q_lead, attached, cfg, what=f"{name} free move")
            return free, straight
        except MotionError as err:
            error = err
    assert error is not None
    raise error


def _attachment(scene: ArmScene, chain: ActionChain, stage: int, q_grasp: Joints) -> Attachment | None:
    """What the hand holds after the grasp of ``stage``: the next stage's object, at its current
    pose relative to the planned grasp TCP (None when the chain ends with the grasp)."""
    if stage + 1 >= len(chain.stages) or chain.stages[stage + 1].is_gripper:
        return None
    held = chain.stages[stage + 1]
    T_w_tcp = scene.tcp_pose(q_grasp)
    if held.deformable:
        return Attachment(held.manipulated, np.eye(4), deformable=True)
    T_w_obj = scene.world.pose(held.manipulated)
    return Attachment(held.manipulated, inverse(T_w_tcp) @ T_w_obj)


def _preshape(scene: ArmScene, q_grasp: Joints) -> float:
    """Pre-grasp opening [m] at the grasp configuration: as wide as the fingers go without touching."""

    def place(opening: float) -> None:
        scene.set_joints(q_grasp, opening=opening)

    return widest_clear_opening(scene.scratch.model, scene.scratch.data, scene.gripper, place)


def _along_z(dz: float) -> Pose:
    T = np.eye(4)
    T[2, 3] = dz
    return T


@dataclass
class Selection:
    """The outcome of :func:`select_plan`: the chosen plan (None if no candidate was feasible), its
    candidate index, and each tried candidate's failure (``(index, MotionError)``)."""

    plan: ChainPlan | None
    index: int | None
    failures: list[tuple[int, MotionError]] = field(default_factory=list)
    feasible: int = 0
    tried: int = 0

    @property
    def dominant_failure(self) -> str | None:
        kinds = [e.kind for _, e in self.failures]
        return max(set(kinds), key=kinds.count) if kinds else None


def select_plan(
    scene: ArmScene,
    ik: IKSolver,
    candidates: Sequence[ActionChain],
    q_start: Joints,
    config: MotionConfig | None = None,
    max_tries: int = 8,
    enough: int = 3,
    tiers: Sequence[tuple[int, ...]] | None = None,
) -> Selection:
    """Plan the candidates in ranked order (at most ``max_tries``, stopping once ``enough`` are
    feasible) and keep the feasible plan with the shortest joint path (the paper's rule). With
    ``tiers`` (one per candidate, tuples, lower is better: the point-cloud checks' verdicts,
    :class:`comok.planning.ordering.Ordered`), the shortest path inside the best feasible tier."""
    if tiers is not None and len(tiers) != len(candidates):
        raise InvalidInputError(
            "tiers", f"{len(tiers)} tiers for {len(candidates)} candidates", "give one per candidate"
        )
    out = Selection(None, None)
    best: tuple[tuple[int, ...], float, int, ChainPlan] | None = None
    for index, chain in enumerate(candidates[:max_tries]):
        out.tried += 1
        try:
            plan = plan_chain(scene, ik, chain, q_start, config)
        except MotionError as err:
            out.failures.append((index, err))
            continue
        out.feasible += 1
        key = (tuple(tiers[index]) if tiers is not None else (), plan.joint_length, index, plan)
        if best is None or key[:2] < best[:2]:
            best = key
        if out.feasible >= enough:
            break
    if best is not None:
        out.plan, out.index = best[3], best[2]
    return out

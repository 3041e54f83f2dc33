"""The position-controlled arm follows a :class:`~comok.planning.chain_motion.ChainPlan` in MuJoCo.

Each joint path is time-parameterised (:func:`~comok.planning.motion.time_parameterize`: free moves
at ``velocity``, straight moves at ``cartesian_velocity``) and streamed as joint position targets,
one per physics step; after each path the arm is given up to :data:`SETTLE_MAX` [s] to come to rest
on the last target. Gripper segments close or open the fingers (with the scene's ``on_grip``
callback, e.g. the rope grasp).

While a rigid object is held, the executor checks twice that it is still in the hand (touching
the gripper's geoms): right after the lift that follows the grasp, and just before the release.
The checks (:class:`HoldCheck`, in ``holds``) tell a grasp that slipped from a task that failed
with the object delivered. A rope is held by the scene's ``on_grip`` attachment, not by contact,
and is not checked.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from comok.execution.search import SearchConfig, SearchRecord, search_contact
from comok.geometry.numpy_api import inverse
from comok.planning.arm import ArmScene
from comok.planning.chain_motion import ChainPlan, Segment
from comok.planning.ik import IKSolver
from comok.planning.motion import MotionConfig, plan_cartesian, time_parameterize
from comok.worlds.floating import RELEASE_HOLD, actuate_gripper
from comok.worlds.gripper import GripperHandles
from comok.worlds.mj import require_mujoco
from comok.worlds.robot import RobotSpec
from comok.worlds.world import World

Pose = NDArray[np.float64]
SETTLE_MAX = 2.0  # [s]
"""How long the arm may take to come to rest on a path's last target before the next segment. A
long free move can end with the shoulder well behind: its torque limit over its damping caps it
near 1 rad/s, under the free moves' 1.2 rad/s (:class:`~comok.planning.motion.MotionConfig`); a
held rope's free move once ended 0.2 rad short after 0.5 s, and the straight moves then started
from there."""
SETTLE_TOL = 2e-3  # [rad]


@dataclass(frozen=True)
class HoldCheck:
    """Whether the object of ``stage`` (0-based) touched the hand ``when`` (``"after lift"`` or
    ``"before release"``)."""

    stage: int
    name: str
    when: str
    held: bool

    def describe(self) -> str:
        return f"the {self.name} was not in the hand {self.when} (stage {self.stage + 1})"


@dataclass
class ArmExecutor:
    """Runs plans with the arm of ``arm.world``; ``sim_seconds`` accumulates simulated time.

    Also drives the hand like the floating gripper does (:class:`~comok.worlds.floating.HandDriver`:
    ``T_w_base_cmd``, ``move_base``), so success checks that move the hand (lift and shake) run
    with the arm too; those moves are straight TCP moves planned with ``ik``.
    """

    arm: ArmScene
    ik: IKSolver
    config: MotionConfig = field(default_factory=MotionConfig)
    on_grip: Callable[[bool], None] | None = None
    sim_seconds: float = 0.0
    holds: list[HoldCheck] = field(default_factory=list)
    closed_at: dict[int, Pose] = field(default_factory=dict)
    """The measured TCP pose when the fingers closed, by stage."""
    search: SearchConfig | None = None
    """Search when a held stage's last move stops short (:mod:`comok.execution.search`); None: off."""
    searches: list[SearchRecord] = field(default_factory=list)

    def __post_init__(self) -> None:
        mujoco = require_mujoco()
        self.world: World = self.arm.world
        self.robot: RobotSpec = self.arm.robot
        self.handles: GripperHandles = self.arm.gripper
        m = self.world.model
        self._act = self.robot.actuator_ids(m)
        self._qadr = self.robot.qpos_indices(m)
        self._grip = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, self.robot.gripper_actuator))
        self.dt = float(m.opt.timestep)
        self.q_cmd = self.world.data.qpos[self._qadr].astype(np.float64)

    @property
    def T_w_base_cmd(self) -> Pose:
        """The gripper base pose at the commanded joint values."""
        T: Pose = self.arm.tcp_pose(self.q_cmd) @ inverse(np.asarray(self.handles.T_base_tcp))
        return T

    def move_base(self, T_w_base: Pose, speed_scale: float = 1.0) -> None:
        """Straight move of the gripper base to ``T_w_base`` (raises a MotionError if the arm cannot
        reach along it). Not collision-checked: success checks (lift and shake) use it, and whatever
        the hand or what it holds meets is then the physics' business, as with the floating gripper."""
        T_w_tcp = T_w_base @ np.asarray(self.handles.T_base_tcp)
        path = plan_cartesian(
            self.arm, self.ik, self.q_cmd, T_w_tcp, None, self.config, what="hand move", check_collisions=False
        )
        self.follow(path, self.config.cartesian_velocity * speed_scale)

    def _step(self, n: int = 1) -> None:
        self.world.step(n)
        self.sim_seconds += n * self.dt

    def follow(self, path: np.ndarray, velocity: float) -> None:
        """Stream the time-parameterised ``path`` ``(M, dof)`` as position targets, then settle."""
        d = self.world.data
        for q in time_parameterize(path, velocity, self.config.acceleration, self.dt):
            d.ctrl[self._act] = q
            self._step()
        target = np.asarray(path[-1])
        self.q_cmd = target.copy()
        for _ in range(int(SETTLE_MAX / self.dt)):
            if float(np.max(np.abs(d.qpos[self._qadr] - target))) < SETTLE_TOL:
                break
            self._step()

    def grip(self, close: bool, opening: float | None = None, settle: float = 0.4, hold: float = 0.0) -> None:
        before = self.world.data.time
        actuate_gripper(self.world, self._grip, self.handles, close, settle, opening, self.on_grip, hold)
        self.sim_seconds += float(self.world.data.time - before)

    def tcp_now(self) -> Pose:
        """The TCP pose at the arm's measured joint values (not the commanded ones)."""
        return self.arm.tcp_pose(self.world.data.qpos[self._qadr].astype(np.float64))

    def run_segment(self, segment: Segment) -> None:
        if segment.kind == "close":
            self.closed_at[segment.stage] = self.tcp_now()  # stage index within the plan's chain
            self.grip(close=True)
        elif segment.kind in ("open", "release"):
            self.grip(close=False, opening=segment.opening, hold=RELEASE_HOLD if segment.kind == "release" else 0.0)
        elif segment.path is not None:
            cfg = self.config
            self.follow(segment.path, cfg.velocity if segment.kind == "free" else cfg.cartesian_velocity)

    def execute(self, plan: ChainPlan, first: int = 0, stop: int | None = None) -> float:
        """Run the segments ``first .. stop - 1`` of ``plan`` (default: all); returns the wall time [s]."""
        start = time.perf_counter()
        previous = plan.segments[first - 1] if first > 0 else None
        segments = plan.segments
        for index in range(first, len(segments) if stop is None else stop):
            segment = segments[index]
            if segment.kind == "release":
                self._check_hold(plan, segment.stage, "before release")
            self.run_segment(segment)
            if self.search is not None and index + 1 < len(segments) and segments[index + 1].kind == "release":
                record = search_contact(self, plan, index, self.search)
                if record is not None:
                    self.searches.append(record)
            if previous is not None and previous.kind == "close":  # the lift after a grasp
                self._check_hold(plan, segment.stage + 1, "after lift")
            previous = segment
        return time.perf_counter() - start

    @property
    def lost(self) -> HoldCheck | None:
        """The first hold check that found the hand empty, if any."""
        return next((h for h in self.holds if not h.held), None)

    def _check_hold(self, plan: ChainPlan, stage: int, when: str) -> None:
        stages = plan.chain.stages
        if stage >= len(stages) or stages[stage].is_gripper or stages[stage].deformable:
            return
        name = stages[stage].manipulated
        held = bool(self.world.contacts(name, self.handles.base_body))
        self.holds.append(HoldCheck(stage + plan.first_stage, name, when, held))

"""Joint paths of the arm: collision-free free-space paths (OMPL RRTConnect), straight Cartesian
segments (IK along an interpolated TCP path) and their time parameterisation (toppra).

Free space: the straight joint-space segment is tried first (most moves between nearby stages are
free); otherwise RRTConnect plans within ``plan_time`` [s] in the box of the joint limits, with
:meth:`ArmScene.valid` as the state checker at ``check_step`` [rad], and the result is shortcut.
Cartesian: the TCP follows straight lines in translation and the geodesic in rotation through the
given poses, in steps of at most ``cartesian_step`` [m] / ``cartesian_angle_step`` [rad], each
solved by IK warm-started from the previous step; a jump of more than ``max_joint_step`` [rad]
between steps is a configuration flip and fails the segment.
Timing: a path of joint waypoints is turned into samples every ``dt`` [s] that respect per-joint
velocity and acceleration limits (toppra's time-optimal parameterisation of a spline through the
waypoints, densified first so the spline stays on the checked polyline).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from comok.errors import InCollisionError, InvalidInputError, NoPathError, UnreachableError
from comok.planning.arm import ArmScene, Attachment
from comok.planning.ik import IKSolver
from comok.worlds.floating import pose_path_matrices

Pose = NDArray[np.float64]
Joints = NDArray[np.float64]
_OMPL_SEEDED: list[int] = []


@dataclass(frozen=True)
class MotionConfig:
    """Settings of motion generation (see the module docstring for each step).

    Attributes:
        plan_time: RRTConnect budget per free-space plan [s].
        check_step: Joint-space resolution of edge collision checks [rad].
        cartesian_step: Largest TCP translation between IK steps of a straight move [m].
        cartesian_angle_step: Largest TCP rotation between IK steps [rad].
        max_joint_step: Largest joint change between Cartesian IK steps [rad].
        velocity: Joint speed limit [rad/s] of free moves.
        acceleration: Joint acceleration limit [rad/s^2].
        cartesian_velocity: Joint speed limit [rad/s] of straight moves (slower: contact moves).
        seed: Seed of the planner's random number generator (set once per process).
    """

    plan_time: float = 1.0
    check_step: float = 0.02
    cartesian_step: float = 0.005
    cartesian_angle_step: float = 0.05
    max_joint_step: float = 0.3
    velocity: float = 1.2
    acceleration: float = 3.0
    cartesian_velocity: float = 0.35
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("plan_time", "check_step", "cartesian_step", "cartesian_angle_step", "max_joint_step",
                     "velocity", "acceleration", "cartesian_velocity"):  # fmt: skip
            value = getattr(self, name)
            if not isinstance(value, int | float) or not np.isfinite(value) or value <= 0:
                raise InvalidInputError(f"motion.{name}", f"must be a positive number, got {value!r}")


def path_length(path: Joints) -> float:
    """Joint-space length [rad] of a path ``(M, dof)``: the sum of the steps' Euclidean norms."""
    return float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1 else 0.0


def densify(path: Joints, step: float) -> Joints:
    """The same polyline with waypoints at most ``step`` [rad] apart (Euclidean)."""
    out = [path[0]]
    for a, b in itertools.pairwise(path):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return np.asarray(out)


def segment_valid(scene: ArmScene, a: Joints, b: Joints, attached: Attachment | None, step: float) -> bool:
    """Is every configuration on the straight joint segment ``a -> b`` (at ``step`` [rad]) valid?"""
    return all(scene.valid(q, attached) for q in densify(np.stack([a, b]), step)[1:])


def plan_free(
    scene: ArmScene,
    q_start: Joints,
    q_goal: Joints,
    attached: Attachment | None = None,
    config: MotionConfig | None = None,
    what: str = "free move",
) -> Joints:
    """A collision-free joint path ``(M, dof)`` from ``q_start`` to ``q_goal`` (both included).

    Raises:
        InCollisionError: The start or the goal collides.
        NoPathError: RRTConnect found no path within ``plan_time``.
    """
    cfg = config or MotionConfig()
    for label, q in (("start", q_start), ("goal", q_goal)):
        hits = scene.collisions(q, attached)
        if hits or not scene.within_limits(q):
            raise InCollisionError(f"{what} {label}", f"{hits[:3]}" if hits else "outside the joint limits")
    if segment_valid(scene, q_start, q_goal, attached, cfg.check_step):
        return np.stack([q_start, q_goal])
    path = _rrt_connect(scene, q_start, q_goal, attached, cfg)
    if path is None:
        raise NoPathError(what, f"RRTConnect found none in {cfg.plan_time:.1f} s")
    return shortcut(scene, path, attached, cfg)


def _rrt_connect(
    scene: ArmScene, q_start: Joints, q_goal: Joints, attached: Attachment | None, cfg: MotionConfig
) -> Joints | None:
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    if not _OMPL_SEEDED:
        ou.setLogLevel(ou.LOG_WARN)
        ou.RNG.setSeed(cfg.seed + 1)  # OMPL refuses seed 0
        _OMPL_SEEDED.append(cfg.seed)
    dof = scene.dof
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    for i in range(dof):
        bounds.setLow(i, float(scene.lower[i]))
        bounds.setHigh(i, float(scene.upper[i]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)
    q_buf = np.zeros(dof)

    def valid(state: object) -> bool:
        for i in range(dof):
            q_buf[i] = state[i]  # type: ignore[index]
        return scene.valid(q_buf, attached)

    setup.setStateValidityChecker(valid)
    start, goal = space.allocState(), space.allocState()
    for i in range(dof):
        start[i], goal[i] = float(q_start[i]), float(q_goal[i])
    setup.setStartAndGoalStates(start, goal)
    info = setup.getSpaceInformation()
    info.setStateValidityCheckingResolution(cfg.check_step / space.getMaximumExtent())
    setup.setPlanner(og.RRTConnect(info))
    solved = setup.solve(cfg.plan_time)
    if not solved or not setup.haveExactSolutionPath():
        return None
    found = setup.getSolutionPath()
    return np.array([[found.getState(k)[i] for i in range(dof)] for k in range(found.getStateCount())])


def shortcut(scene: ArmScene, path: Joints, attached: Attachment | None, cfg: MotionConfig, rounds: int = 60) -> Joints:
    """Shorter path: repeatedly replace the part between two random waypoints by a straight,
    collision-free segment (seeded by ``cfg.seed``); endpoints unchanged."""
    rng = np.random.default_rng(cfg.seed)
    pts = list(densify(path, 0.2))
    for _ in range(rounds):
        if len(pts) < 3:
            break
        i, j = sorted(rng.choice(len(pts), size=2, replace=False))
        if j - i < 2:
            continue
        if segment_valid(scene, pts[i], pts[j], attached, cfg.check_step):
            pts = pts[: i + 1] + pts[j:]
    return np.asarray(pts)


def plan_cartesian(
    scene: ArmScene,
    ik: IKSolver,
    q_start: Joints,
    poses: Sequence[Pose] | Pose,
    attached: Attachment | None = None,
    config: MotionConfig | None = None,
    what: str = "straight move",
    check_collisions: bool = True,
) -> Joints:
    """Joint path ``(M, dof)`` that moves the TCP in straight segments from where it is at
    ``q_start`` through each of ``poses`` (``T_w_tcp``); the hand may touch (``hand_free``), the arm
    may not (unless ``check_collisions`` is off: moves of a test protocol, where contact is physics).

    Raises:
        UnreachableError: A pose on the way has no IK solution near the previous one.
        InCollisionError: The arm collides on the way.
    """
    cfg = config or MotionConfig()
    q = np.asarray(q_start, np.float64)
    out = [q]
    T_prev = scene.tcp_pose(q)
    for k, T_goal in enumerate(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)):
        for T in pose_path_matrices(T_prev, T_goal, cfg.cartesian_step, cfg.cartesian_angle_step):
            q_next = ik.solve(T, q, what=f"{what} pose {k}", restarts=0)
            if float(np.max(np.abs(q_next - q))) > cfg.max_joint_step:
                raise UnreachableError(f"{what} pose {k}", "the arm would have to flip its configuration")
            hits = scene.collisions(q_next, attached, hand_free=True) if check_collisions else []
            if hits:
                raise InCollisionError(f"{what} pose {k}", f"{hits[:3]}")
            out.append(q_next)
            q = q_next
        T_prev = T_goal
    return np.asarray(out)


def time_parameterize(path: Joints, velocity: float, acceleration: float, dt: float) -> Joints:
    """Samples ``(N, dof)`` of a time-optimal trajectory along ``path`` every ``dt`` [s], within
    ``|qdot| <= velocity`` and ``|qddot| <= acceleration`` per joint; the last sample is the path's end."""
    import toppra
    import toppra.algorithm
    import toppra.constraint

    pts: Joints = densify(np.asarray(path, np.float64), 0.05)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
    pts = pts[keep]
    if len(pts) < 2:
        return pts[:1]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    spline = toppra.SplineInterpolator(s / s[-1], pts)
    dof = pts.shape[1]
    vel = toppra.constraint.JointVelocityConstraint(np.tile([-velocity, velocity], (dof, 1)))
    acc = toppra.constraint.JointAccelerationConstraint(np.tile([-acceleration, acceleration], (dof, 1)))
    solver = toppra.algorithm.TOPPRA([vel, acc], spline, parametrizer="ParametrizeConstAccel")
    traj = solver.compute_trajectory()
    if traj is None:  # numerically degenerate: fall back to a constant-speed profile
        duration = s[-1] / velocity
        ts = np.arange(dt, duration + dt, dt)
        fallback: Joints = np.asarray(spline(np.minimum(ts / duration, 1.0)), np.float64)
        return fallback
    ts = np.arange(dt, traj.duration + dt, dt)
    samples = np.asarray(traj(np.minimum(ts, traj.duration)))
    samples[-1] = pts[-1]
    return samples

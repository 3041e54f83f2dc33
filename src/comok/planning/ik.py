"""Inverse kinematics of the arm with joint limits (mink), with seeded restarts.

Each solve iterates mink's differential IK (a QP per step with a frame task on the TCP site, a light
posture task towards the seed and the joint-limit constraint) with a unit time step, so one step
is one damped Gauss-Newton update; reachable targets converge in a few steps. When a start
configuration does not converge, restarts follow: home, then uniform samples within the limits
(from a seeded generator, so the same call gives the same answer). The first converged solution,
in that order, that the ``accept`` test (e.g. collision-free) passes wins; 2 pi-periodic joints
are unwrapped towards the seed first.

IK runs on a robot-only model whose base frame is the world frame; targets given in the world are
moved into the base frame with ``T_w_base``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InCollisionError, InvalidInputError, UnreachableError
from comok.geometry.checks import require_pose
from comok.geometry.numpy_api import inverse
from comok.worlds.robot import RobotSpec, default_robot_model

Pose = NDArray[np.float64]
Joints = NDArray[np.float64]
STALL_ITERATIONS = 6  # iterations without a 10% drop in error before a start is given up


@dataclass(frozen=True)
class IKConfig:
    """Settings of :class:`IKSolver`.

    Attributes:
        max_iterations: Steps per start before giving up on it.
        position_tolerance: Converged when the TCP is this close [m] ...
        rotation_tolerance: ... and this close [rad] to the target.
        restarts: Start configurations tried after the seed (home first, then random).
        posture_cost: Weight of staying near the start (regularises redundant directions).
        damping: Levenberg-Marquardt damping of the QP.
        seed: Seed of the random restarts.
    """

    max_iterations: int = 60
    position_tolerance: float = 5e-4
    rotation_tolerance: float = 5e-3
    restarts: int = 12
    posture_cost: float = 1e-3
    damping: float = 1e-2
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("max_iterations", "restarts"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < (1 if name == "max_iterations" else 0):
                raise InvalidInputError(f"ik.{name}", f"must be a positive integer, got {value!r}")
        for name in ("position_tolerance", "rotation_tolerance", "posture_cost", "damping"):
            value = getattr(self, name)
            if not np.isfinite(value) or value <= 0:
                raise InvalidInputError(f"ik.{name}", f"must be a positive number, got {value!r}")


class IKSolver:
    """TCP inverse kinematics of ``robot`` (default: the default arm) standing at ``T_w_base``."""

    def __init__(
        self,
        robot: RobotSpec,
        T_w_base: Pose | None = None,
        config: IKConfig | None = None,
        model: Any = None,
    ) -> None:
        import mink

        self._mink = mink
        self.robot = robot
        self.config = config or IKConfig()
        self.T_base_w = inverse(np.eye(4) if T_w_base is None else require_pose(T_w_base, "T_w_base"))
        if model is None:
            model, _ = default_robot_model()
        robot.check(model)
        self.model = model
        self._conf = mink.Configuration(model)
        self._qadr = robot.qpos_indices(model)
        self._q = self._conf.q.copy()
        self.lower, self.upper = (model.jnt_range[[model.joint(j).id for j in robot.arm_joints]].T).copy()
        self._task = mink.FrameTask(robot.tcp_site, "site", position_cost=1.0, orientation_cost=1.0)
        self._posture = mink.PostureTask(model, cost=self.config.posture_cost)
        self._limits = [mink.ConfigurationLimit(model)]
        self._home = np.asarray(robot.home_qpos, np.float64)
        self.seconds = 0.0  # time spent solving, for the episode's timing line

    def fk(self, q: Joints) -> Pose:
        """``T_base_tcp`` at ``q``."""
        self._q[self._qadr] = q
        self._conf.update(self._q)
        T: Pose = self._conf.get_transform_frame_to_world(self.robot.tcp_site, "site").as_matrix()
        return T

    def _descend(self, T_base_tcp: Pose, q0: Joints) -> tuple[Joints, float, float]:
        cfg, mink = self.config, self._mink
        self._q[self._qadr] = q0
        self._conf.update(self._q)
        self._task.set_target(mink.SE3.from_matrix(T_base_tcp))
        self._posture.set_target(self._q)
        best, since = np.inf, 0
        for _ in range(cfg.max_iterations):
            v = mink.solve_ik(self._conf, [self._task, self._posture], 1.0, "daqp", cfg.damping, limits=self._limits)
            self._conf.integrate_inplace(v, 1.0)
            pos, rot = self._error(T_base_tcp)
            if pos < cfg.position_tolerance and rot < cfg.rotation_tolerance:
                break
            # a start that stops improving (stuck at a joint limit or a singularity) is given up
            # early: the restarts are cheaper than the iterations it would waste
            err = pos + 0.1 * rot
            best, since = (err, 0) if err < 0.9 * best else (best, since + 1)
            if since >= STALL_ITERATIONS:
                break
        q: Joints = self._conf.q[self._qadr].copy()
        return q, *self._error(T_base_tcp)

    def _error(self, T_base_tcp: Pose) -> tuple[float, float]:
        T = self._conf.get_transform_frame_to_world(self.robot.tcp_site, "site").as_matrix()
        pos = float(np.linalg.norm(T[:3, 3] - T_base_tcp[:3, 3]))
        # rotation angle from the chordal distance, ||R1 - R2||_F = 2 sqrt(2) sin(angle / 2):
        # well conditioned near zero (unlike arccos of the trace) and far cheaper than a log map
        chord = float(np.linalg.norm(T[:3, :3] - T_base_tcp[:3, :3]))
        rot = 2.0 * float(np.arcsin(min(chord / (2.0 * np.sqrt(2.0)), 1.0)))
        return pos, rot

    def _unwrap(self, q: Joints, toward: Joints) -> Joints:
        out = q.copy()
        for i in range(len(q)):
            for shift in (2 * np.pi, -2 * np.pi):
                cand = out[i] + shift
                if self.lower[i] <= cand <= self.upper[i] and abs(cand - toward[i]) < abs(out[i] - toward[i]):
                    out[i] = cand
        return out

    def solve(
        self,
        T_w_tcp: Pose,
        q_seed: Joints,
        accept: Callable[[Joints], bool] | None = None,
        what: str = "target",
        restarts: int | None = None,
    ) -> Joints:
        """Joint values [rad] that put the TCP at ``T_w_tcp`` (shape ``(4, 4)``), near ``q_seed``.

        Raises:
            UnreachableError: No start converged within the joint limits.
            InCollisionError: Some did, but ``accept`` refused every solution.
        """
        return self.solutions(T_w_tcp, q_seed, accept, what, restarts, limit=1)[0]

    def solutions(
        self,
        T_w_tcp: Pose,
        q_seed: Joints,
        accept: Callable[[Joints], bool] | None = None,
        what: str = "target",
        restarts: int | None = None,
        limit: int = 4,
        distinct: float = 0.2,
    ) -> list[Joints]:
        """Up to ``limit`` accepted solutions, in the order found (seed first), that differ by more
        than ``distinct`` [rad] in some joint: different arm configurations (elbow, wrist) for the
        same pose. Raises like :meth:`solve` when there is none."""
        start = time.perf_counter()
        try:
            return self._solutions(T_w_tcp, q_seed, accept, what, restarts, limit, distinct)
        finally:
            self.seconds += time.perf_counter() - start

    def _solutions(self, T_w_tcp: Pose, q_seed: Joints, accept: Callable[[Joints], bool] | None, what: str,
                   restarts: int | None, limit: int, distinct: float) -> list[Joints]:  # fmt: skip
        T_base_tcp = self.T_base_w @ require_pose(T_w_tcp, what)
        cfg = self.config
        q_seed = np.asarray(q_seed, np.float64)
        n = cfg.restarts if restarts is None else restarts
        rng = np.random.default_rng(cfg.seed)
        starts = [q_seed, self._home][: n + 1]
        starts += [rng.uniform(self.lower, self.upper) for _ in range(n + 1 - len(starts))]
        best_err = (np.inf, np.inf)
        refused = 0
        found: list[Joints] = []
        for q0 in starts:
            q, pos, rot = self._descend(T_base_tcp, np.clip(q0, self.lower, self.upper))
            if pos < cfg.position_tolerance and rot < cfg.rotation_tolerance:
                q = self._unwrap(q, q_seed)
                if any(float(np.max(np.abs(q - f))) <= distinct for f in found):
                    continue
                if accept is None or accept(q):
                    found.append(q)
                    if len(found) >= limit:
                        break
                else:
                    refused += 1
            elif pos + rot < sum(best_err):
                best_err = (pos, rot)
        if found:
            return found
        if refused:
            raise InCollisionError(what, f"{refused} IK solution(s), all in collision")
        raise UnreachableError(
            what,
            f"closest reach {best_err[0] * 1000:.1f} mm / {np.degrees(best_err[1]):.1f} deg off "
            f"after {len(starts)} start(s)",
        )

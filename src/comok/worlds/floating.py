"""A free-floating gripper driven by a mocap body, and an executor for CoMOK chains.

The gripper base is a free body welded (a soft equality) to a mocap body: moving the mocap drags
the gripper with realistic contact forces, without an arm. This is how the worlds are validated
before the arm's motion planner exists, and how per-object grasp sets are checked.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.geometry.numpy_api import inverse, so3_log
from comok.worlds.gripper import GripperHandles, add_parallel_gripper, widest_clear_opening
from comok.worlds.mj import pos_quat_to_pose, pose_to_pos_quat, require_mujoco
from comok.worlds.world import World, WorldBuilder

Pose = NDArray[np.float64]
MOCAP = "gripper_mocap"
PREFIX = "gripper/"
LINEAR_SPEED = 0.25  # [m/s]
ANGULAR_SPEED = 1.5  # [rad/s]
DRIVE_SOLREF = (0.004, 1.0)  # stiff: time constant 2 timesteps, critically damped
DRIVE_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
LEAD_IN = 0.06  # [m] straight approach onto the first frame of every stage
RELEASE_HOLD = 0.5  # [s] held still at the last frame before a release, so the held object comes to rest
SAFE_LIFT = 0.12  # [m] clearance of free-space moves above the higher of start and goal
PARKED = np.array([0.3, -0.4, 0.45])  # [m] where the gripper waits, out of the cameras' way


def add_floating_gripper(builder: WorldBuilder, T_w_tcp: Pose | None = None) -> GripperHandles:
    """Add the mocap-driven gripper to ``builder`` with its TCP at ``T_w_tcp`` (parked, pointing down if None)."""
    mujoco = require_mujoco()
    if T_w_tcp is None:
        T_w_tcp = np.eye(4)
        T_w_tcp[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T_w_tcp[:3, 3] = PARKED
    spec = builder.spec
    handles = add_parallel_gripper(spec.worldbody, PREFIX, spec)
    T_w_base = T_w_tcp @ inverse(handles.T_base_tcp)
    pos, quat = pose_to_pos_quat(T_w_base)
    base = spec.body(handles.base_body)
    base.pos, base.quat = pos, quat
    base.add_freejoint(name=f"{PREFIX}free")
    mocap = spec.worldbody.add_body(name=MOCAP, pos=pos, quat=quat, mocap=True)
    mocap.add_site(name=f"{MOCAP}/site", size=[0.002, 0, 0], rgba=[0, 0, 0, 0])
    spec.add_equality(
        name=f"{PREFIX}drive",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=MOCAP,
        name2=handles.base_body,
        # anchor (3), relative pose (pos 3, quat WXYZ 4), torque scale: the base sits exactly on the mocap.
        data=[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        solref=list(DRIVE_SOLREF),
        solimp=list(DRIVE_SOLIMP),
    )
    return handles


def pose_path(T0: Pose, T1: Pose, steps: int) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """``steps`` (position, WXYZ quaternion) pairs from ``T0`` (excluded) to ``T1`` (included): a
    straight line in translation and the geodesic in rotation, evenly spaced."""
    mujoco = require_mujoco()
    pos0, q0 = pose_to_pos_quat(T0)
    pos1 = T1[:3, 3]
    omega = so3_log(T0[:3, :3].T @ T1[:3, :3])  # body-frame rotation vector from T0 to T1
    angle = float(np.linalg.norm(omega))
    axis = omega / angle if angle > 1e-12 else np.array([1.0, 0.0, 0.0])
    out = []
    for k in range(1, steps + 1):
        s = k / steps
        dq, q = np.zeros(4), np.zeros(4)
        mujoco.mju_axisAngle2Quat(dq, axis, s * angle)
        mujoco.mju_mulQuat(q, q0, dq)
        out.append(((1 - s) * pos0 + s * pos1, q))
    return out


def path_steps(T0: Pose, T1: Pose, max_step: float, max_angle: float) -> int:
    """How many even steps from ``T0`` to ``T1`` keep each within ``max_step`` [m] and ``max_angle`` [rad]."""
    dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    angle = float(np.linalg.norm(so3_log(T0[:3, :3].T @ T1[:3, :3])))
    return max(1, math.ceil(max(dist / max_step, angle / max_angle)))


def pose_path_matrices(T0: Pose, T1: Pose, max_step: float, max_angle: float) -> list[Pose]:
    """Poses ``(4, 4)`` from ``T0`` (excluded) to ``T1`` (included) along :func:`pose_path`, each
    step at most ``max_step`` [m] and ``max_angle`` [rad]."""
    out = []
    for pos, quat in pose_path(T0, T1, path_steps(T0, T1, max_step, max_angle)):
        out.append(pos_quat_to_pose(pos, quat))
    return out


class HandDriver(Protocol):
    """What success checks need to move a hand: the floating gripper or an arm's."""

    world: World
    handles: GripperHandles

    @property
    def T_w_base_cmd(self) -> Pose: ...

    def move_base(self, T_w_base: Pose, speed_scale: float = 1.0) -> None: ...


@dataclass
class FloatingExecutor:
    """Moves the floating gripper and runs CoMOK chains with it in ``world``.

    ``on_grip`` is called with ``True`` once the fingers have closed and with ``False`` just before
    they open: a scene with a deformable object uses it to switch its grasp constraint.
    """

    world: World
    handles: GripperHandles
    on_grip: Callable[[bool], None] | None = None

    def __post_init__(self) -> None:
        mujoco = require_mujoco()
        m = self.world.model
        self._mocap = int(m.body_mocapid[self.world.body_id(MOCAP)])
        self._act = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, self.handles.actuator))
        self.T_base_tcp = np.asarray(self.handles.T_base_tcp)
        self.world.data.ctrl[self._act] = self.handles.open_ctrl

    @property
    def T_w_base_cmd(self) -> Pose:
        """The commanded (mocap) base pose."""
        d = self.world.data
        return pos_quat_to_pose(d.mocap_pos[self._mocap], d.mocap_quat[self._mocap])

    def _command(self, T_w_base: Pose) -> None:
        pos, quat = pose_to_pos_quat(T_w_base)
        self.world.data.mocap_pos[self._mocap] = pos
        self.world.data.mocap_quat[self._mocap] = quat

    def teleport_tcp(self, T_w_tcp: Pose) -> None:
        """Put the gripper (and its mocap) at ``T_w_tcp`` instantly, at rest."""
        T_w_base = T_w_tcp @ inverse(self.T_base_tcp)
        self._command(T_w_base)
        self.world.set_pose(self.handles.base_body, T_w_base)

    def move_base(self, T_w_base: Pose, speed_scale: float = 1.0) -> None:
        """Drive the base in a straight line to ``T_w_base`` at the nominal speeds, then settle briefly."""
        T0 = self.T_w_base_cmd
        dt = self.world.model.opt.timestep
        steps = path_steps(T0, T_w_base, LINEAR_SPEED * speed_scale * dt, ANGULAR_SPEED * speed_scale * dt)
        d = self.world.data
        for pos, quat in pose_path(T0, T_w_base, steps):
            d.mocap_pos[self._mocap] = pos
            d.mocap_quat[self._mocap] = quat
            self.world.step()
        self.world.step(50)

    def move_free(self, T_w_base: Pose) -> None:
        """Free-space move: up to a safe height, across, and down onto ``T_w_base``."""
        T0 = self.T_w_base_cmd
        z = max(T0[2, 3], T_w_base[2, 3]) + SAFE_LIFT
        up = T0.copy()
        up[2, 3] = z
        over = T_w_base.copy()
        over[2, 3] = z
        for T in (up, over, T_w_base):
            self.move_base(T)

    def grip(self, close: bool, settle: float = 0.4, opening: float | None = None, hold: float = 0.0) -> None:
        """Wait ``hold`` [s], close (or open, to ``opening`` [m] if given) the fingers and wait ``settle`` [s]."""
        actuate_gripper(self.world, self._act, self.handles, close, settle, opening, self.on_grip, hold)

    def preshape(self, T_w_base: Pose, margin: float = 0.004) -> float:
        """The pre-grasp opening [m] for a grasp with the base at ``T_w_base`` (see
        :func:`~comok.worlds.gripper.widest_clear_opening`)."""
        mujoco = require_mujoco()
        check = self.world.scratch()
        check.set_pose(self.handles.base_body, T_w_base)
        m, d = check.model, check.data
        adr = [m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)] for j in self.handles.finger_joints]

        def place(opening: float) -> None:
            d.qpos[adr] = opening / 2

        return widest_clear_opening(m, d, self.handles, place, margin)

    def retreat(self, distance: float = 0.10) -> None:
        """Back off ``distance`` [m] along the approach axis (-z of the gripper)."""
        T = self.T_w_base_cmd
        self.move_base(T @ _translation_z(-distance))

    def execute(self, chain: ActionChain) -> None:
        """Run ``chain``: for each stage a free-space move to its first end-effector target, then
        straight segments through the rest. The fingers close at the end of a gripper stage (the
        grasp) and open after the last held-object stage before the next grasp or the end."""
        targets = chain.ee_targets(self.T_base_tcp)
        stages = chain.stages
        release_opening = self.handles.open_ctrl
        for i, (stage, T_w_base) in enumerate(zip(stages, targets, strict=True)):
            if stage.is_gripper:
                release_opening = self.preshape(T_w_base[-1])  # also how far to open on release
                self.grip(close=False, settle=0.1, opening=release_opening)
            self.move_free(lead_in(T_w_base))
            for T in T_w_base:
                self.move_base(T, speed_scale=0.4)
            last_of_hold = i + 1 == len(stages) or stages[i + 1].is_gripper
            if stage.is_gripper:
                self.grip(close=True)
            elif last_of_hold:
                self.grip(close=False, opening=release_opening, hold=RELEASE_HOLD)
                self.retreat()


def actuate_gripper(
    world: World,
    actuator: int,
    handles: GripperHandles,
    close: bool,
    settle: float = 0.4,
    opening: float | None = None,
    on_grip: Callable[[bool], None] | None = None,
    hold: float = 0.0,
) -> None:
    """Simulate ``hold`` [s] (a release: :data:`RELEASE_HOLD`), close (or open, to ``opening`` [m]
    if given) the gripper driven by actuator id ``actuator`` and simulate ``settle`` [s];
    ``on_grip(False)`` runs before opening, ``on_grip(True)`` after closing.

    The hold before a release matters for a rope: pressed into the slot and let go at once, its
    free end can still be moving and curl out (see :mod:`comok.worlds.tasks.cable_insertion`)."""
    if hold > 0:
        world.step(int(hold / world.model.opt.timestep))
    ctrl = handles.closed_ctrl if close else handles.open_ctrl if opening is None else opening
    if not close and on_grip is not None:
        on_grip(False)
    world.data.ctrl[actuator] = ctrl
    world.step(int(settle / world.model.opt.timestep))
    if close and on_grip is not None:
        on_grip(True)


def lead_in(T_w_seq: Pose, distance: float = LEAD_IN) -> Pose:
    """Where to arrive before the first frame of a sequence ``(K, 4, 4)``: ``distance`` [m] back
    along the direction from frame 1 to frame 0 (the motion's own direction, continued backwards),
    same orientation. A single frame is approached from above."""
    T: Pose = np.array(T_w_seq[0], dtype=np.float64)
    direction = T_w_seq[0, :3, 3] - T_w_seq[1, :3, 3] if len(T_w_seq) > 1 else np.zeros(3)
    norm = float(np.linalg.norm(direction))
    T[:3, 3] += direction / norm * distance if norm > 1e-6 else np.array([0.0, 0.0, distance])
    return T


def _translation_z(dz: float) -> Pose:
    T = np.eye(4)
    T[2, 3] = dz
    return T


def current_tcp(world: World, handles: GripperHandles) -> Pose:
    """The gripper's TCP pose in the world now (from the simulated base, not the command)."""
    return world.pose(handles.base_body) @ np.asarray(handles.T_base_tcp)


def attach_offset(world: World, handles: GripperHandles, obj: str) -> Pose:
    """``T_tcp_obj`` now: the object's pose relative to the TCP (for checking a grasp holds)."""
    return inverse(current_tcp(world, handles)) @ world.pose(obj)

"""The robot of the simulated worlds: a UR5e-like 6-DoF arm with a parallel-jaw gripper, and loading any arm.

:class:`RobotSpec` names the parts of any arm that the rest of comok needs (arm joints and their
position actuators, flange and TCP sites, the gripper actuator and its open/closed commands, a home
configuration). :func:`build_default_robot` adds the default arm to an ``mujoco.MjSpec``;
:func:`load_robot` loads a user's MJCF or URDF and checks it against a :class:`RobotSpec`.

Default arm kinematics (public UR5e figures, standard DH: ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``):
``d = (0.1625, 0, 0, 0.1333, 0.0997, 0.0996)`` [m], ``a = (0, -0.425, -0.3922, 0, 0, 0)`` [m],
``alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)`` [rad]. The robot base body frame is the DH base frame turned by
pi about z (as a UR's ``base_link``), so at ``q = 0`` the arm stretches along the base's +x:
``T_base_ee(q) = Rz(pi) @ DH(q)`` exactly, with the flange site ``ee`` z axis out of the flange.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError, Problem
from comok.geometry.checks import readonly_f64, require_pose
from comok.worlds.gripper import ROBOT_GROUP, GripperHandles, add_parallel_gripper, configure_grasp_contacts
from comok.worlds.mj import pos_mat_to_pose, pose_to_pos_quat, require_mujoco

Pose = NDArray[np.float64]

UR5E_DH_D = (0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996)
"""DH offsets ``d_i`` [m] of the default arm."""
UR5E_DH_A = (0.0, -0.425, -0.3922, 0.0, 0.0, 0.0)
"""DH lengths ``a_i`` [m] of the default arm."""
UR5E_DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
"""DH twists ``alpha_i`` [rad] of the default arm."""

JOINT_NAMES = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
ACTUATOR_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")

HOME_QPOS = (-0.300735, -1.714966, 1.787674, -1.643504, -1.570796, 1.270061)
"""Home configuration [rad] (elbow up): with the base at the world origin the TCP is at (0.45, 0, 0.35) [m],
approach axis -z (pointing down at the table), fingers closing along the world y axis (``T_w_tcp`` rotation
``diag(-1, 1, -1)``). Found once by IK and rounded to 1e-6 rad."""

PARK_QPOS = (HOME_QPOS[0] + math.pi, *HOME_QPOS[1:])
"""Where the arm waits while the scene is observed [rad]: home turned by pi about the base's z, so
the TCP is at (-0.45, 0, 0.35) [m] in the base frame, behind the base and out of the workspace
cameras' view."""

SCENE_CAMERA_EYE = (1.25, 0.55, 0.75)
"""Scene camera position [m] in the robot base frame."""
SCENE_CAMERA_TARGET = (0.5, 0.0, 0.1)
"""Point [m] in the robot base frame the scene camera looks at."""


class RobotModelError(InvalidInputError):
    """A robot model file is missing, cannot be parsed or compiled, or does not match its :class:`RobotSpec`."""


@dataclass(frozen=True, eq=False)
class RobotSpec:
    """The named parts of an arm with a gripper, in a MuJoCo model.

    Attributes:
        arm_joints: The arm's 1-DoF joints, base to flange.
        arm_actuators: Position actuators, one per arm joint and in the same order; ``ctrl`` [rad] (or [m]).
        ee_site: Site on the flange (the end-effector frame ``ee``).
        tcp_site: Site at the tool centre point (between the fingertips).
        gripper_actuator: The actuator that opens and closes the gripper.
        gripper_open_ctrl: Its ``ctrl`` value that opens the gripper.
        gripper_closed_ctrl: Its ``ctrl`` value that closes the gripper.
        home_qpos: Home configuration of the arm joints [rad], one per arm joint.
        base_body: The robot's root body (fixed to the world).
        T_ee_tcp: Shape ``(4, 4)``, the TCP in the flange frame.
        wrist_camera: Optional camera on the wrist.
        gripper_joints: Optional joints of the gripper (not part of the arm).
    """

    arm_joints: tuple[str, ...]
    arm_actuators: tuple[str, ...]
    ee_site: str
    tcp_site: str
    gripper_actuator: str
    gripper_open_ctrl: float
    gripper_closed_ctrl: float
    home_qpos: tuple[float, ...]
    base_body: str
    T_ee_tcp: Pose = field(default_factory=lambda: readonly_f64(np.eye(4)))
    wrist_camera: str | None = None
    gripper_joints: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("arm_joints", "arm_actuators", "gripper_joints"):
            object.__setattr__(self, name, _name_tuple(getattr(self, name), name, allow_empty=name == "gripper_joints"))
        for name in ("ee_site", "tcp_site", "gripper_actuator", "base_body"):
            _require_name(getattr(self, name), name)
        if self.wrist_camera is not None:
            _require_name(self.wrist_camera, "wrist_camera")
        n = len(self.arm_joints)
        if len(self.arm_actuators) != n:
            raise InvalidInputError(
                "arm_actuators",
                f"{len(self.arm_actuators)} actuators for {n} arm joints",
                "give one position actuator per arm joint, in the order of arm_joints",
            )
        home = tuple(float(v) for v in self.home_qpos)
        if len(home) != n or not all(math.isfinite(v) for v in home):
            raise InvalidInputError(
                "home_qpos", f"got {len(home)} values {home}", f"give {n} finite joint values, one per arm joint"
            )
        object.__setattr__(self, "home_qpos", home)
        for name in ("gripper_open_ctrl", "gripper_closed_ctrl"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise InvalidInputError(name, f"must be finite, got {value}")
            object.__setattr__(self, name, value)
        if self.gripper_open_ctrl == self.gripper_closed_ctrl:
            raise InvalidInputError(
                "gripper_closed_ctrl",
                f"equals gripper_open_ctrl ({self.gripper_open_ctrl})",
                "give the gripper actuator's ctrl values for fully open and for closed",
            )
        object.__setattr__(self, "T_ee_tcp", require_pose(self.T_ee_tcp, "T_ee_tcp"))

    def check(self, model: Any) -> None:
        """Verify that a compiled ``mujoco.MjModel`` has every named part and agrees with this spec.

        Checks names (listing the missing ones and the ones that exist), that arm joints are 1-DoF,
        that the arm actuators drive their joints, that home lies within the joint limits and that the
        TCP sits at ``T_ee_tcp`` from the flange. Raises :class:`RobotModelError` listing every problem.
        """
        problems = _missing_name_problems(model, self)
        if problems:
            raise RobotModelError.from_problems(problems, "rename the parts in the model or in the RobotSpec")
        problems = _joint_problems(model, self) + _tcp_problems(model, self)
        if problems:
            raise RobotModelError.from_problems(problems, "change the RobotSpec or the model so that they agree")

    def qpos_indices(self, model: Any) -> NDArray[np.int64]:
        """Shape ``(n,)``: the ``qpos`` address of each arm joint."""
        return np.array([model.jnt_qposadr[_id(model, "joint", j)] for j in self.arm_joints], dtype=np.int64)

    def dof_indices(self, model: Any) -> NDArray[np.int64]:
        """Shape ``(n,)``: the ``qvel`` / DoF address of each arm joint."""
        return np.array([model.jnt_dofadr[_id(model, "joint", j)] for j in self.arm_joints], dtype=np.int64)

    def actuator_ids(self, model: Any) -> NDArray[np.int64]:
        """Shape ``(n,)``: the actuator index of each arm actuator."""
        return np.array([_id(model, "actuator", a) for a in self.arm_actuators], dtype=np.int64)

    def set_home(self, model: Any, data: Any) -> None:
        """Put the arm at rest at ``home_qpos``, command it to stay there with the gripper open; runs ``mj_forward``."""
        self.hold(model, data, self.home_qpos)

    def hold(self, model: Any, data: Any, q: Sequence[float]) -> None:
        """Put the arm at rest at ``q`` [rad], command it to stay there with the gripper open; runs ``mj_forward``."""
        mujoco = require_mujoco()
        data.qpos[self.qpos_indices(model)] = q
        data.qvel[self.dof_indices(model)] = 0.0
        data.ctrl[self.actuator_ids(model)] = q
        data.ctrl[_id(model, "actuator", self.gripper_actuator)] = self.gripper_open_ctrl
        mujoco.mj_forward(model, data)


def _require_name(value: Any, field_name: str) -> None:
    if not isinstance(value, str) or not value:
        raise InvalidInputError(field_name, f"must be a non-empty name, got {value!r}")


def _name_tuple(values: Any, field_name: str, *, allow_empty: bool = False) -> tuple[str, ...]:
    if isinstance(values, str):
        raise InvalidInputError(field_name, f"got the single string {values!r}", "give a tuple of names")
    names = tuple(values)
    if not names and not allow_empty:
        raise InvalidInputError(field_name, "is empty", "give at least one name")
    for i, name in enumerate(names):
        _require_name(name, f"{field_name}[{i}]")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InvalidInputError(field_name, f"names repeat: {duplicates}", "name each part once")
    return names


_OBJ = {"joint": "mjOBJ_JOINT", "actuator": "mjOBJ_ACTUATOR", "site": "mjOBJ_SITE", "body": "mjOBJ_BODY",
        "camera": "mjOBJ_CAMERA"}  # fmt: skip
_COUNT = {"joint": "njnt", "actuator": "nu", "site": "nsite", "body": "nbody", "camera": "ncam"}


def _id(model: Any, kind: str, name: str) -> int:
    mujoco = require_mujoco()
    i = int(mujoco.mj_name2id(model, getattr(mujoco.mjtObj, _OBJ[kind]), name))
    if i < 0:
        raise RobotModelError(kind, f"the model has no {kind} {name!r}", f"existing: {_names(model, kind)}")
    return i


def _names(model: Any, kind: str) -> list[str]:
    mujoco = require_mujoco()
    obj = getattr(mujoco.mjtObj, _OBJ[kind])
    found = (mujoco.mj_id2name(model, obj, i) for i in range(getattr(model, _COUNT[kind])))
    return [n for n in found if n]


def _missing_name_problems(model: Any, robot: RobotSpec) -> list[Problem]:
    wanted: dict[str, list[tuple[str, str]]] = {
        "joint": [("arm_joints", j) for j in robot.arm_joints] + [("gripper_joints", j) for j in robot.gripper_joints],
        "actuator": [("arm_actuators", a) for a in robot.arm_actuators]
        + [("gripper_actuator", robot.gripper_actuator)],
        "site": [("ee_site", robot.ee_site), ("tcp_site", robot.tcp_site)],
        "body": [("base_body", robot.base_body)],
        "camera": [("wrist_camera", robot.wrist_camera)] if robot.wrist_camera else [],
    }
    problems = []
    for kind, entries in wanted.items():
        existing = _names(model, kind)
        missing = [(f, n) for f, n in entries if n not in existing]
        if missing:
            listed = ", ".join(f"{n!r} ({f})" for f, n in missing)
            note = " (a URDF has none: add position actuators in MJCF)" if kind == "actuator" and not existing else ""
            problems.append(Problem(kind, f"missing {kind}(s) {listed}; the model's {kind}s are {existing}{note}"))
    return problems


def _joint_problems(model: Any, robot: RobotSpec) -> list[Problem]:
    mujoco = require_mujoco()
    one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
    problems = []
    for i, (joint, actuator, q) in enumerate(zip(robot.arm_joints, robot.arm_actuators, robot.home_qpos, strict=True)):
        jid, aid = _id(model, "joint", joint), _id(model, "actuator", actuator)
        if int(model.jnt_type[jid]) not in one_dof:
            problems.append(Problem(f"arm_joints[{i}]", f"{joint!r} is not a hinge or slide joint"))
            continue
        by_joint = int(model.actuator_trntype[aid]) == int(mujoco.mjtTrn.mjTRN_JOINT)
        if by_joint and model.actuator_trnid[aid, 0] != jid:
            driven = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.actuator_trnid[aid, 0])
            problems.append(
                Problem(f"arm_actuators[{i}]", f"{actuator!r} drives joint {driven!r}, not {joint!r} (keep the order)")
            )
        lo, hi = model.jnt_range[jid]
        if model.jnt_limited[jid] and not lo - 1e-9 <= q <= hi + 1e-9:
            problems.append(Problem(f"home_qpos[{i}]", f"{q} is outside the range [{lo}, {hi}] of {joint!r}"))
    return problems


def _tcp_problems(model: Any, robot: RobotSpec) -> list[Problem]:
    """The TCP must sit at ``T_ee_tcp`` from the flange (checked at the model's reference configuration)."""
    mujoco = require_mujoco()
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    ee, tcp = _id(model, "site", robot.ee_site), _id(model, "site", robot.tcp_site)
    T_w_ee = pos_mat_to_pose(data.site_xpos[ee], data.site_xmat[ee])
    T_w_tcp = pos_mat_to_pose(data.site_xpos[tcp], data.site_xmat[tcp])
    T_ee_tcp = np.linalg.inv(T_w_ee) @ T_w_tcp
    dp = float(np.linalg.norm(T_ee_tcp[:3, 3] - robot.T_ee_tcp[:3, 3]))
    dR = float(np.linalg.norm(T_ee_tcp[:3, :3] - robot.T_ee_tcp[:3, :3]))
    if dp > 1e-4 or dR > 1e-3:
        measured, given = np.round(T_ee_tcp, 6).tolist(), np.round(robot.T_ee_tcp, 6).tolist()
        return [Problem("T_ee_tcp", f"the model's TCP in the flange frame is {measured}, the spec's is {given}")]
    return []


def _look_at_rotation(eye: Sequence[float], target: Sequence[float]) -> NDArray[np.float64]:
    """Shape ``(3, 3)``: orientation of a MuJoCo camera at ``eye`` looking at ``target`` (along its -z), z up."""
    z_cam = np.asarray(eye, dtype=np.float64) - np.asarray(target, dtype=np.float64)
    z_cam /= np.linalg.norm(z_cam)
    x_cam = np.cross([0.0, 0.0, 1.0], z_cam)
    x_cam /= np.linalg.norm(x_cam)
    return np.stack([x_cam, np.cross(z_cam, x_cam), z_cam], axis=1)


def _segment(
    body: Any, name: str, kind: str, fromto: Sequence[float], radius: float, mass: float, rgba: Sequence[float]
) -> str:
    """Add a cylinder (``kind="cyl"``) or capsule (``"cap"``) between the two points of ``fromto`` [m]."""
    mujoco = require_mujoco()
    body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_CYLINDER if kind == "cyl" else mujoco.mjtGeom.mjGEOM_CAPSULE,
        fromto=list(fromto),
        size=[radius, 0.0, 0.0],
        mass=mass,
        group=ROBOT_GROUP,
        rgba=list(rgba),
    )
    return name


_GeomRow = tuple[str, str, tuple[float, ...], float, float]
"""(kind ``"cyl"`` or ``"cap"``, part name, fromto [m] in the link frame, radius [m], mass [kg])."""


@dataclass(frozen=True)
class _Link:
    """One moving link of the default arm: its body in the parent body, its joint and actuator, its geoms."""

    name: str
    pos: tuple[float, float, float]
    quat_wxyz: tuple[float, float, float, float]
    axis: tuple[float, float, float]
    limit: float  # symmetric joint range [rad]
    kp: float  # [N m / rad]
    torque: float  # actuator force range [N m]
    damping: float  # [N m s / rad]
    armature: float  # [kg m^2]
    geoms: tuple[_GeomRow, ...]


_R2 = math.sqrt(0.5)
_RY90 = (_R2, 0.0, _R2, 0.0)
_D1, _A2, _A3, _D4, _D5, _D6 = UR5E_DH_D[0], -UR5E_DH_A[1], -UR5E_DH_A[2], UR5E_DH_D[3], UR5E_DH_D[4], UR5E_DH_D[5]
_SHOULDER_Y, _ELBOW_Y = 0.138, 0.131  # lateral offsets [m]; with the wrist's they add up to d4
_WRIST_Y = _D4 - _SHOULDER_Y + _ELBOW_Y
_TWO_PI = 2 * math.pi

_LINKS = (
    _Link("shoulder_link", (0.0, 0.0, _D1), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0), _TWO_PI, 4000.0, 150.0, 150.0, 0.1,
          (("cyl", "housing", (0, 0, -0.06, 0, 0, 0.06), 0.06, 3.761),)),
    _Link("upper_arm_link", (0.0, _SHOULDER_Y, 0.0), _RY90, (0.0, 1.0, 0.0), _TWO_PI, 4000.0, 150.0, 150.0, 0.1,
          (("cyl", "housing", (0, -0.06, 0, 0, 0.06, 0), 0.06, 2.0),
           ("cap", "tube", (0, 0, 0.07, 0, 0, 0.37), 0.05, 4.558),
           ("cyl", "elbow_cap", (0, -0.05, _A2, 0, 0.05, _A2), 0.055, 1.5))),
    _Link("forearm_link", (0.0, -_ELBOW_Y, _A2), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0), math.pi, 3000.0, 150.0, 100.0,
          0.1, (("cyl", "housing", (0, -0.06, 0, 0, 0.06, 0), 0.055, 1.0),
                ("cap", "tube", (0, 0, 0.06, 0, 0, _A3 - 0.06), 0.04, 1.846))),
    _Link("wrist_1_link", (0.0, 0.0, _A3), _RY90, (0.0, 1.0, 0.0), _TWO_PI, 800.0, 28.0, 15.0, 0.05,
          (("cyl", "housing", (0, -0.05, 0, 0, 0.085, 0), 0.045, 1.37),)),
    _Link("wrist_2_link", (0.0, _WRIST_Y, 0.0), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0), _TWO_PI, 800.0, 28.0, 15.0, 0.05,
          (("cyl", "housing", (0, 0, -0.05, 0, 0, 0.06), 0.045, 1.3),)),
    _Link("wrist_3_link", (0.0, 0.0, _D5), (1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0), _TWO_PI, 500.0, 28.0, 10.0, 0.05,
          (("cyl", "housing", (0, 0.0, 0, 0, _D6 - 0.005, 0), 0.04, 0.365),)),
)  # fmt: skip

T_WRIST3_EE = readonly_f64(np.array([[1.0, 0, 0, 0], [0, 0, 1, _D6], [0, -1, 0, 0], [0, 0, 0, 1]]))
"""Shape ``(4, 4)``: the flange frame in the last link's frame (its z axis out of the flange, along the link's y)."""


def _add_link(parent: Any, link: _Link, index: int, prefix: str, spec: Any) -> tuple[Any, list[str]]:
    """Add arm link ``index`` with its joint and position actuator; returns the body and its geom names."""
    mujoco = require_mujoco()
    unit = 180.0 / math.pi if spec.compiler.degree else 1.0  # joint ranges follow the spec's angle unit
    body = parent.add_body(name=f"{prefix}{link.name}", pos=list(link.pos), quat=list(link.quat_wxyz))
    body.gravcomp = 1.0
    joint = body.add_joint(
        name=f"{prefix}{JOINT_NAMES[index]}",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=list(link.axis),
        range=[-link.limit * unit, link.limit * unit],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=link.damping,
        armature=link.armature,
    )
    act = spec.add_actuator(
        name=f"{prefix}{ACTUATOR_NAMES[index]}", trntype=mujoco.mjtTrn.mjTRN_JOINT, target=joint.name
    )
    act.set_to_position(kp=link.kp)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [-link.limit, link.limit]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-link.torque, link.torque]
    names = []
    for kind, part, fromto, radius, mass in link.geoms:
        colour = (0.55, 0.75, 0.9, 1.0) if kind == "cyl" else (0.8, 0.8, 0.82, 1.0)
        names.append(_segment(body, f"{prefix}{link.name}_{part}", kind, fromto, radius, mass, colour))
    return body, names


def add_default_robot(spec: Any, base_pose: Pose | None = None, prefix: str = "") -> tuple[RobotSpec, GripperHandles]:
    """Add the default arm with its gripper and a scene camera to ``spec``; see :func:`build_default_robot`.

    Returns:
        The :class:`RobotSpec` and the gripper's :class:`~comok.worlds.gripper.GripperHandles`.
    """
    T_w_base = np.eye(4) if base_pose is None else require_pose(base_pose, "base_pose")
    pos, quat = pose_to_pos_quat(T_w_base)
    base = spec.worldbody.add_body(name=f"{prefix}base", pos=pos, quat=quat)
    _segment(base, f"{prefix}base_housing", "cyl", (0, 0, 0, 0, 0, 0.09), 0.075, 4.0, (0.3, 0.3, 0.32, 1.0))
    parent = base
    for index, link in enumerate(_LINKS):
        parent, _ = _add_link(parent, link, index, prefix, spec)
    ee_pos, ee_quat = pose_to_pos_quat(T_WRIST3_EE)
    parent.add_site(name=f"{prefix}ee", pos=ee_pos, quat=ee_quat, size=[0.005, 0, 0], group=ROBOT_GROUP)
    gripper = add_parallel_gripper(parent, f"{prefix}gripper/", spec, T_parent_base=T_WRIST3_EE)

    T_base_cam = np.eye(4)
    T_base_cam[:3, 3] = SCENE_CAMERA_EYE
    T_base_cam[:3, :3] = _look_at_rotation(SCENE_CAMERA_EYE, SCENE_CAMERA_TARGET)
    cam_pos, cam_quat = pose_to_pos_quat(T_w_base @ T_base_cam)
    spec.worldbody.add_camera(name=f"{prefix}scene_cam", pos=cam_pos, quat=cam_quat, fovy=50.0)

    robot = RobotSpec(
        arm_joints=tuple(f"{prefix}{n}" for n in JOINT_NAMES),
        arm_actuators=tuple(f"{prefix}{n}" for n in ACTUATOR_NAMES),
        ee_site=f"{prefix}ee",
        tcp_site=gripper.tcp_site,
        gripper_actuator=gripper.actuator,
        gripper_open_ctrl=gripper.open_ctrl,
        gripper_closed_ctrl=gripper.closed_ctrl,
        home_qpos=HOME_QPOS,
        base_body=base.name,
        T_ee_tcp=gripper.T_base_tcp,
        wrist_camera=gripper.camera,
        gripper_joints=gripper.finger_joints,
    )
    return robot, gripper


def build_default_robot(spec: Any, base_pose: Pose | None = None, prefix: str = "") -> RobotSpec:
    """Add the default UR5e-like arm with the parallel-jaw gripper to ``spec`` (a ``mujoco.MjSpec``).

    Adds a fixed base body ``{prefix}base`` at ``base_pose``, six links on hinge joints with position
    actuators (``ctrl`` = joint target [rad]; gravity compensated, so targets are tracked without
    steady-state error), the flange site ``{prefix}ee``, the gripper (names ``{prefix}gripper/...``,
    its +z along the flange z) and a fixed scene camera ``{prefix}scene_cam`` on the world body that
    looks at ``SCENE_CAMERA_TARGET`` in the base frame. All robot geoms are in geom group 1.

    Args:
        spec: The ``mujoco.MjSpec`` to add to.
        base_pose: Shape ``(4, 4)``, ``T_w_base``: the robot base in the world; identity if None.
        prefix: Prepended to every name (for several robots in one world).

    Returns:
        The :class:`RobotSpec` of the new robot (home: :data:`HOME_QPOS`).
    """
    robot, _ = add_default_robot(spec, base_pose, prefix)
    return robot


def load_robot(path: str | Path, robot_spec: RobotSpec) -> Any:
    """Load a robot from an MJCF (``.xml``) or URDF (``.urdf``) file and check it against ``robot_spec``.

    Returns:
        The ``mujoco.MjSpec`` (uncompiled, ready to be extended with a scene).

    Raises:
        RobotModelError: The file is missing, cannot be parsed or compiled, or lacks a named part.
    """
    mujoco = require_mujoco()
    file = Path(path)
    if not file.is_file():
        raise RobotModelError("path", f"no robot file at {str(file)!r}", "give the path of an MJCF (.xml) or URDF file")
    try:
        spec = mujoco.MjSpec.from_file(str(file))
    except ValueError as err:
        raise RobotModelError(
            "path", f"MuJoCo cannot parse {str(file)!r}: {err}", "fix the file so that it is valid MJCF or URDF"
        ) from None
    try:
        model = spec.compile()
    except ValueError as err:
        raise RobotModelError(
            "path", f"MuJoCo cannot compile {str(file)!r}: {err}", "fix the model so that MuJoCo compiles it"
        ) from None
    robot_spec.check(model)
    return spec


def default_robot_model() -> tuple[Any, RobotSpec]:
    """The default robot alone in an empty world (no floor, no table), compiled: ``(mujoco.MjModel, RobotSpec)``.

    The world uses :func:`~comok.worlds.gripper.configure_grasp_contacts` (elliptic cones, impratio 10).
    """
    mujoco = require_mujoco()
    spec = mujoco.MjSpec()
    spec.modelname = "comok_robot"
    configure_grasp_contacts(spec)
    spec.worldbody.add_light(name="top", pos=[0.0, 0.0, 3.0], dir=[0.0, 0.0, -1.0])
    robot = build_default_robot(spec)
    return spec.compile(), robot

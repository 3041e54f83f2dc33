"""A parallel-jaw gripper built from MuJoCo primitives with ``mujoco.MjSpec``.

Gripper frame (the frame of the body returned as ``base_body``):

- origin on the mounting face (the flange), +z is the approach direction (palm -> fingertips);
- the fingers close along ±y (the left finger sits on +y, the right one on -y);
- +x completes the right-handed frame; the wrist camera sits on the -x side of the palm.

The two fingers ride on slide joints (each 0 .. 0.0425 [m] outwards from the closed position, so the
total opening is 0 .. 0.085 [m]). A fixed tendon measures the total opening ``q_left + q_right`` and
ONE position actuator drives that tendon, so both fingers are pushed with the same force; a joint
equality keeps them symmetric.

Control convention: ``ctrl`` of the gripper actuator is the commanded total opening in metres
(``0.0`` = closed, ``0.085`` = fully open). Closing on an object leaves a position error, which
the actuator turns into a squeezing force ``kp * error``, capped at :data:`GRIP_FORCE` [N].

The pads (high friction, torsional friction, stiff contacts) hold a 1 kg box with MuJoCo's default
options; :func:`configure_grasp_contacts` sets world options under which held objects creep far less.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError
from comok.geometry.checks import readonly_f64, require_pose
from comok.worlds.mj import pose_to_pos_quat, require_mujoco

Pose = NDArray[np.float64]

MAX_OPENING = 0.085
"""Total stroke [m]: distance between the fingertip pads when fully open."""
GRIP_FORCE = 60.0
"""Largest squeezing force [N] the actuator applies on each finger."""
GRIP_KP = 2000.0
"""Position gain [N/m] of the opening actuator."""
FINGER_DAMPING = 200.0
"""Viscous damping [N s/m] of each finger slide joint."""
PAD_FRICTION = (1.2, 0.05, 0.0001)
"""Sliding, torsional [m] and rolling [m] friction of the fingertip pads (condim 4: torsion resists a held
object spinning about the pad normal). The torsional value is an effective one: it is larger than a rubber
pad's contact radius so that MuJoCo's soft friction creeps less than a degree in 2 s under a 0.25 N m load."""
PAD_SOLREF = (0.004, 1.0)
"""Contact ``solref`` of the pads (stiff; MuJoCo raises the time constant to 2 timesteps where needed)."""
PAD_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""Contact ``solimp`` of the pads: near-hard constraints, so a held object creeps < 0.5 mm in 2 s."""
ROBOT_GROUP = 1
"""Geom group of every robot geom."""

PALM_Z = 0.06
"""Height [m] of the palm's front face above the mounting face: where the fingers start."""
PAD_CENTRE_Z = 0.045
"""Height [m] of the pad centres above the finger origin."""
TCP_Z = PALM_Z + PAD_CENTRE_Z
"""Offset [m] of the TCP along +z from the gripper base: the centre between the pads."""
PAD_HALF = (0.011, 0.004, 0.0125)
"""Half extents [m] of a fingertip pad box (x, y, z)."""
PAD_Y = 0.004
"""Offset [m] of a pad centre from its finger origin along the finger's closing side (the pads touch when closed)."""
LINK_HALF = (0.011, 0.005, 0.03)
"""Half extents [m] of a finger link box."""
LINK_POS = (0.013, 0.03)
"""Offset [m] of a finger link centre from its finger origin: (outwards along y, along z)."""
PALM_HALF = (0.03, 0.058, 0.022)
"""Half extents [m] of the palm box."""
PALM_CENTRE_Z = 0.038
"""Height [m] of the palm box centre above the mounting face."""
T_BASE_TCP = readonly_f64([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, TCP_Z], [0, 0, 0, 1.0]])
"""Shape ``(4, 4)``, read-only: the TCP in the gripper base frame (no rotation, ``TCP_Z`` along +z)."""


@dataclass(frozen=True, eq=False)
class GripperHandles:
    """Names of everything :func:`add_parallel_gripper` created, and its fixed frames.

    Attributes:
        base_body: Body whose frame is the gripper frame (+z approach, fingers along ±y).
        finger_joints: ``(left, right)`` slide joints, each 0 .. ``MAX_OPENING / 2`` [m].
        actuator: The one position actuator; ``ctrl`` is the total opening [m].
        tcp_site: Site at the centre between the fingertip pads.
        camera: Wrist camera looking along +z (the approach axis).
        geoms: Every geom of the gripper (for collision filtering).
        pad_geoms: ``(left, right)`` fingertip pad geoms.
        T_base_tcp: Shape ``(4, 4)``, the TCP in the gripper base frame (a pure +z offset).
        open_ctrl: ``ctrl`` value [m] that opens the gripper fully.
        closed_ctrl: ``ctrl`` value [m] that closes it (squeezes whatever is between the pads).
    """

    base_body: str
    finger_joints: tuple[str, str]
    actuator: str
    tcp_site: str
    camera: str
    geoms: tuple[str, ...]
    pad_geoms: tuple[str, str]
    T_base_tcp: Pose
    open_ctrl: float = MAX_OPENING
    closed_ctrl: float = 0.0


def _add_box(body: Any, name: str, half: tuple[float, float, float], pos: tuple[float, float, float], **kw: Any) -> str:
    mujoco = require_mujoco()
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(pos), group=ROBOT_GROUP, **kw)
    return name


def _add_finger(base: Any, prefix: str, side: str, sign: float) -> tuple[str, str, list[str]]:
    """One finger body on a slide joint along ``sign * y``; returns (joint, pad geom, geom names)."""
    mujoco = require_mujoco()
    finger = base.add_body(name=f"{prefix}{side}_finger", pos=[0.0, 0.0, PALM_Z])
    finger.gravcomp = 1.0
    joint = f"{prefix}{side}_finger_joint"
    finger.add_joint(
        name=joint,
        type=mujoco.mjtJoint.mjJNT_SLIDE,
        axis=[0.0, sign, 0.0],
        range=[0.0, MAX_OPENING / 2],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        damping=FINGER_DAMPING,
        armature=0.3,  # reflected drive inertia [kg]: makes the squeeze stiff (pads sink < 0.1 mm at 60 N)
    )
    grey = [0.25, 0.25, 0.28, 1.0]
    link = _add_box(
        finger, f"{prefix}{side}_finger_link", LINK_HALF, (0.0, sign * LINK_POS[0], LINK_POS[1]), mass=0.08, rgba=grey
    )
    pad = _add_box(
        finger,
        f"{prefix}{side}_pad",
        PAD_HALF,
        (0.0, sign * PAD_Y, PAD_CENTRE_Z),
        mass=0.02,
        friction=list(PAD_FRICTION),
        condim=4,
        solref=list(PAD_SOLREF),
        solimp=list(PAD_SOLIMP),
        priority=1,  # the pads' contact parameters win over the touched object's
        rgba=[0.1, 0.1, 0.1, 1.0],
    )
    return joint, pad, [link, pad]


def add_parallel_gripper(parent_body: Any, prefix: str, spec: Any, T_parent_base: Pose | None = None) -> GripperHandles:
    """Build the gripper under ``parent_body`` (an ``MjsBody``) and return the names of its parts.

    Args:
        parent_body: Body to mount on (a flange, or the world body for a free-floating test).
        prefix: Prepended to every name, e.g. ``"gripper/"``.
        spec: The ``mujoco.MjSpec`` that owns ``parent_body`` (tendon, equality, actuator go there).
        T_parent_base: Shape ``(4, 4)``, gripper base pose in the parent body frame; identity if None.

    Returns:
        The :class:`GripperHandles` of the new gripper.
    """
    mujoco = require_mujoco()
    pos, quat = pose_to_pos_quat(np.eye(4) if T_parent_base is None else require_pose(T_parent_base, "T_parent_base"))
    base = parent_body.add_body(name=f"{prefix}base", pos=pos, quat=quat)
    base.gravcomp = 1.0
    dark, light = [0.2, 0.2, 0.22, 1.0], [0.7, 0.7, 0.72, 1.0]
    geoms = [f"{prefix}mount"]
    base.add_geom(
        name=geoms[0],
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.035, 0.008, 0.0],
        pos=[0.0, 0.0, 0.008],
        mass=0.15,
        group=ROBOT_GROUP,
        rgba=dark,
    )
    geoms.append(_add_box(base, f"{prefix}palm", PALM_HALF, (0.0, 0.0, PALM_CENTRE_Z), mass=0.5, rgba=light))
    geoms.append(
        _add_box(base, f"{prefix}camera_housing", (0.015, 0.02, 0.012), (-0.05, 0.0, 0.03), mass=0.05, rgba=dark)
    )

    left_joint, left_pad, left_geoms = _add_finger(base, prefix, "left", 1.0)
    right_joint, right_pad, right_geoms = _add_finger(base, prefix, "right", -1.0)
    geoms += left_geoms + right_geoms
    # The fingers slide along the palm and their pads touch when fully closed: not contacts worth simulating.
    # (MuJoCo skips parent-child pairs itself, but not when the base is welded to the world.)
    pairs = [("left_finger", "right_finger"), ("base", "left_finger"), ("base", "right_finger")]
    for a, b in pairs:
        spec.add_exclude(name=f"{prefix}{a}-{b}", bodyname1=f"{prefix}{a}", bodyname2=f"{prefix}{b}")

    tcp = f"{prefix}tcp"
    base.add_site(name=tcp, pos=[0.0, 0.0, TCP_Z], size=[0.004, 0.0, 0.0], group=ROBOT_GROUP, rgba=[1, 0, 0, 0.5])
    camera = f"{prefix}wrist_cam"
    # A MuJoCo camera looks along its -z axis: rotate by pi about x so it looks along the gripper +z.
    base.add_camera(name=camera, pos=[-0.05, 0.0, 0.043], quat=[0.0, 1.0, 0.0, 0.0], fovy=70.0)

    tendon = spec.add_tendon(name=f"{prefix}opening")
    tendon.wrap_joint(left_joint, 1.0)
    tendon.wrap_joint(right_joint, 1.0)
    spec.add_equality(
        name=f"{prefix}symmetry",
        type=mujoco.mjtEq.mjEQ_JOINT,
        name1=left_joint,
        name2=right_joint,
        data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,
    )
    actuator = f"{prefix}fingers"
    act = spec.add_actuator(name=actuator, trntype=mujoco.mjtTrn.mjTRN_TENDON, target=tendon.name)
    act.set_to_position(kp=GRIP_KP)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.ctrlrange = [0.0, MAX_OPENING]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-GRIP_FORCE, GRIP_FORCE]
    return GripperHandles(
        base_body=base.name,
        finger_joints=(left_joint, right_joint),
        actuator=actuator,
        tcp_site=tcp,
        camera=camera,
        geoms=tuple(geoms),
        pad_geoms=(left_pad, right_pad),
        T_base_tcp=T_BASE_TCP,
    )


def gripper_opening(model: Any, data: Any, handles: GripperHandles) -> float:
    """Current total opening [m]: the distance between the pads' inner faces (``q_left + q_right``)."""
    mujoco = require_mujoco()
    total = 0.0
    for name in handles.finger_joints:
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if jid < 0:
            raise InvalidInputError(
                "handles.finger_joints", f"the model has no joint {name!r}", "pass this model's handles"
            )
        total += float(data.qpos[model.jnt_qposadr[jid]])
    return total


def hand_boxes_tcp(opening: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The palm, finger links and pads at total ``opening`` [m] as boxes in the TCP frame:
    centres ``(5, 3)`` and half extents ``(5, 3)`` [m] (palm, left link, left pad, right link, right pad).
    The pads' inner faces are at ``y = ±opening / 2``."""
    z_finger = PALM_Z - TCP_Z  # finger origins in the TCP frame
    centres, halves = [(0.0, 0.0, PALM_CENTRE_Z - TCP_Z)], [PALM_HALF]
    for sign in (1.0, -1.0):
        y0 = sign * opening / 2
        centres += [(0.0, y0 + sign * LINK_POS[0], z_finger + LINK_POS[1]), (0.0, y0 + sign * PAD_Y, 0.0)]
        halves += [LINK_HALF, PAD_HALF]
    return np.asarray(centres, np.float64), np.asarray(halves, np.float64)


def widest_clear_opening(model: Any, data: Any, handles: GripperHandles, place: Callable[[float], None],
                         margin: float = 0.004) -> float:  # fmt: skip
    """The widest opening [m] (in 5 mm steps, minus ``margin``) at which the fingers touch nothing
    outside the robot: the pre-grasp width for a grasp. ``place(opening)`` must put the hand at the
    grasp and set the finger joints to ``opening`` (in ``model`` / ``data``)."""
    mujoco = require_mujoco()
    ids = {int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g)) for g in handles.geoms}
    own_root = int(model.body_rootid[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, handles.base_body)])
    top = handles.open_ctrl
    for opening in np.arange(top, 0.0, -0.005):
        place(float(opening))
        mujoco.mj_forward(model, data)
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            if (g1 in ids) == (g2 in ids) or c.dist >= 0:
                continue
            other = g2 if g1 in ids else g1
            if int(model.body_rootid[model.geom_bodyid[other]]) != own_root:
                break  # a finger touches the scene at this opening
        else:
            return float(max(opening - margin, 0.0)) if opening < top else float(top)
    return 0.0


def configure_grasp_contacts(spec: Any, impratio: float = 10.0) -> None:
    """Set the world options under which grasps hold best: elliptic friction cones and a high ``impratio``.

    Optional: with MuJoCo's defaults (pyramidal cones, ``impratio`` 1) a 0.5 kg box held by the pads
    creeps ~0.2 mm in 2 s; with these options ~0.01 mm. Do not raise ``impratio`` with pyramidal cones.
    """
    mujoco = require_mujoco()
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    spec.option.impratio = impratio

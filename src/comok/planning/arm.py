"""The arm as the motion planner sees it: joint limits, forward kinematics and collision checks in a scene.

:class:`ArmScene` wraps a *scratch copy* of a world (:meth:`comok.worlds.world.World.scratch`):
planning sets joint values and teleports a held object there, never in the simulated world.

Collision rule (:meth:`ArmScene.collisions`): a contact counts when it penetrates deeper than
``tolerance`` and involves the robot (arm links or gripper) or the held object on one side and
anything else on the other, except the held object against the gripper that holds it. With
``hand_free=True`` (straight approach, insertion and placing moves, which touch on purpose) only
the arm links are checked, not the gripper or what it holds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.worlds.gripper import GripperHandles
from comok.worlds.mj import pos_mat_to_pose, require_mujoco
from comok.worlds.robot import RobotSpec
from comok.worlds.world import World

Pose = NDArray[np.float64]
Joints = NDArray[np.float64]


@dataclass(frozen=True)
class Attachment:
    """An object held by the gripper: instance ``name`` at ``T_tcp_obj`` (shape ``(4, 4)``) from the TCP.
    A deformable object (a rope) is not teleported with the hand and is left out of the checks."""

    name: str
    T_tcp_obj: Pose
    deformable: bool = False


@dataclass
class ArmScene:
    """Kinematics and collision checking of ``robot`` in a scratch copy of ``world``.

    Attributes:
        world: The world to copy (its current object poses are the obstacles).
        robot: The arm's named parts.
        gripper: The arm gripper's handles (which geoms are the hand).
        tolerance: Penetration [m] below which a contact is not a collision (resting contacts).
    """

    world: World
    robot: RobotSpec
    gripper: GripperHandles
    tolerance: float = 0.002
    _check: World = field(init=False, repr=False)

    def __post_init__(self) -> None:
        mujoco = require_mujoco()
        self._check = self.world.scratch()
        m = self._check.model
        self.qadr = self.robot.qpos_indices(m)
        self.lower, self.upper = (m.jnt_range[[m.joint(j).id for j in self.robot.arm_joints]].T).copy()
        self._tcp = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, self.robot.tcp_site))
        robot_bodies = _subtree(m, self._check.body_id(self.robot.base_body))
        hand_bodies = _subtree(m, self._check.body_id(self.gripper.base_body))
        self._robot_geoms = {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in robot_bodies}
        self._hand_geoms = {g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in hand_bodies}
        self._finger_adr = [m.jnt_qposadr[m.joint(j).id] for j in self.gripper.finger_joints]
        self.T_w_base = self._check.pose(self.robot.base_body)

    @property
    def scratch(self) -> World:
        """The scratch copy the checks run in."""
        return self._check

    @property
    def dof(self) -> int:
        return len(self.qadr)

    def within_limits(self, q: Joints) -> bool:
        return bool(np.all(q >= self.lower - 1e-9) and np.all(q <= self.upper + 1e-9))

    def current_joints(self) -> Joints:
        """The arm's joint values in ``world`` now (the simulated world, not the scratch copy)."""
        q: Joints = self.world.data.qpos[self.qadr].astype(np.float64)
        return q

    def refresh(self) -> None:
        """Copy the simulated world's current state (object poses, fingers) into the scratch copy."""
        self._check = self.world.scratch()

    def set_joints(self, q: Joints, attached: Attachment | None = None, opening: float | None = None) -> None:
        """Put the scratch arm at ``q``, the held object with it, the fingers at ``opening`` [m]; kinematics only."""
        mujoco = require_mujoco()
        m, d = self._check.model, self._check.data
        d.qpos[self.qadr] = q
        if opening is not None:
            d.qpos[self._finger_adr] = opening / 2
        mujoco.mj_kinematics(m, d)
        if attached is not None and not attached.deformable:
            # the held object follows the TCP: one more kinematics pass, not a full mj_forward
            self._check.set_pose(attached.name, self.tcp_pose_now() @ attached.T_tcp_obj, forward=False)
            mujoco.mj_kinematics(m, d)

    def tcp_pose_now(self) -> Pose:
        d = self._check.data
        return pos_mat_to_pose(d.site_xpos[self._tcp], d.site_xmat[self._tcp])

    def tcp_pose(self, q: Joints) -> Pose:
        """``T_w_tcp`` (shape ``(4, 4)``) at joint values ``q``."""
        self.set_joints(q)
        return self.tcp_pose_now()

    def collisions(
        self, q: Joints, attached: Attachment | None = None, hand_free: bool = False, opening: float | None = None
    ) -> list[tuple[str, str]]:
        """The colliding pairs ``(robot or held part, other body)`` at ``q`` (see the module docstring)."""
        mujoco = require_mujoco()
        self.set_joints(q, attached, opening)
        m, d = self._check.model, self._check.data
        mujoco.mj_collision(m, d)
        held = -1
        if attached is not None and not attached.deformable:
            held = self._check.body_id(attached.name)
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            if c.dist >= -self.tolerance:
                continue
            g1, g2 = int(c.geom[0]), int(c.geom[1])
            side1, side2 = self._side(m, g1, held, hand_free), self._side(m, g2, held, hand_free)
            if "skip" in (side1, side2) or not (side1 or side2):
                continue  # not checked, or two obstacles
            if {side1, side2} <= {"hand", "held"}:
                continue  # the fingers on each other or on what they hold
            out.append((_geom_owner(m, g1), _geom_owner(m, g2)))
        return out

    def _side(self, m: Any, g: int, held: int, hand_free: bool) -> str:
        if g in self._hand_geoms:
            return "skip" if hand_free else "hand"
        if g in self._robot_geoms:
            return "arm"
        if held >= 0 and int(m.geom_bodyid[g]) == held:
            return "skip" if hand_free else "held"
        return ""

    def valid(self, q: Joints, attached: Attachment | None = None, hand_free: bool = False) -> bool:
        """Within the joint limits and collision-free."""
        return self.within_limits(q) and not self.collisions(q, attached, hand_free)


def _subtree(m: Any, root: int) -> set[int]:
    """Body ids of ``root`` and all its descendants."""
    out = {root}
    for b in range(root + 1, m.nbody):  # mujoco orders bodies so that parents come first
        if int(m.body_parentid[b]) in out:
            out.add(b)
    return out


def _geom_owner(m: Any, g: int) -> str:
    name = m.body(int(m.geom_bodyid[g])).name
    return str(name)

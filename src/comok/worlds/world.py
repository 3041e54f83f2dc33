"""A compiled MuJoCo world with the bookkeeping the tasks need: instances, poses, contacts, sensing.

World frame: z up, the table top is the plane z = 0 (``TABLE_Z``); the robot base, when there is
one, stands at the origin; the workspace is in front of it (x > 0).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError
from comok.sensors import Camera, DepthNoise, PointCloud, points_from_depth
from comok.worlds.assets import ObjectAsset
from comok.worlds.gripper import GripperHandles
from comok.worlds.mj import pos_mat_to_pose, pose_to_pos_quat, require_mujoco
from comok.worlds.robot import PARK_QPOS, RobotSpec, add_default_robot
from comok.worlds.sensing import render_depth

Pose = NDArray[np.float64]
TABLE_Z = 0.0
TABLE_HALF = (0.6, 0.6, 0.025)  # [m] half-extents of the table top box
TABLE_CENTER = (0.45, 0.0)
TABLE = "table"
OBJECT_GROUP = 2  # geom group of task objects; 1 = robot / gripper, 0 = table and scenery
TIMESTEP = 0.002
GRIPPER_BASE = "gripper/base"  # name suffix of a gripper's base body (floating or on an arm)


@dataclass
class WorldBuilder:
    """Collects a table, objects and extras in an ``mujoco.MjSpec`` before compiling a :class:`World`."""

    spec: Any = field(default_factory=lambda: require_mujoco().MjSpec())
    assets: dict[str, ObjectAsset] = field(default_factory=dict)
    free: dict[str, bool] = field(default_factory=dict)
    robot: RobotSpec | None = None

    def __post_init__(self) -> None:
        mujoco = require_mujoco()
        self.spec.option.timestep = TIMESTEP
        self.spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
        self.spec.option.impratio = 10.0  # stiffer friction cone: less slip in grasps
        world = self.spec.worldbody
        world.add_light(pos=[0.4, 0.0, 2.0], dir=[0.0, 0.0, -1.0], diffuse=[0.8, 0.8, 0.8])
        world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[3, 3, 0.1], pos=[0, 0, -0.75],
                       rgba=[0.3, 0.3, 0.3, 1])  # fmt: skip
        table = world.add_body(name=TABLE, pos=[TABLE_CENTER[0], TABLE_CENTER[1], TABLE_Z - TABLE_HALF[2]])
        table.add_geom(name="table/top", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(TABLE_HALF),
                       rgba=[0.62, 0.5, 0.4, 1], friction=[0.8, 0.005, 0.0001])  # fmt: skip

    def add_object(self, name: str, asset: ObjectAsset, T_w_obj: Pose, *, free: bool = True) -> None:
        """Add ``asset`` as body ``name`` at ``T_w_obj`` (free-floating unless ``free=False``)."""
        if name in self.assets or name == TABLE:
            raise InvalidInputError("name", f"an object named {name!r} is already in the world", "use unique names")
        asset.add_to(self.spec.worldbody, name, T_w_obj, free=free, group=OBJECT_GROUP)
        self.assets[name] = asset
        self.free[name] = free

    def add_robot(self) -> GripperHandles:
        """Add the default arm with its gripper, its base at the world origin (on the table top,
        behind the workspace); the compiled world holds it parked at :data:`PARK_QPOS`."""
        if self.robot is not None:
            raise InvalidInputError("robot", "this world already has a robot", "add one robot per world")
        self.robot, handles = add_default_robot(self.spec)
        return handles

    def compile(self) -> World:
        """Compile the spec into a :class:`World` (forward kinematics done, an arm parked)."""
        mujoco = require_mujoco()
        model = self.spec.compile()
        data = mujoco.MjData(model)
        if self.robot is not None:
            self.robot.hold(model, data, PARK_QPOS)
        mujoco.mj_forward(model, data)
        return World(model, data, dict(self.assets), dict(self.free), self.robot)


@dataclass
class World:
    """A compiled world. ``objects`` maps instance names to their assets."""

    model: Any
    data: Any
    objects: dict[str, ObjectAsset]
    free: dict[str, bool]
    robot: RobotSpec | None = None
    _owners: list[str] | None = field(default=None, init=False, repr=False)

    def body_id(self, name: str) -> int:
        """MuJoCo body id of ``name``; raises listing the bodies."""
        mujoco = require_mujoco()
        i = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name))
        if i < 0:
            names = [self.model.body(j).name for j in range(self.model.nbody)]
            raise InvalidInputError("body", f"no body named {name!r}", f"bodies: {names}")
        return i

    def pose(self, name: str) -> Pose:
        """World pose ``(4, 4)`` of body ``name`` now."""
        i = self.body_id(name)
        return pos_mat_to_pose(self.data.xpos[i], self.data.xmat[i])

    def set_pose(self, name: str, T_w_obj: Pose, forward: bool = True) -> None:
        """Teleport body ``name`` (it must have a free joint) to ``T_w_obj`` and zero its velocity;
        ``mj_forward`` follows unless ``forward`` is False (the caller updates what it needs)."""
        mujoco = require_mujoco()
        body = self.model.body(self.body_id(name))
        joint = int(body.jntadr[0])
        if body.jntnum[0] < 1 or self.model.jnt_type[joint] != mujoco.mjtJoint.mjJNT_FREE:
            raise InvalidInputError("name", f"{name!r} is not a free body", f"free objects: {self.free_objects()}")
        qadr, vadr = self.model.jnt_qposadr[joint], self.model.jnt_dofadr[joint]
        pos, quat = pose_to_pos_quat(T_w_obj)
        self.data.qpos[qadr : qadr + 7] = np.concatenate([pos, quat])
        self.data.qvel[vadr : vadr + 6] = 0.0
        if forward:
            mujoco.mj_forward(self.model, self.data)

    def scratch(self) -> World:
        """The same model with a copy of the current state, for kinematic checks that must not
        disturb the simulation."""
        mujoco = require_mujoco()
        data = mujoco.MjData(self.model)
        data.qpos[:] = self.data.qpos
        data.mocap_pos[:] = self.data.mocap_pos
        data.mocap_quat[:] = self.data.mocap_quat
        data.ctrl[:] = self.data.ctrl
        data.eq_active[:] = self.data.eq_active
        mujoco.mj_forward(self.model, data)
        return World(self.model, data, self.objects, self.free, self.robot)

    def penetrating(self, a: str, b: str | Iterable[str], tol: float = 1e-4) -> bool:
        """True when root body ``a`` penetrates ``b`` by more than ``tol`` [m] (after ``mj_forward``)."""
        return any(self.data.contact[i].dist < -tol for i in self.contacts(a, b))

    def free_objects(self) -> list[str]:
        return [n for n, f in self.free.items() if f]

    def body_speed(self, name: str) -> tuple[float, float]:
        """(linear [m/s], angular [rad/s]) speed of body ``name``."""
        mujoco = require_mujoco()
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY, self.body_id(name), vel, 0)
        return float(np.linalg.norm(vel[3:])), float(np.linalg.norm(vel[:3]))

    def step(self, n: int = 1) -> None:
        """Advance the physics ``n`` steps of :data:`TIMESTEP`."""
        require_mujoco().mj_step(self.model, self.data, nstep=n)

    def geom_body_names(self) -> list[str]:
        """Instance name of each geom (``(ngeom,)``): its root body (the body directly under the
        world), except that an arm's gripper is an instance of its own (its base body's name, as
        the floating gripper's), not part of the arm; world geoms are named by themselves."""
        if self._owners is None:
            m = self.model
            names = []
            for g in range(m.ngeom):
                b = int(m.geom_bodyid[g])
                while b != 0 and int(m.body_parentid[b]) != 0 and not m.body(b).name.endswith(GRIPPER_BASE):
                    b = int(m.body_parentid[b])
                names.append(m.body(b).name if b != 0 else m.geom(g).name)
            self._owners = names
        return list(self._owners)

    def flex_names(self) -> list[str]:
        """Instance name of each flex (``(nflex,)``): its name up to the first ``/`` (the prefix it
        was attached with, e.g. ``"rope"``)."""
        mujoco = require_mujoco()
        names = (mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_FLEX, f) or "" for f in range(self.model.nflex))
        return [n.split("/")[0] for n in names]

    def contacts(self, a: str, b: str | Iterable[str]) -> list[int]:
        """Indices of active contacts between root body ``a`` and root body/bodies ``b``."""
        others = {b} if isinstance(b, str) else set(b)
        owners = self.geom_body_names()
        found = []
        for i in range(self.data.ncon):
            c = self.data.contact[i]
            if c.geom1 < 0 or c.geom2 < 0:  # a flex (rope) contact: it names no geom
                continue
            pair = {owners[c.geom1], owners[c.geom2]}
            if a in pair and (pair - {a}) & others:
                found.append(i)
        return found

    def lowest_point(self, name: str) -> float:
        """Lowest world z [m] of the geoms of body ``name`` (exact for primitives, via their AABBs)."""
        i = self.body_id(name)
        zs = []
        for g in range(self.model.ngeom):
            if int(self.model.body_rootid[self.model.geom_bodyid[g]]) != i:
                continue
            R = self.data.geom_xmat[g].reshape(3, 3)
            zs.append(
                self.data.geom_xpos[g][2] - _half_extent_z(int(self.model.geom_type[g]), self.model.geom_size[g], R)
            )
        return float(min(zs))

    def observe(
        self,
        cameras: Sequence[Camera],
        noise: DepthNoise | None = None,
        groups: Sequence[int] = (0, 1, 2),
        with_rgb: bool = True,
        crop: bool = True,
    ) -> PointCloud:
        """A world-frame point cloud from ray-cast depth in every camera, labelled by instance.

        Labels name the root body hit (an object's instance name, ``"table"``, the robot or
        gripper's body name); the floor is left out, and with ``crop`` so is everything outside
        :data:`WORKSPACE`.
        """
        owners = self.geom_body_names() + self.flex_names()  # hit ids: geoms, then flexes
        names = sorted({n for n in owners if n != "floor"})
        geom_label = np.array([names.index(n) if n in names else -1 for n in owners] + [-1], np.int32)
        colours = (
            np.concatenate([self.model.geom_rgba[:, :3], self.model.flex_rgba[:, :3]])
            if self.model.nflex
            else (self.model.geom_rgba[:, :3])
        )
        geom_rgb = np.concatenate([(colours * 255).astype(np.uint8), [[0, 0, 0]]])
        mask = np.zeros(6, np.uint8)
        mask[list(groups)] = 1
        cloud: PointCloud | None = None
        for k, cam in enumerate(cameras):
            depth, geomid = render_depth(self.model, self.data, cam, geomgroup=mask)
            if noise is not None:
                depth = DepthNoise(noise.std, noise.std_quadratic, noise.dropout, noise.seed + k).apply(depth)
            labels = geom_label[geomid]  # geomid -1 -> trailing -1
            depth = np.where(labels >= 0, depth, 0.0)  # drop the floor
            rgb = geom_rgb[geomid] if with_rgb else None
            part = points_from_depth(depth, cam.K, cam.T_w_cam, rgb, labels, tuple(names))
            cloud = part if cloud is None else cloud.concat(part)
        if cloud is None:
            raise InvalidInputError("cameras", "no camera given", "pass at least one Camera")
        return (cloud.crop(*WORKSPACE) if crop else cloud).compact()


def _half_extent_z(geom_type: int, size: NDArray[np.float64], R: NDArray[np.float64]) -> float:
    """Half extent along world z of a primitive with rotation ``R`` (exact for box/sphere/capsule/cylinder)."""
    mujoco = require_mujoco()
    t = mujoco.mjtGeom
    axis_z = abs(R[2, 2])
    if geom_type == t.mjGEOM_SPHERE:
        return float(size[0])
    if geom_type == t.mjGEOM_CAPSULE:
        return float(size[1] * axis_z + size[0])
    if geom_type == t.mjGEOM_CYLINDER:
        return float(size[1] * axis_z + size[0] * np.sqrt(max(0.0, 1 - axis_z**2)))
    if geom_type == t.mjGEOM_BOX:
        return float(np.abs(R[2]) @ size[:3])
    if geom_type == t.mjGEOM_ELLIPSOID:
        return float(np.sqrt(((R[2] * size[:3]) ** 2).sum()))
    raise InvalidInputError("geom", f"unsupported geom type {geom_type} for lowest_point")


WORKSPACE = ((0.10, 0.95), (-0.50, 0.50), (-0.02, 0.80))
"""Axis-aligned crop box [m] of observations: the table area in front of the robot."""


def default_cameras(width: int = 320, height: int = 240) -> list[Camera]:
    """Three fixed cameras over the workspace (front-left, front-right, front-top), 45 degree field of view.

    At 320 x 240 a cable-insertion clamp shows about 600 points and its rope about 900 (at 160 x 120:
    150 and 220, too few to see the slot's direction); ray casting the three takes about 0.16 s."""
    target = (0.52, 0.0, 0.10)
    return [
        Camera.look_at((1.10, 0.50, 0.60), target, width, height, 45.0),
        Camera.look_at((1.10, -0.50, 0.65), target, width, height, 45.0),
        Camera.look_at((1.25, 0.02, 0.95), target, width, height, 45.0),
    ]

"""Pour: grasp a mug, pour its contents into a container, put the mug back on the table (three stages).

Stage 1 (gripper): ``[pre-grasp, grasp]`` TCP frames of a physics-checked rim grasp that leaves the
pour lip free and keeps off the handle (:func:`pour_grasp`). Stage 2 (mug, keypoint =
the rim point opposite the handle, the pour lip, z along the mug axis): ``[pre-pour, pour]``. The
pour frame puts the lip :data:`POUR_HEIGHT` above the centre of the container's opening with the
mug tilted by one of :data:`POUR_TILTS` towards the lip (about the lip's y axis), at any of
:data:`POUR_YAWS` rotations about the vertical through the lip; the pre-pour frame has the same
yaw with the mug upright, lifted so its bottom clears the rim. Stage 3 (mug, keypoint = bottom
centre, z up): ``[pre-place, place]`` top-down onto free table area (z = 0, z up, the mug's scene
yaw), :data:`PLACE_STANDOFF` above first.

Definitions:
    tilt: the angle between the lip frame's z axis (the mug axis) and world up.
    pour point: the lowest point of the rim circle (through the lip, about the mug axis) at that
        instant, where the contents leave the mug: the lip itself when the mug is tilted towards
        it, as the ground truth tilts it, another rim point when a chain tilts the mug another way.
    poured: at some instant while the gripper holds the mug, the tilt is at least
        :data:`POUR_ANGLE` and the pour point is over the opening, i.e. its horizontal distance to
        the opening's centre is below the container's inner (rim) radius and it is between 0 and
        :data:`OVER_HEIGHT` above the rim plane. Past 90 degrees every point of the cavity lies
        above the pour point, so everything in the mug runs out over it. (Following the lip
        itself instead failed chains that poured every drop into the container over another rim
        point: held-out episodes 11, 13, 14 and 15 of ``benchmarks/bench_execution.py`` with the
        fourth fine-tune, all 15 drops in the container each time.)

The container is fixed to the table (it cannot slide or tip when hit). "Liquid" is
:data:`NUM_DROPS` light frictionless spheres put in the mug at scene start (geom group 3, not
seen by the default point-cloud cameras); how many end in the container is reported, not checked.
The check runs after execution, so :func:`sample` attaches a :class:`PourMonitor` to the scene
(``info["monitor"]``) that wraps ``world.step`` and records the pour while the chain runs.

Ground truth: verified grasps x pour poses (yaws x tilts) x :data:`NUM_PLACES` place positions,
keeping the combinations where neither gripper nor mug penetrates the container or the table at
the stage-2 lead-in, along the pre-pour -> pour motion, and at the stage-3 frames; when more
remain than :data:`MAX_CHAINS`, a subsample seeded by the scene seed.

Success: the mug poured (above), then :data:`SETTLE` after the executor's release it stands: the
bottom frame's z within :data:`STAND_TILT` of world up, its origin within :data:`STAND_HEIGHT` of
the table, at rest, not touching the gripper.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.errors import InvalidInputError
from comok.worlds.assets import frame_from_axes
from comok.worlds.floating import FloatingExecutor, lead_in, pose_path
from comok.worlds.mj import pos_quat_to_pose, pose_to_pos_quat, require_mujoco
from comok.worlds.objects import get_asset, num_instances
from comok.worlds.tasks.base import CheckResult, Pose, TaskScene, add_hand, check_seed
from comok.worlds.tasks.grasping import pregrasp_pose, verified_mug_grasps
from comok.worlds.world import TABLE, World, WorldBuilder

TASK = "pour"
MUG, CONTAINER, DROP = "mug", "container", "drop"
TASK_TEXT = "pour water into the container"
STAGE_TEXTS = ("grasp the mug", "pour the mug into the container", "place the mug on the table")
POUR_ANGLE = math.radians(100.0)
"""Smallest tilt (lip-frame z to world up) [rad] that counts as pouring."""
POUR_TILTS = tuple(math.radians(a) for a in (110.0, 120.0, 130.0))
"""Tilts [rad] of the ground-truth pour poses."""
POUR_YAWS = 8
"""Ground-truth pour poses per tilt: evenly spaced rotations about the vertical through the lip."""
POUR_HEIGHT = 0.04  # [m] lip above the container's rim plane in the pour pose
OVER_HEIGHT = 0.10  # [m] highest lip height above the rim plane that still counts as over the opening
PRE_POUR_CLEARANCE = 0.03  # [m] mug bottom above the pour lip height in the pre-pour pose
LIP_CLEARANCE = math.radians(60.0)  # smallest azimuth [rad] between a grasp and the lip
HANDLE_CLEARANCE = math.radians(30.0)  # ... and the handle (a finger on the handle lets the mug pivot when tilted)
PLACE_STANDOFF = 0.10  # [m] pre-place height of the bottom centre
NUM_PLACES = 3
MAX_CHAINS = 256
PATH_SAMPLES = 6  # poses checked along the pre-pour -> pour motion
SETTLE = 1.0  # [s] after release before checking that the mug stands
STAND_TILT = math.radians(15.0)
STAND_HEIGHT = 0.01  # [m]
REST_SPEED, REST_SPIN = 0.02, 0.5  # [m/s], [rad/s]
NUM_DROPS, DROP_RADIUS, DROP_MASS = 15, 0.005, 0.002  # [-], [m], [kg]
DROP_GROUP = 3
MONITOR_EVERY = 10  # physics steps between pour-monitor samples
PERTURB_SHIFT, PERTURB_TILT = 0.10, math.radians(40.0)  # [m], [rad]
PERTURB_MODES = ("shift", "tilt")


def sample(
    seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False, *, liquid: bool = True
) -> TaskScene:
    """A reproducible scene: a mug (with :data:`NUM_DROPS` drops if ``liquid``) and a fixed container
    on the table, optional floating gripper. ``info["monitor"]`` is the scene's :class:`PourMonitor`,
    sampling the world every :data:`MONITOR_EVERY` steps from then on."""
    seed = check_seed(seed)
    rng = np.random.default_rng([seed, 11])
    mug_index = int(rng.integers(num_instances("mug", split)))
    container_index = int(rng.integers(num_instances("container", split)))
    mug_xy = np.array([rng.uniform(0.40, 0.58), rng.uniform(-0.25, -0.08)])
    T_w_mug = frame_from_axes([*mug_xy, 0.0], [0, 0, 1]) @ rotation((0, 0, 1), rng.uniform(-math.pi, math.pi))
    T_w_container = translation(rng.uniform(0.45, 0.62), rng.uniform(0.14, 0.26), 0.0)
    places = [mug_xy]
    while len(places) < NUM_PLACES:  # free table area on the mug's side, apart from each other
        xy = np.array([rng.uniform(0.36, 0.62), rng.uniform(-0.30, -0.04)])
        if min(np.linalg.norm(xy - p) for p in places) > 0.10:
            places.append(xy)
    mug, container = get_asset("mug", split, mug_index), get_asset("container", split, container_index)
    builder = WorldBuilder()
    builder.add_object(MUG, mug, T_w_mug)
    builder.add_object(CONTAINER, container, T_w_container, free=False)
    drops = _add_drops(builder, mug.params, T_w_mug) if liquid else []
    handles = add_hand(builder, gripper, arm)
    world = builder.compile()
    world.step(300)  # let the mug and the drops settle
    T_w_opening = T_w_container @ container.frame("opening")[0]
    monitor = PourMonitor(world, mug.frame("rim")[0], T_w_opening, float(container.params["inner_radius"]))
    if handles is not None:  # held: touching the gripper (without one: off the table)
        monitor.held = lambda: bool(world.contacts(MUG, handles.base_body))
    else:
        monitor.held = lambda: world.lowest_point(MUG) > 0.01
    monitor.attach()
    info: dict[str, Any] = {
        "mug_index": mug_index,
        "container_index": container_index,
        "T_w_mug": world.pose(MUG),
        "T_w_container": T_w_container,
        "T_w_opening": T_w_opening,
        "opening_radius": float(container.params["inner_radius"]),
        "place_xy": np.stack(places),
        "drops": drops,
        "monitor": monitor,
    }
    manipulated = ("gripper", MUG, MUG)
    return TaskScene(
        TASK, seed, split, world, handles, TASK_TEXT, STAGE_TEXTS, manipulated, (MUG, CONTAINER, TABLE), info
    )


def _add_drops(builder: WorldBuilder, params: Any, T_w_mug: Pose) -> list[str]:
    """:data:`NUM_DROPS` sphere bodies on rings inside the mug's cavity, above its bottom; their names."""
    mujoco = require_mujoco()
    room = params["radius"] - params["wall"] - DROP_RADIUS - 0.002  # largest ring radius for a drop centre
    spots = [(0.0, 0.0)]
    for ring in (room, room / 2):
        n = max(1, int(2 * math.pi * ring / (2.2 * DROP_RADIUS)))
        spots += [(ring * math.cos(2 * math.pi * k / n), ring * math.sin(2 * math.pi * k / n)) for k in range(n)]
    names = []
    for i in range(NUM_DROPS):
        x, y = spots[i % len(spots)]
        z = params["wall"] + DROP_RADIUS * (1.2 + 2.2 * (i // len(spots)))
        name = f"{DROP}{i}"
        body = builder.spec.worldbody.add_body(name=name, pos=list((T_w_mug @ np.array([x, y, z, 1.0]))[:3]))
        body.add_freejoint(name=f"{name}/free")
        body.add_geom(name=f"{name}/g", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[DROP_RADIUS, 0, 0], mass=DROP_MASS,
                      condim=1, group=DROP_GROUP, rgba=[0.3, 0.6, 1.0, 1.0])  # fmt: skip
        names.append(name)
    return names


def tilt_of(T_w_aff: Pose) -> float:
    """Tilt [rad]: angle between the frame's z axis and world up."""
    return math.acos(float(np.clip(T_w_aff[2, 2], -1.0, 1.0)))


def pour_point(T_mug_lip: Pose, T_w_mug: Pose) -> NDArray[np.float64]:
    """The rim's lowest point ``(3,)`` [m, world]: on the circle about the mug axis (the mug
    frame's z) through the lip ``T_mug_lip``; the lip itself when the mug is upright (every rim
    point is equally low) or tilted towards it."""
    axis = T_w_mug[:3, 2]
    centre = T_w_mug[:3, :3] @ np.array([0.0, 0.0, T_mug_lip[2, 3]]) + T_w_mug[:3, 3]
    down = np.array([0.0, 0.0, -1.0]) + axis[2] * axis  # world down, projected onto the rim plane
    norm = float(np.linalg.norm(down))
    if norm < 1e-6:
        lip: NDArray[np.float64] = (T_w_mug @ T_mug_lip)[:3, 3]
        return lip
    point: NDArray[np.float64] = centre + math.hypot(T_mug_lip[0, 3], T_mug_lip[1, 3]) * down / norm
    return point


def lip_over_opening(p_w_lip: Any, T_w_opening: Pose, radius: float) -> bool:
    """The lip point ``(3,)`` [m] is over the opening: inside ``radius`` [m] of its centre
    horizontally and between 0 and :data:`OVER_HEIGHT` above the rim plane."""
    d = np.asarray(p_w_lip, dtype=np.float64) - T_w_opening[:3, 3]
    return bool(math.hypot(d[0], d[1]) < radius and 0.0 <= d[2] <= OVER_HEIGHT)


@dataclass
class PourMonitor:
    """Watches the world while it steps and records whether (and how) the mug poured.

    ``T_mug_lip`` is the lip frame in the mug frame (its rim circle gives the pour point,
    :func:`pour_point`); ``T_w_opening`` the container opening; ``radius`` its inner radius [m].
    ``held()`` says whether the mug is in the gripper now. Offsets are the pour point's.
    """

    world: World
    T_mug_lip: Pose
    T_w_opening: Pose
    radius: float
    held: Callable[[], bool] | None = None
    poured: bool = False
    pour_tilt: float = 0.0  # [rad] largest tilt while poured
    pour_offset: float = math.inf  # [m] smallest horizontal lip-to-centre distance while poured
    pour_time: float = 0.0  # [s] simulated time spent pouring (sampled)
    max_tilt_over: float = 0.0  # [rad] largest held tilt with the lip over the opening
    min_offset_tilted: float = math.inf  # [m] smallest held lip offset, tilt past POUR_ANGLE, height in band

    def attach(self) -> None:
        """Wrap ``world.step`` so the monitor samples every :data:`MONITOR_EVERY` steps."""
        step, dt = self.world.step, float(self.world.model.opt.timestep)
        pending = 0

        def monitored(n: int = 1) -> None:
            nonlocal pending
            while n > 0:
                k = min(n, MONITOR_EVERY - pending)
                step(k)
                n, pending = n - k, pending + k
                if pending == MONITOR_EVERY:
                    self.observe(pending * dt)
                    pending = 0

        self.world.step = monitored  # type: ignore[method-assign]

    def observe(self, dt: float = 0.0) -> None:
        """Sample the mug's lip now; ``dt`` [s] is the time since the last sample."""
        T_w_mug = self.world.pose(MUG)
        T_w_lip = T_w_mug @ self.T_mug_lip
        tilt = tilt_of(T_w_lip)
        p = pour_point(self.T_mug_lip, T_w_mug)
        d = p - self.T_w_opening[:3, 3]
        offset, in_band = math.hypot(d[0], d[1]), 0.0 <= d[2] <= OVER_HEIGHT
        over, tilted = lip_over_opening(p, self.T_w_opening, self.radius), tilt >= POUR_ANGLE
        if not (over or (tilted and in_band)) or (self.held is not None and not self.held()):
            return
        if over:
            self.max_tilt_over = max(self.max_tilt_over, tilt)
        if tilted:
            self.min_offset_tilted = min(self.min_offset_tilted, offset)
        if over and tilted:
            self.poured = True
            self.pour_tilt = max(self.pour_tilt, tilt)
            self.pour_offset = min(self.pour_offset, offset)
            self.pour_time += dt

    def figures(self) -> dict[str, float]:
        return {
            "pour_tilt_deg": math.degrees(self.pour_tilt),
            "pour_lip_offset_m": self.pour_offset,
            "pour_time_s": self.pour_time,
            "max_tilt_over_opening_deg": math.degrees(self.max_tilt_over),
            "min_lip_offset_tilted_m": self.min_offset_tilted,
        }


def pour_frames(T_w_opening: Pose, yaw: float, tilt: float, mug_height: float) -> Pose:
    """Stage-2 action frames ``(2, 4, 4)`` for the lip: pre-pour (upright, bottom above the pour
    height by :data:`PRE_POUR_CLEARANCE`) and pour (``tilt`` [rad] towards the lip, lip
    :data:`POUR_HEIGHT` over the opening's centre), both at ``yaw`` [rad] about world z."""
    T_w_lip = translation(*T_w_opening[:3, 3]) @ translation(0.0, 0.0, POUR_HEIGHT) @ rotation((0, 0, 1), yaw)
    T_pre = translation(0.0, 0.0, mug_height + PRE_POUR_CLEARANCE) @ T_w_lip
    return np.stack([T_pre, T_w_lip @ rotation((0, 1, 0), -tilt)])  # z tips towards -x: out over the lip


def place_frames(xy: Any, T_w_bottom: Pose) -> Pose:
    """Stage-3 action frames ``(2, 4, 4)``: pre-place :data:`PLACE_STANDOFF` above and place on the
    table at ``xy`` [m], z up, with the yaw of ``T_w_bottom``."""
    yaw = math.atan2(T_w_bottom[1, 0], T_w_bottom[0, 0])
    T_place = translation(float(xy[0]), float(xy[1]), 0.0) @ rotation((0, 0, 1), yaw)
    return np.stack([translation(0.0, 0.0, PLACE_STANDOFF) @ T_place, T_place])


def pour_grasp(T_mug_tcp: Pose, T_mug_lip: Pose) -> bool:
    """The grasp leaves the lip free and keeps off the handle: its azimuth about the mug axis is at
    least :data:`LIP_CLEARANCE` from the lip's and :data:`HANDLE_CLEARANCE` from the handle's (+x)."""
    azimuth = math.atan2(T_mug_tcp[1, 3], T_mug_tcp[0, 3])
    from_lip = math.remainder(azimuth - math.atan2(T_mug_lip[1, 3], T_mug_lip[0, 3]), 2 * math.pi)
    tol = 1e-6  # [rad] the 15 degree grid of rim grasps has azimuths on both limits
    return abs(from_lip) >= LIP_CLEARANCE - tol and abs(math.remainder(azimuth, 2 * math.pi)) >= HANDLE_CLEARANCE - tol


def ground_truth(scene: TaskScene) -> list[ActionChain]:
    """The valid set (see the module doc), at most :data:`MAX_CHAINS` chains."""
    handles = scene.require_gripper()
    info = scene.info
    mug = scene.world.objects[MUG]
    T_w_mug = info["T_w_mug"]
    T_mug_lip, T_mug_bottom = mug.frame("rim")[0], mug.frame("bottom")[0]
    T_w_lip, T_w_bottom = T_w_mug @ T_mug_lip, T_w_mug @ T_mug_bottom
    T_tcp_base = np.linalg.inv(np.asarray(handles.T_base_tcp))
    grasps = [g for g in verified_mug_grasps(scene.split, info["mug_index"])[0] if pour_grasp(g, T_mug_lip)]
    pours = [pour_frames(info["T_w_opening"], 2 * math.pi * k / POUR_YAWS, tilt, float(mug.params["height"]))
             for tilt in POUR_TILTS for k in range(POUR_YAWS)]  # fmt: skip
    places = [place_frames(xy, T_w_bottom) for xy in info["place_xy"]]
    check = _Clearance(scene.world, handles.base_body)
    valid = []
    for i, T_mug_tcp in enumerate(grasps):
        T_mug_base = T_mug_tcp @ T_tcp_base
        ok_pours = [j for j, P in enumerate(pours) if _motion_clear(check, P, T_mug_lip, T_mug_base, True)]
        ok_places = [q for q, P in enumerate(places) if _motion_clear(check, P, T_mug_bottom, T_mug_base, False)]
        valid += [(i, j, q) for j in ok_pours for q in ok_places]
    if len(valid) > MAX_CHAINS:
        keep = np.random.default_rng([scene.seed, 12]).choice(len(valid), MAX_CHAINS, replace=False)
        valid = [valid[k] for k in sorted(keep)]
    chains = []
    for i, j, q in valid:
        T_w_tcp = T_w_mug @ grasps[i]
        stage1 = Stage.gripper(STAGE_TEXTS[0], np.stack([pregrasp_pose(T_w_tcp), T_w_tcp]))
        stage2 = Stage.held(STAGE_TEXTS[1], MUG, T_w_lip, pours[j])
        stage3 = Stage.held(STAGE_TEXTS[2], MUG, T_w_bottom, places[q])
        chains.append(ActionChain((stage1, stage2, stage3)))
    return chains


class _Clearance:
    """Kinematic penetration queries of the gripper base and the mug on a scratch copy of the world
    (one kinematics + collision pass per pose, owners looked up once)."""

    def __init__(self, world: World, base: str) -> None:
        self.world = world.scratch()
        owners = self.world.geom_body_names()
        self.owner = np.array([{base: 1, MUG: 2, CONTAINER: 3, TABLE: 4}.get(n, 0) for n in owners])
        m = self.world.model
        self.qadr = [int(m.jnt_qposadr[m.body(self.world.body_id(n)).jntadr[0]]) for n in (base, MUG)]

    def collides(self, T_w_base: Pose, T_w_mug: Pose, mug_table_tol: float) -> bool:
        """Gripper base penetrates container or table, the mug penetrates the container, or the
        mug penetrates the table by more than ``mug_table_tol`` [m]."""
        mujoco = require_mujoco()
        m, d = self.world.model, self.world.data
        for adr, T in zip(self.qadr, (T_w_base, T_w_mug), strict=True):
            pos, quat = pose_to_pos_quat(T)
            d.qpos[adr : adr + 7] = np.concatenate([pos, quat])
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon == 0:
            return False
        pair = np.sort(self.owner[d.contact.geom], axis=1)
        dist = d.contact.dist
        hit = ((pair[:, 0] == 1) & (pair[:, 1] >= 3)) | ((pair[:, 0] == 2) & (pair[:, 1] == 3))
        hit &= dist < 0.0
        hit |= (pair[:, 0] == 2) & (pair[:, 1] == 4) & (dist < -mug_table_tol)
        return bool(hit.any())


def _motion_clear(check: _Clearance, T_w_aff_seq: Pose, T_mug_aff: Pose, T_mug_base: Pose, path: bool) -> bool:
    """Gripper base and mug clear of container and table (the mug may touch the table) at the
    stage's lead-in, at every frame, and with ``path`` at :data:`PATH_SAMPLES` poses along the
    straight base motion from the first to the last frame."""
    T_aff_base = np.linalg.inv(T_mug_aff) @ T_mug_base
    T_base_mug = np.linalg.inv(T_mug_base)
    T_w_base = T_w_aff_seq @ T_aff_base
    poses = [lead_in(T_w_base), *T_w_base]
    if path:
        poses += [pos_quat_to_pose(pos, quat) for pos, quat in pose_path(T_w_base[0], T_w_base[-1], PATH_SAMPLES)]
    return not any(check.collides(T, T @ T_base_mug, mug_table_tol=2e-3) for T in poses)


def check_success(scene: TaskScene, executor: FloatingExecutor | None = None) -> CheckResult:
    """Poured (from the scene's :class:`PourMonitor`), then the mug stands :data:`SETTLE` after release."""
    monitor: PourMonitor = scene.info["monitor"]
    w = scene.world
    figures = monitor.figures()
    if not monitor.poured:
        if monitor.max_tilt_over > 0.0:
            why = f"tilted at most {math.degrees(monitor.max_tilt_over):.0f} deg with the lip over the container"
        elif math.isfinite(monitor.min_offset_tilted):
            why = f"lip at least {monitor.min_offset_tilted * 100:.1f} cm off the opening's centre while tilted"
        else:
            why = "the held mug was never tilted past the pouring angle nor had its rim over the container"
        figures["drops_in_container"] = float(drops_in_container(scene))
        return CheckResult(False, f"did not pour: {why}", figures)
    w.step(int(SETTLE / w.model.opt.timestep))
    T_w_bottom = w.pose(MUG) @ w.objects[MUG].frame("bottom")[0]
    up = tilt_of(T_w_bottom)
    speed, spin = w.body_speed(MUG)
    figures |= {"stand_tilt_deg": math.degrees(up), "bottom_height_m": float(T_w_bottom[2, 3]), "speed_m_s": speed}
    figures["drops_in_container"] = float(drops_in_container(scene))
    if up > STAND_TILT or abs(T_w_bottom[2, 3]) > STAND_HEIGHT:
        return CheckResult(False, f"mug does not stand (tilt {math.degrees(up):.0f} deg, "
                           f"bottom {T_w_bottom[2, 3] * 100:.1f} cm)", figures)  # fmt: skip
    if speed > REST_SPEED or spin > REST_SPIN:
        return CheckResult(False, f"mug is not at rest ({speed:.3f} m/s, {spin:.2f} rad/s)", figures)
    if scene.gripper is not None and w.contacts(MUG, scene.gripper.base_body):
        return CheckResult(False, "mug is still touching the gripper", figures)
    return CheckResult(True, f"poured at {math.degrees(monitor.pour_tilt):.0f} deg, mug stands", figures)


def drops_in_container(scene: TaskScene) -> int:
    """How many drops are in the container now: inside its rim radius, below its rim plane."""
    T_w_opening, radius = scene.info["T_w_opening"], scene.info["opening_radius"]
    ds = [scene.world.pose(name)[:3, 3] - T_w_opening[:3, 3] for name in scene.info["drops"]]
    return sum(math.hypot(d[0], d[1]) < radius and d[2] < 0.0 for d in ds)


def perturb(chain: ActionChain, rng: np.random.Generator, mode: str | None = None) -> ActionChain:
    """A wrong chain. ``mode`` (drawn from ``rng`` if None): ``"shift"`` moves both pour frames
    :data:`PERTURB_SHIFT` sideways (the lip misses the opening); ``"tilt"`` turns the pour frame
    :data:`PERTURB_TILT` back towards upright about the lip (not past the pouring angle). Both use
    the horizontal axis about which the final frame is tilted from upright; the shift goes along
    it (either sign), so the lip's whole path while tilting stays off the opening. The grasp and
    place stages are kept."""
    if len(chain.stages) != 3:
        raise InvalidInputError("chain", f"a pour chain has 3 stages, got {chain.describe()}", "pass a pour chain")
    if mode is None:
        mode = PERTURB_MODES[int(rng.integers(len(PERTURB_MODES)))]
    if mode not in PERTURB_MODES:
        raise InvalidInputError("mode", f"unknown perturbation {mode!r}", f"use one of {PERTURB_MODES}")
    grasp, pour, place = chain.stages
    frames = np.array(pour.T_action_seq)
    axis = np.cross(frames[-1, :3, 2], [0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-9 else frames[-1, :3, 1]
    if mode == "shift":
        frames[:, :3, 3] += PERTURB_SHIFT * rng.choice([-1.0, 1.0]) * np.array([axis[0], axis[1], 0.0])
    else:  # rotating about (z x up) turns z towards world up
        frames[-1, :3, :3] = rotation(tuple(axis), PERTURB_TILT)[:3, :3] @ frames[-1, :3, :3]
    moved = Stage.held(pour.task, pour.manipulated, pour.T_affordance, frames)
    return ActionChain((grasp, moved, place), chain.score)

"""Arm motion: IK with limits, collision checks (arm and held object), RRTConnect around an
obstacle, straight moves, time parameterisation, typed failures."""

from __future__ import annotations

import numpy as np
import pytest

from comok.errors import InCollisionError, MotionError, NoPathError, UnreachableError
from comok.planning.arm import ArmScene, Attachment
from comok.planning.ik import IKConfig, IKSolver
from comok.planning.motion import (
    MotionConfig,
    densify,
    path_length,
    plan_cartesian,
    plan_free,
    segment_valid,
    time_parameterize,
)
from comok.worlds.objects import get_asset
from comok.worlds.robot import HOME_QPOS
from comok.worlds.world import WorldBuilder

mujoco = pytest.importorskip("mujoco")

WALL = (0.45, 0.0, 0.25)  # [m] centre of a thin wall between the two sides of the workspace


def pose(x: float, y: float, z: float) -> np.ndarray:
    """TCP pointing down (approach -z), fingers closing along y, as at home."""
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # as at home
    T[:3, 3] = (x, y, z)
    return T


PILLAR = ((0.45, 0.0, 0.2), (0.02, 0.02, 0.2))  # [m] centre and half-extents of a thin post


def arm_world(wall: bool = True, box: bool = False, pillar: bool = False) -> ArmScene:
    builder = WorldBuilder()
    if wall:
        body = builder.spec.worldbody.add_body(name="wall", pos=list(WALL))
        body.add_geom(name="wall/geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.15, 0.01, 0.25])
    if pillar:
        body = builder.spec.worldbody.add_body(name="pillar", pos=list(PILLAR[0]))
        body.add_geom(name="pillar/geom", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(PILLAR[1]))
    if box:
        builder.add_object("box", get_asset("box", "train", 0), _at(0.65, -0.35, 0.0))
    handles = builder.add_robot()
    world = builder.compile()
    assert world.robot is not None
    return ArmScene(world, world.robot, handles)


def _at(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture(scope="module")
def scene() -> ArmScene:
    return arm_world()


@pytest.fixture(scope="module")
def ik(scene: ArmScene) -> IKSolver:
    return IKSolver(scene.robot, scene.T_w_base)


def test_ik_reaches_targets_within_limits(scene: ArmScene, ik: IKSolver) -> None:
    rng = np.random.default_rng(0)
    for _ in range(10):
        T = pose(rng.uniform(0.3, 0.6), rng.uniform(-0.3, 0.3), rng.uniform(0.1, 0.4))
        q = ik.solve(T, np.array(HOME_QPOS))
        assert scene.within_limits(q)
        T_got = scene.tcp_pose(q)
        assert np.linalg.norm(T_got[:3, 3] - T[:3, 3]) < ik.config.position_tolerance
        assert np.allclose(T_got[:3, :3], T[:3, :3], atol=1e-2)


def test_ik_is_deterministic(ik: IKSolver) -> None:
    T = pose(0.5, 0.25, 0.2)
    a, b = ik.solve(T, np.zeros(6)), ik.solve(T, np.zeros(6))
    assert np.array_equal(a, b)


def test_unreachable_target_is_reported_as_such(ik: IKSolver) -> None:
    with pytest.raises(UnreachableError, match="unreachable") as info:
        ik.solve(pose(1.6, 0.0, 0.3), np.array(HOME_QPOS), what="far target")
    assert info.value.kind == "unreachable" and "far target" in str(info.value)
    assert isinstance(info.value, MotionError)


def test_ik_refusing_every_solution_is_a_collision(ik: IKSolver) -> None:
    with pytest.raises(InCollisionError):
        ik.solve(pose(0.45, 0.2, 0.2), np.array(HOME_QPOS), accept=lambda q: False)


def test_bad_ik_config_is_refused() -> None:
    with pytest.raises(ValueError, match=r"ik\.max_iterations"):
        IKConfig(max_iterations=0)


def test_path_goes_around_the_wall(scene: ArmScene, ik: IKSolver) -> None:
    q_left = ik.solve(pose(0.45, 0.25, 0.15), np.array(HOME_QPOS), accept=scene.valid)
    q_right = ik.solve(pose(0.45, -0.25, 0.15), np.array(HOME_QPOS), accept=scene.valid)
    cfg = MotionConfig()
    assert not segment_valid(scene, q_left, q_right, None, cfg.check_step)  # the wall is in the way
    path = plan_free(scene, q_left, q_right, config=cfg)
    assert np.allclose(path[0], q_left) and np.allclose(path[-1], q_right)
    for q in densify(path, cfg.check_step):
        assert scene.valid(q), scene.collisions(q)
    assert path_length(path) >= float(np.linalg.norm(q_right - q_left))


def test_colliding_goal_and_no_path_are_typed(scene: ArmScene, ik: IKSolver) -> None:
    q_ok = ik.solve(pose(0.45, 0.25, 0.15), np.array(HOME_QPOS), accept=scene.valid)
    q_wall = ik.solve(pose(WALL[0], WALL[1], 0.3), np.array(HOME_QPOS))  # the hand inside the wall
    assert scene.collisions(q_wall)
    with pytest.raises(InCollisionError, match="goal"):
        plan_free(scene, q_ok, q_wall)
    q_right = ik.solve(pose(0.45, -0.25, 0.15), np.array(HOME_QPOS), accept=scene.valid)
    with pytest.raises(NoPathError):  # no time to go around
        plan_free(scene, q_ok, q_right, config=MotionConfig(plan_time=1e-6))


def test_held_object_is_collision_checked() -> None:
    scene = arm_world(wall=False, box=True, pillar=True)
    ik = IKSolver(scene.robot, scene.T_w_base)
    # the hand 12 cm beside the post; the held box 12 cm further along the TCP y (world y), in the post
    q = ik.solve(pose(PILLAR[0][0], -0.12, 0.30), np.array(HOME_QPOS))
    held = Attachment("box", _at(0.0, 0.12, 0.0))
    assert scene.collisions(q) == []
    hits = scene.collisions(q, held)
    assert hits and any("box" in pair for pair in hits)


def test_straight_move_keeps_the_tcp_on_the_line(scene: ArmScene, ik: IKSolver) -> None:
    start, goal = pose(0.5, 0.25, 0.25), pose(0.5, 0.25, 0.10)
    q0 = ik.solve(start, np.array(HOME_QPOS))
    path = plan_cartesian(scene, ik, q0, goal)
    assert len(path) > 10
    for q in path:
        p = scene.tcp_pose(q)[:3, 3]
        assert abs(p[0] - 0.5) < 2e-3 and abs(p[1] - 0.25) < 2e-3
    assert np.linalg.norm(scene.tcp_pose(path[-1])[:3, 3] - goal[:3, 3]) < 1e-3


def test_time_parameterisation_respects_limits() -> None:
    path = np.array([[0.0] * 6, [0.6, -0.3, 0.2, 0.0, 0.1, 0.0], [1.0, 0.0, 0.5, -0.2, 0.0, 0.3]])
    dt, vmax, amax = 0.002, 1.0, 3.0
    q = time_parameterize(path, vmax, amax, dt)
    assert np.allclose(q[-1], path[-1])
    v = np.diff(np.vstack([path[:1], q]), axis=0) / dt
    assert np.abs(v).max() <= vmax * 1.05
    a = np.diff(v, axis=0) / dt
    assert np.percentile(np.abs(a), 99) <= amax * 1.2
    assert time_parameterize(path[:1], vmax, amax, dt).shape == (1, 6)

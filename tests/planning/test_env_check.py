"""The environment check on synthetic labelled clouds: a ring (a mug's handle) threaded onto a
stick, off the stick's axis, swept through a wall between two clear frames; a rope end put down
into a clamp's slot, along it and across it; interpolation, thinning, ordering, the support
surface and unlabelled clouds."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import random_se3, so3_log
from comok.planning.env_check import (
    EnvCheckConfig,
    env_overlaps,
    env_tier,
    free_end_line,
    interpolate,
    rank_by_env_check,
    stage_poses,
    voxel_thin,
)
from comok.planning.ordering import order_candidates
from comok.sensors import PointCloud

NAMES = ("ring", "stick", "wall", "table")
RING_RADIUS = 0.02  # [m]
STICK_RADIUS = 0.006  # [m]


def scene() -> PointCloud:
    """A ring of radius 2 cm in the x-z plane at (0.3, -0.2, 0.2) (its axis along y); a stick of
    radius 6 mm along y at x = 0.5, z = 0.2, from y = 0 to 0.15; a wall x in [0.38, 0.42] between
    them; a table plane at z = 0."""
    a = np.linspace(0, 2 * math.pi, 72, endpoint=False)
    ring = np.stack([0.3 + RING_RADIUS * np.cos(a), np.full_like(a, -0.2), 0.2 + RING_RADIUS * np.sin(a)], 1)
    y = np.linspace(0.0, 0.15, 60)
    b = np.linspace(0, 2 * math.pi, 12, endpoint=False)
    yy, bb = np.meshgrid(y, b, indexing="ij")
    stick = np.stack([0.5 + STICK_RADIUS * np.cos(bb), yy, 0.2 + STICK_RADIUS * np.sin(bb)], -1).reshape(-1, 3)
    g = np.linspace(0.0, 0.3, 31)
    wy, wz = np.meshgrid(g - 0.25, g + 0.05, indexing="ij")
    wall = np.concatenate([np.stack([np.full(wy.size, x), wy.ravel(), wz.ravel()], 1) for x in (0.38, 0.42)])
    t = np.linspace(0.0, 0.8, 41)
    table = np.stack(np.meshgrid(t, t - 0.4, indexing="ij"), -1).reshape(-1, 2)
    table = np.concatenate([table, np.zeros((len(table), 1))], 1)
    parts = [ring, stick, wall, table]
    instance = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    return PointCloud(np.concatenate(parts).astype(np.float32), instance, NAMES)


def thread(offset: tuple[float, float] = (0.0, 0.0), deformable: bool = False) -> ActionChain:
    """Grasp the ring, then move its centre from 2 cm outside the stick's tip (y = -0.02) onto the
    stick (y = 0.05), its centre ``offset`` (x, z) [m] off the stick's axis."""
    grasp = Stage.gripper("grasp the ring", np.stack([translation(0.3, -0.2, 0.3), translation(0.3, -0.2, 0.22)]))
    dx, dz = offset
    frames = np.stack([translation(0.5 + dx, y, 0.2 + dz) for y in (-0.02, 0.0, 0.05)])
    hang = Stage.held("hang the ring on the stick", "ring", translation(0.3, -0.2, 0.2), frames, deformable=deformable)
    return ActionChain((grasp, hang))


def move(frames: list[np.ndarray]) -> ActionChain:
    """Grasp the ring, then move its centre through ``frames``."""
    grasp = Stage.gripper("grasp the ring", np.stack([translation(0.3, -0.2, 0.3), translation(0.3, -0.2, 0.22)]))
    return ActionChain((grasp, Stage.held("move the ring", "ring", translation(0.3, -0.2, 0.2), np.stack(frames))))


ENV = (None, "stick")


def tight(chains: list[ActionChain], cloud: PointCloud, env: tuple[str | None, ...] = ENV) -> list[int]:
    """The overlaps at the check's margin (without the room to spare)."""
    return [n for n, _ in env_overlaps(chains, cloud, env)]


def test_threaded_on_the_axis_is_clear_and_off_it_overlaps() -> None:
    cloud = scene()
    centred, grazing, through = thread(), thread((0.0, 0.012)), thread((0.0, RING_RADIUS))
    overlaps = tight([centred, grazing, through], cloud)
    assert overlaps[0] == 0
    assert 0 < overlaps[1] < overlaps[2]  # centre 12 mm off: the bar 2 mm from the stick; 20 mm: through it


def test_ranking_moves_overlapping_candidates_behind_least_first_and_keeps_order_among_clear() -> None:
    cloud = scene()
    through, clear_a, grazing, clear_b = thread((0.0, RING_RADIUS)), thread(), thread((0.0, 0.012)), thread((0.001, 0))
    ordered, overlap = rank_by_env_check([through, clear_a, grazing, clear_b], cloud, ENV)
    assert ordered[:2] == [clear_a, clear_b]
    assert ordered[2:] == [grazing, through]
    assert overlap[:2] == [(0, 0), (0, 0)] and 0 < overlap[2][0] < overlap[3][0]


def test_clear_with_room_to_spare_goes_first() -> None:
    """Centre 7 mm off the axis: the bar 7 mm from the stick, clear at 5 mm but not at 8 mm."""
    cloud = scene()
    near, centred = thread((0.0, 0.007)), thread()
    ordered, overlap = rank_by_env_check([near, centred], cloud, ENV)
    assert ordered == [centred, near]
    assert overlap[0] == (0, 0) and overlap[1][0] == 0 and overlap[1][1] > 0
    assert [env_tier(o, EnvCheckConfig()) for o in overlap] == [(0, 0), (0, 1)]


def test_max_points_tolerates_a_few_points_and_keeps_their_order() -> None:
    cloud = scene()
    grazing, centred = thread((0.0, 0.012)), thread()
    n = max(env_overlaps([grazing], cloud, ENV)[0])
    ordered, _ = rank_by_env_check([grazing, centred], cloud, ENV, EnvCheckConfig(max_points=n))
    assert ordered == [grazing, centred]


def test_the_move_between_two_clear_frames_is_swept() -> None:
    """Both frames are clear of the wall, the straight move between them crosses it."""
    cloud = scene()
    across = move([translation(0.3, -0.1, 0.2), translation(0.5, -0.1, 0.2)])
    assert tight([across], cloud, (None, "wall"))[0] > 0
    beside = move([translation(0.3, -0.1, 0.2), translation(0.3, 0.05, 0.2)])
    assert tight([beside], cloud, (None, "wall"))[0] == 0


def test_poses_are_close_enough_for_the_margin() -> None:
    cloud = scene()
    ring = cloud.points[cloud.mask("ring")].astype(np.float64)
    cfg = EnvCheckConfig(step=0.004, max_poses=200)
    turned = translation(0.5, -0.1, 0.3) @ rotation((0, 0, 1), 1.0)
    poses = stage_poses(move([translation(0.3, -0.2, 0.2), turned]).stages[1], ring, cfg)
    moved = [ring @ M[:3, :3].T + M[:3, 3] for M in poses]
    travel = [np.linalg.norm(b - a, axis=1).max() for a, b in itertools.pairwise(moved)]
    assert max(travel) <= cfg.step + 1e-9
    assert np.allclose(poses[0], translation(0.0, 0.0, 0.0))  # the first frame is the scene pose itself


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 9))
def test_interpolate_ends_at_the_target_with_even_rigid_steps(seed: int, n: int) -> None:
    T0, T1 = random_se3(2, translation_std=0.3, seed=seed)
    path = interpolate(T0, T1, n)
    assert path.shape == (n, 4, 4)
    assert np.allclose(path[-1], T1, atol=1e-9)
    R = path[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    full = np.linalg.norm(so3_log(T0[:3, :3].T @ T1[:3, :3]))
    steps = [np.linalg.norm(so3_log(a[:3, :3].T @ b[:3, :3])) for a, b in itertools.pairwise([T0, *path])]
    assert np.allclose(steps, full / n, atol=1e-6)  # the geodesic, evenly
    assert np.allclose(np.diff(np.concatenate([T0[None, :3, 3], path[:, :3, 3]]), axis=0), (T1[:3, 3] - T0[:3, 3]) / n)


def clamp_scene(rope_reach: float = 0.04) -> PointCloud:
    """A rope lying along x on the table from x = 0.1 to 0.2 + ``rope_reach`` (radius 4 mm, its top
    surface seen) and a clamp at (0.5, 0.2): two jaws (top faces and inner faces seen) 12 mm apart
    along x, 5 cm long, 3 cm high, on a base whose top (the slot floor) is at z = 0.01; a table at z = 0."""
    x = np.linspace(0.1, 0.2 + rope_reach, 80)
    a = np.linspace(0.3, math.pi - 0.3, 7)
    xx, aa = np.meshgrid(x, a, indexing="ij")
    rope = np.stack([xx, -0.2 + 0.004 * np.cos(aa), 0.004 + 0.004 * np.sin(aa)], -1).reshape(-1, 3)
    g = np.linspace(-0.025, 0.025, 26)
    parts = [rope]
    for side in (-1, 1):
        yy = np.linspace(0.006, 0.02, 8)
        top = np.stack(np.meshgrid(g, yy, indexing="ij"), -1).reshape(-1, 2)
        parts.append(np.column_stack([0.5 + top[:, 0], 0.2 + side * top[:, 1], np.full(len(top), 0.04)]))
        zz = np.linspace(0.01, 0.04, 16)
        face = np.stack(np.meshgrid(g, zz, indexing="ij"), -1).reshape(-1, 2)
        parts.append(np.column_stack([0.5 + face[:, 0], np.full(len(face), 0.2 + side * 0.006), face[:, 1]]))
    floor = np.stack(np.meshgrid(g, np.linspace(-0.005, 0.005, 5), indexing="ij"), -1).reshape(-1, 2)
    parts.append(np.column_stack([0.5 + floor[:, 0], 0.2 + floor[:, 1], np.full(len(floor), 0.01)]))
    t = np.linspace(0.0, 0.8, 41)
    table = np.stack(np.meshgrid(t, t - 0.4, indexing="ij"), -1).reshape(-1, 2)
    table = np.column_stack([table, np.zeros(len(table))])
    clamp = np.concatenate(parts[1:])
    instance = np.concatenate([np.zeros(len(rope), int), np.ones(len(clamp), int), np.full(len(table), 2)])
    return PointCloud(np.concatenate([rope, clamp, table]).astype(np.float32), instance, ("rope", "clamp", "table"))


def insert(yaw: float, dz: float = 0.0) -> ActionChain:
    """Grasp the rope at x = 0.2, then put that patch (x along the rope) just outside the clamp's
    -x end, 5 mm above the slot floor, turned ``yaw`` [rad] from the slot's axis, coming down from 6 cm above."""
    grasp = Stage.gripper("grasp the cable", np.stack([translation(0.2, -0.2, 0.1), translation(0.2, -0.2, 0.02)]))
    T_insert = translation(0.47, 0.2, 0.015 + dz) @ rotation((0, 0, 1), yaw)
    frames = np.stack([translation(0.0, 0.0, 0.06) @ T_insert, T_insert])
    stage = Stage.held("insert the cable", "rope", translation(0.2, -0.2, 0.004), frames, deformable=True)
    return ActionChain((grasp, stage))


def test_a_rope_end_along_the_slot_is_clear_and_turned_across_it_is_not() -> None:
    cloud = clamp_scene()
    env = (None, "clamp")
    along, reversed_, turned, low = insert(0.0), insert(math.pi), insert(math.radians(40)), insert(0.0, dz=-0.004)
    overlaps = tight([along, reversed_, turned, low], cloud, env)
    assert overlaps[0] == 0
    assert overlaps[1] == 0  # pointing away from the clamp: the free end stays outside it
    assert overlaps[2] > 0  # the free end comes down on a jaw
    assert overlaps[3] > 0  # pressed into the slot floor


def test_a_rope_free_end_is_as_long_as_the_observed_rope_reaches() -> None:
    short, long = clamp_scene(rope_reach=0.015), clamp_scene(rope_reach=0.2)
    stage = insert(0.0).stages[1]
    cfg = EnvCheckConfig()
    for cloud, length in ((short, 0.015), (long, cfg.free_end[1])):
        rope = cloud.points[cloud.mask("rope")].astype(np.float64)
        line = free_end_line(stage, rope, cfg)
        assert np.allclose(line[0], stage.T_affordance[:3, 3])
        assert np.linalg.norm(line[-1] - line[0]) == pytest.approx(length, abs=1e-3)
        assert np.allclose(line[:, 1:], stage.T_affordance[1:3, 3], atol=1e-9)  # along the keypoint's +x


def test_support_and_unlabelled_clouds_are_not_checked() -> None:
    cloud = scene()
    through = thread((0.0, RING_RADIUS))
    on_table = move([translation(0.3, -0.2, 0.1), translation(0.3, -0.2, 0.02)])  # the ring's bottom onto the table
    assert env_overlaps([on_table], cloud, (None, "table")) == [(0, 0)]
    bare = PointCloud(cloud.points)
    assert env_overlaps([through], bare, ENV) == [(0, 0)]
    assert env_overlaps([through], cloud, (None, None)) == [(0, 0)]
    assert env_overlaps([through], cloud, (None,)) == [(0, 0)]  # fewer env entries than stages


def test_order_candidates_runs_the_env_check_unless_off() -> None:
    cloud = scene()
    through, centred = thread((0.0, RING_RADIUS)), thread()
    on = order_candidates([through, centred], cloud, ENV, grasp_check=False, place_check=False)
    assert on.chains == [centred, through] and on.overlap is not None and on.overlap[0] == (0, 0)
    assert on.tiers == [(0, 0, 0), (0, on.overlap[1][0], 1)] and on.overlap[1][0] > 0
    off = order_candidates([through, centred], cloud, ENV, grasp_check=False, place_check=False, env_check=False)
    assert off.chains == [through, centred] and off.overlap is None and off.tiers == [(0, 0, 0), (0, 0, 0)]


@pytest.mark.parametrize(
    "kwargs",
    [{"margin": 0.0}, {"margin": 0.1}, {"step": -1.0}, {"max_points": -1}, {"max_poses": 0}, {"max_points": 1.5}],
)
def test_config_rejects_bad_values(kwargs: dict[str, float]) -> None:
    with pytest.raises(InvalidInputError):
        EnvCheckConfig(**kwargs)  # type: ignore[arg-type]


def test_voxel_thin_keeps_one_point_per_cube_in_order() -> None:
    pts = np.array([[0.0001, 0.0, 0.0], [0.001, 0.001, 0.001], [0.003, 0.0, 0.0], [0.0002, 0.0002, 0.0]])
    assert np.array_equal(voxel_thin(pts, 0.0025), pts[[0, 2]])
    assert voxel_thin(np.zeros((0, 3)), 0.0025).shape == (0, 3)


def test_counts_do_not_grow_with_the_sensor_density() -> None:
    """The same scene sampled four times as densely (each point repeated with 0.2 mm jitter): raw
    counts would grow fourfold, counts of occupied cubes grow by less than half that."""
    cloud = scene()
    rng = np.random.default_rng(0)
    dense = PointCloud(
        np.concatenate([cloud.points + rng.normal(0, 2e-4, cloud.points.shape) for _ in range(4)]).astype(np.float32),
        np.tile(cloud.instance, 4),
        cloud.names,
    )
    through = thread((0.0, RING_RADIUS))
    sparse_n, dense_n = tight([through], cloud)[0], tight([through], dense)[0]
    assert 0 < sparse_n <= dense_n < 2 * sparse_n


def test_order_candidates_reads_the_labels_of_the_labelled_cloud_when_given() -> None:
    """An unlabelled cloud for the grasp check, the grounded regions for the env check."""
    cloud = scene()
    bare = PointCloud(cloud.points)
    through, centred = thread((0.0, RING_RADIUS)), thread()
    unchecked = order_candidates([through, centred], bare, ENV, grasp_check=False, place_check=False)
    assert unchecked.chains == [through, centred]
    checked = order_candidates([through, centred], bare, ENV, grasp_check=False, place_check=False, labelled=cloud)
    assert checked.chains == [centred, through]

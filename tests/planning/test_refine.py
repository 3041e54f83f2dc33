"""Refinement of candidates on the cloud: the batched clearance equals the grasp check's, grasps move
to the nearest clear grasp (a shift, a turn), placements are levelled, settled and moved off
obstacles, and what is not a grasp or a placement is left alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import so3_exp
from comok.planning.grasp_check import GraspCheckConfig, check_grasp, clearance_batch, grasp_clearance
from comok.planning.refine import (
    SUPPORT,
    RefineConfig,
    grasp_offsets,
    refine_candidates,
    refine_grasp,
    refine_gripper_stage,
    refine_placement,
    resting_axes,
    thinned,
    turn_upright,
)
from comok.sensors import PointCloud

from .clouds import box_surface

RNG = np.random.default_rng(0)


def _box_surface(half: tuple[float, float, float], centre: tuple[float, float, float], n: int = 3000) -> np.ndarray:
    return box_surface(half, centre, n, RNG)


def _table(step: float = 0.005, half: float = 0.2) -> np.ndarray:
    g = np.arange(-half, half, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


def _top_down(x: float, y: float, z: float, closing: str = "y") -> np.ndarray:
    """TCP pose approaching straight down, the fingers closing along world ``closing``."""
    T = np.eye(4)
    T[:3, :3] = np.diag([-1.0, 1.0, -1.0]) if closing == "y" else np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]])
    T[:3, 3] = (x, y, z)
    return T


WALL = _box_surface((0.03, 0.002, 0.03), (0.0, 0.0, 0.03))  # a 4 mm wall, 6 cm long and tall
SCENE = np.concatenate([WALL, _table()])


def test_batched_clearance_equals_the_grasp_check() -> None:
    rng = np.random.default_rng(1)
    poses = []
    for k in range(60):
        T = _top_down(*rng.uniform((-0.03, -0.06, 0.01), (0.03, 0.06, 0.08)), closing="xy"[k % 2])
        if k % 3 == 0:  # a third of them tilted about a random axis
            axis = rng.normal(size=3)
            T[:3, :3] = Stage.gripper("g", T[None]).T_action_seq[0, :3, :3] @ so3_exp(
                axis / np.linalg.norm(axis) * rng.uniform(0.1, 0.8)
            )
        poses.append(T)
    batched = clearance_batch(SCENE, np.stack(poses))
    single = [_check_ladder(SCENE, T, GraspCheckConfig()) for T in poses]
    assert batched.tolist() == single
    assert len(set(single)) > 2  # the poses span several tiers, clear and not
    tolerant = GraspCheckConfig(max_collisions=5)  # counted collisions, not only the nearest point
    assert clearance_batch(SCENE, np.stack(poses), tolerant).tolist() == [
        _check_ladder(SCENE, T, tolerant) for T in poses
    ]
    assert clearance_batch(np.zeros((0, 3)), np.stack(poses)).tolist() == [-math.inf] * 60


def _check_ladder(points: np.ndarray, T: np.ndarray, cfg: GraspCheckConfig) -> float:
    """The clearance from the single-grasp check, margin by margin (the reference)."""
    return next((m for m in cfg.margins if check_grasp(points, T, cfg, m).clear), -math.inf)


def test_offsets_start_at_the_grasp_itself_and_grow() -> None:
    cfg = RefineConfig()
    offsets = grasp_offsets(cfg)
    assert len(offsets) == len(cfg.yaws_deg) * len(cfg.depths) * 13  # 13 shifts: -15 .. 15 mm by 2.5
    np.testing.assert_allclose(offsets[0], np.eye(4))
    angle = np.arctan2(offsets[:, 1, 0], offsets[:, 0, 0])
    cost = np.linalg.norm(offsets[:, :3, 3], axis=1) + cfg.yaw_cost * np.abs(angle)
    assert np.all(np.diff(cost) >= -1e-12)


def test_a_pad_on_the_wall_moves_to_straddle_it() -> None:
    T = _top_down(0.0, 0.047, 0.045)  # the left pad (4 mm thick) lands on the wall
    assert not check_grasp(SCENE, T).clear
    T_new, clearance = refine_grasp(SCENE, T)
    assert clearance > -math.inf and check_grasp(SCENE, T_new).clear
    shift = T_new[:3, 3] - T[:3, 3]
    assert 0.0 < np.linalg.norm(shift) <= 0.015 + 0.012 + 1e-9
    np.testing.assert_allclose(T_new[:3, 2], T[:3, 2], atol=1e-12)  # the approach is kept


def test_a_clear_grasp_is_kept_and_nothing_to_grasp_is_kept() -> None:
    T = _top_down(0.0, 0.0, 0.045)
    assert grasp_clearance(SCENE, T) == GraspCheckConfig().margins[0]
    T_new, _ = refine_grasp(SCENE, T)
    np.testing.assert_array_equal(T_new, T)
    air = _top_down(0.15, 0.15, 0.2)
    T_air, clearance = refine_grasp(SCENE, air)
    assert clearance == -math.inf
    np.testing.assert_array_equal(T_air, air)


def test_a_grasp_across_a_long_box_turns_to_its_short_side() -> None:
    box = np.concatenate([_box_surface((0.06, 0.025, 0.03), (0.0, 0.0, 0.03)), _table()])
    T = _top_down(0.0, 0.0, 0.04, closing="x")  # 12 cm across: wider than the hand opens
    assert not check_grasp(box, T).clear
    T_new, clearance = refine_grasp(box, T)
    assert check_grasp(box, T_new).clear and clearance >= 0.0
    assert abs(T_new[:3, 1] @ np.array([0.0, 1.0, 0.0])) > 0.99  # now closing along the 5 cm side


def _rz(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def _tilt(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def test_turning_upright_makes_a_slightly_tilted_axis_vertical_and_leaves_a_flipped_one() -> None:
    seq = np.stack([np.eye(4), np.eye(4)])
    seq[:, :3, :3] = _rz(30.0) @ _tilt(10.0)
    seq[0, 2, 3], seq[1, :3, 3] = 0.1, (0.4, 0.1, 0.02)
    out = turn_upright(seq, seq[-1, :3, 2], 45.0)
    np.testing.assert_allclose(out[-1, :3, 2], (0.0, 0.0, 1.0), atol=1e-12)
    np.testing.assert_allclose(out[-1, :3, 3], seq[-1, :3, 3], atol=1e-12)  # turned about the last origin
    for T in out:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    # the relative motion between the frames is kept
    np.testing.assert_allclose(np.linalg.inv(out[1]) @ out[0], np.linalg.inv(seq[1]) @ seq[0], atol=1e-12)
    flipped = seq.copy()
    flipped[:, :3, :3] = _tilt(170.0)
    np.testing.assert_array_equal(turn_upright(flipped, flipped[-1, :3, 2], 45.0), flipped)


def test_resting_axes_are_up_down_and_the_footprint_sides() -> None:
    box = _box_surface((0.06, 0.025, 0.03), (0.0, 0.0, 0.03))
    box[:, :2] = box[:, :2] @ _rz(20.0)[:2, :2].T  # turned 20 deg on the table
    axes = resting_axes(box)
    np.testing.assert_allclose(axes[:2], [(0, 0, 1.0), (0, 0, -1.0)])
    long_side = _rz(20.0)[:, 0]
    assert max(abs(axes[2:] @ long_side)) > 0.999
    np.testing.assert_allclose(np.linalg.norm(axes, axis=1), 1.0)


def _placement(target_xy: tuple[float, float], z: float = 0.03, tilt: float = 0.0) -> Stage:
    """A stage that puts the object's bottom frame (at the origin, on the table) down at ``target_xy``."""
    place = np.eye(4)
    place[:3, :3] = _tilt(tilt)
    place[:3, 3] = (*target_xy, z)
    pre = place.copy()
    pre[2, 3] += 0.1
    return Stage.held("stand the box on the table", "box", np.eye(4), np.stack([pre, place]))


OBJECT = _box_surface((0.02, 0.02, 0.04), (0.0, 0.0, 0.04), 800)  # its bottom face on the table


def test_a_box_placed_tilted_off_its_faces_is_turned_onto_the_nearest() -> None:
    box = _box_surface((0.05, 0.025, 0.02), (0.0, 0.0, 0.02), 1500)
    # the keypoint's frame 30 deg off the box's side: placed upright, the box would stand on an edge
    aff = np.eye(4)
    aff[:3, :3] = _tilt(-60.0)
    stage = Stage.held("stand the box", "box", aff, np.stack([np.eye(4)]))
    out = refine_placement(stage, box, np.zeros((0, 3)), 0.0)
    R = out.object_motion()[-1][:3, :3]
    # unrefined, the box's +y axis would end 30 deg from up, its up axis 60 deg: it now stands on its -y side
    assert max((R @ a)[2] for a in resting_axes(box)) > 1 - 1e-12
    assert (R @ np.array([0.0, 1.0, 0.0]))[2] > np.cos(np.radians(1.0))  # the footprint's axes are the box's to < 1 deg


def test_a_placement_is_settled_levelled_and_moved_off_an_obstacle() -> None:
    obstacle = _box_surface((0.03, 0.03, 0.05), (0.3, 0.0, 0.05), 800)
    stage = _placement((0.3, 0.0), z=0.03, tilt=8.0)  # on the obstacle, 3 cm up, tilted
    out = refine_placement(stage, OBJECT, obstacle, 0.0)
    M = out.object_motion()[-1]
    moved = OBJECT @ M[:3, :3].T + M[:3, 3]
    assert moved[:, 2].min() == pytest.approx(0.0, abs=1e-9)  # resting on the support
    np.testing.assert_allclose(M[:3, 2], (0.0, 0.0, 1.0), atol=1e-9)
    gaps = np.linalg.norm(moved[:, None, :2] - obstacle[None, :, :2], axis=-1)
    assert gaps.min() >= RefineConfig().place_clearance
    assert np.linalg.norm(out.T_action_seq[-1, :2, 3] - (0.3, 0.0)) <= RefineConfig().place_reach + 1e-9
    free = refine_placement(_placement((0.0, 0.3), z=0.0), OBJECT, obstacle, 0.0)  # nothing to correct
    np.testing.assert_allclose(free.T_action_seq, _placement((0.0, 0.3), z=0.0).T_action_seq, atol=1e-9)


def _cloud() -> PointCloud:
    obstacle = _box_surface((0.03, 0.03, 0.05), (0.3, 0.0, 0.05), 800)
    points = np.concatenate([OBJECT, obstacle, _table(0.01, 0.5)])
    instance = np.concatenate([np.zeros(len(OBJECT)), np.ones(len(obstacle)), np.full(10000, 2)]).astype(np.int32)
    return PointCloud(points, instance, ("box", "obstacle0", "table"))


def test_candidates_keep_order_and_scores_and_only_placements_on_the_table_move() -> None:
    cloud = _cloud()
    grasp = Stage.gripper("grasp the box", np.stack([_top_down(0.0, 0.0, 0.12), _top_down(0.0, 0.047, 0.06)]))
    chains = [ActionChain((grasp, _placement((0.3, 0.0))), score=s) for s in (2.0, 1.0)]
    out = refine_candidates(chains, cloud, [None, "table"])
    assert [c.score for c in out] == [2.0, 1.0]
    assert not np.allclose(out[0].stages[1].T_action_seq, chains[0].stages[1].T_action_seq)
    # the grasp moved with its approach frame by one correction
    delta = out[0].stages[0].T_action_seq @ np.linalg.inv(grasp.T_action_seq)
    np.testing.assert_allclose(delta[0], delta[1], atol=1e-12)
    on_a_rack = refine_candidates(chains, cloud, [None, "rack"], RefineConfig(grasp=False))
    assert on_a_rack[0] is chains[0]  # nothing to refine: the chain itself


def test_a_refined_grasp_moves_its_approach_and_a_rope_grasp_is_left_alone() -> None:
    cloud = _cloud()
    T_pad_on_wall = _top_down(0.0, 0.03, 0.06)  # the -y pad lands on the box
    assert not check_grasp(cloud.points, T_pad_on_wall).clear
    grasp = Stage.gripper("grasp the box", np.stack([T_pad_on_wall @ _lift(0.06), T_pad_on_wall]))
    out = refine_candidates([ActionChain((grasp,))], cloud, [None])[0]
    T_new = out.stages[0].T_action_seq
    assert check_grasp(cloud.points, T_new[-1]).clear
    delta = T_new @ np.linalg.inv(grasp.T_action_seq)  # the approach moved with the grasp by one correction
    assert not np.allclose(delta[1], np.eye(4))
    np.testing.assert_allclose(delta[0], delta[1], atol=1e-12)
    rope = Stage.held("insert the cable", "box", np.eye(4), np.stack([np.eye(4)]), deformable=True)
    chain = ActionChain((grasp, rope))
    assert refine_candidates([chain], cloud, [None, "clamp"])[0] is chain


def _lift(dz: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = -dz  # back along the approach (the TCP's -z)
    return T


def test_a_grasp_the_full_cloud_finds_worse_is_not_taken() -> None:
    T = _top_down(0.0, 0.047, 0.045)
    T_new, _ = refine_grasp(SCENE, T)
    # a blob the thinned cloud missed, where the refined grasp's palm would be
    blob = RNG.normal(T_new[:3, 3] - 0.067 * T_new[:3, 2], 0.002, (50, 3))
    stage = Stage.gripper("grasp", T[None])
    assert refine_gripper_stage(stage, SCENE, full_w=np.concatenate([SCENE, blob])) is stage
    assert refine_gripper_stage(stage, SCENE) is not stage


def test_a_dense_cloud_is_thinned_as_the_policy_input_and_a_small_one_kept() -> None:
    from comok.policy.observation import SUPPORT as POLICY_SUPPORT

    cloud = _cloud()
    assert len(thinned(cloud, 2000)) == 2000 and thinned(cloud, 2000).names == cloud.names
    assert thinned(cloud, len(cloud)) is cloud
    assert SUPPORT == POLICY_SUPPORT


@pytest.mark.parametrize(
    ("field", "value"),
    [("closing_reach", -0.01), ("closing_step", 0.0), ("depths", ()), ("yaws_deg", (200.0,)), ("level_within_deg", 95)],
)
def test_bad_settings_name_the_field(field: str, value: object) -> None:
    with pytest.raises(InvalidInputError, match=field):
        RefineConfig(**{field: value})

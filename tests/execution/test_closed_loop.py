"""The closed loop's second look: tracking a held object that slipped in the hand, and the
re-targeted chain that puts the object's observed keypoint through the policy's frames."""

from __future__ import annotations

import numpy as np
import pytest

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.errors import InvalidInputError
from comok.execution.closed_loop import TrackingConfig, retarget, track_held, truth_errors
from comok.geometry.numpy_api import inverse
from comok.sensors import PointCloud


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def object_points(seed: int = 0) -> np.ndarray:
    """A box with a handle-like fin: an object whose pose every view pins down [m]."""
    rng = np.random.default_rng(seed)
    n = 600
    face = rng.integers(0, 3, n)
    u, v = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    half = np.array([0.04, 0.03, 0.05])
    p = np.zeros((n, 3))
    for axis in range(3):
        rows = face == axis
        others = [a for a in range(3) if a != axis]
        p[rows, axis] = half[axis]
        p[rows, others[0]] = u[rows] * half[others[0]]
        p[rows, others[1]] = v[rows] * half[others[1]]
    fin = np.column_stack([rng.uniform(0.04, 0.07, 200), np.zeros(200), rng.uniform(-0.02, 0.03, 200)])
    return np.concatenate([p, fin]) + np.array([0.5, 0.0, 0.05])


T_CLOSE = translation(0.5, 0.0, 0.2) @ rotation((1, 0, 0), np.pi)  # TCP at the grasp, pointing down
T_NOW = translation(0.6, 0.2, 0.35) @ rotation((0, 0, 1), 0.7) @ rotation((1, 0, 0), np.pi)
SLIP = translation(0.004, -0.006, 0.003) @ rotation((0, 0, 1), np.radians(5))  # in the TCP frame


def scene_clouds(labelled: bool = True) -> tuple[PointCloud, PointCloud, np.ndarray]:
    """The first observation, the second (object slipped in the hand) and the true motion."""
    pts = object_points()
    true_motion = T_NOW @ SLIP @ inverse(T_CLOSE)  # carried with the hand, plus the slip
    rng = np.random.default_rng(1)
    first = pts[rng.random(len(pts)) < 0.8]
    second = apply(true_motion, pts[rng.random(len(pts)) < 0.7])
    table = np.column_stack([rng.uniform(0.3, 0.8, 300), rng.uniform(-0.3, 0.3, 300), np.zeros(300)])
    before = PointCloud(np.concatenate([first, table]), np.repeat([0, 1], [len(first), 300]), ("box", "table"))
    if labelled:
        now = PointCloud(np.concatenate([second, table]), np.repeat([0, 1], [len(second), 300]), ("box", "table"))
    else:
        now = PointCloud(np.concatenate([second, table]))
    return before, now, true_motion


@pytest.mark.parametrize("labelled", [True, False])
def test_tracking_finds_the_slip_that_the_hand_motion_misses(labelled: bool) -> None:
    before, now, true_motion = scene_clouds(labelled)
    tracking = track_held(before, now, "box", T_CLOSE, T_NOW)
    assert tracking.trusted and tracking.motion is not None, tracking.reason
    tracking = truth_errors(tracking, before, true_motion, T_CLOSE, T_NOW)
    assert tracking.truth is not None
    assert tracking.truth["carried_error_mm"] > 5.0  # the slip the plan did not know of
    assert tracking.truth["tracked_error_mm"] < 1.0
    assert tracking.shift_mm > 5.0 and tracking.shift_deg == pytest.approx(5.0, abs=1.0)
    record = tracking.to_dict()
    assert record["trusted"] and record["tracked_error_mm"] < 1.0


def test_tracking_is_not_trusted_without_the_object() -> None:
    before, _, _ = scene_clouds()
    empty = PointCloud(np.random.default_rng(0).uniform(-1, -0.5, (100, 3)))
    far = track_held(before, empty, "box", T_CLOSE, T_NOW)
    assert not far.trusted and far.motion is None and "not seen again" in far.reason
    unknown = track_held(before, empty, "mug", T_CLOSE, T_NOW)
    assert not unknown.trusted and "no points labelled 'mug'" in unknown.reason


def test_tracking_config_is_validated() -> None:
    with pytest.raises(InvalidInputError, match="final_gate"):
        TrackingConfig(gate=0.001, final_gate=0.01)
    with pytest.raises(InvalidInputError, match="min_inliers"):
        TrackingConfig(min_inliers=0.0)


def test_retargeted_chain_puts_the_seen_keypoint_through_the_frames() -> None:
    T_w_aff = translation(0.55, 0.0, 0.08)  # keypoint on the object at the first observation
    frames = np.stack([translation(0.6, 0.3, 0.3), translation(0.6, 0.3, 0.25)])
    chain = ActionChain((Stage.gripper("grasp", T_CLOSE[None]), Stage.held("place", "box", T_w_aff, frames)))
    true_motion = T_NOW @ SLIP @ inverse(T_CLOSE)
    rest = retarget(chain, 1, true_motion, T_NOW)
    assert len(rest) == 1 and rest.T_w_ee_grasp is not None
    T_tcp_aff = inverse(T_NOW) @ true_motion @ T_w_aff  # where the keypoint really is in the hand
    for T_w_tcp, T_w_action in zip(rest.ee_targets()[0], frames, strict=True):
        assert np.allclose(T_w_tcp @ T_tcp_aff, T_w_action, atol=1e-9)
    # the original chain, converted as planned, misses by the slip
    planned = chain.ee_targets()[1][-1] @ T_tcp_aff
    assert np.linalg.norm(planned[:3, 3] - frames[-1][:3, 3]) > 0.004
    with pytest.raises(InvalidInputError, match="held object"):
        retarget(chain, 0, true_motion, T_NOW)

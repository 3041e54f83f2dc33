"""The parallel-jaw gripper: structure, stroke, and holding a box against gravity."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from comok.worlds.gripper import (  # noqa: E402
    GRIP_FORCE,
    MAX_OPENING,
    TCP_Z,
    GripperHandles,
    add_parallel_gripper,
    configure_grasp_contacts,
    gripper_opening,
)
from comok.worlds.mj import pos_mat_to_pose, pose_to_pos_quat  # noqa: E402

DT = 0.002


def _rot_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def _rot_y(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def _gripper_world(
    T_w_base: np.ndarray,
    box: tuple[tuple[float, float, float], float, np.ndarray] | None = None,
    *,
    tuned: bool = False,
) -> Any:
    """A world with the gripper fixed at ``T_w_base`` and, optionally, a free box (half-extents, mass, T_w_box).

    With ``tuned`` the world uses :func:`configure_grasp_contacts`; otherwise MuJoCo's default options.
    """
    spec = mujoco.MjSpec()
    spec.option.timestep = DT
    if tuned:
        configure_grasp_contacts(spec)
    handles = add_parallel_gripper(spec.worldbody, "g/", spec, T_parent_base=T_w_base)
    if box is not None:
        half, mass, T_w_box = box
        pos, quat = pose_to_pos_quat(T_w_box)
        body = spec.worldbody.add_body(name="box", pos=pos, quat=quat)
        body.add_freejoint(name="box/free")
        body.add_geom(
            name="box/g", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), mass=mass, friction=[1.0, 0.005, 1e-4]
        )
    model = spec.compile()
    return model, mujoco.MjData(model), handles


def _run(model: Any, data: Any, seconds: float) -> None:
    for _ in range(round(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)


def _body_pose(model: Any, data: Any, name: str) -> np.ndarray:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    return pos_mat_to_pose(data.xpos[bid], data.xmat[bid])


def test_structure_names_groups_and_tcp() -> None:
    model, data, h = _gripper_world(np.eye(4))
    assert isinstance(h, GripperHandles)
    assert model.nu == 1 and model.ntendon == 1 and model.neq == 1
    for name in h.geoms:
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        assert gid >= 0 and model.geom_group[gid] == 1
    for pad in h.pad_geoms:
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, pad)
        assert model.geom_condim[gid] >= 4 and model.geom_friction[gid, 0] >= 1.0
    mujoco.mj_forward(model, data)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, h.tcp_site)
    T_w_tcp = pos_mat_to_pose(data.site_xpos[sid], data.site_xmat[sid])
    np.testing.assert_allclose(np.linalg.inv(_body_pose(model, data, h.base_body)) @ T_w_tcp, h.T_base_tcp, atol=1e-12)
    np.testing.assert_allclose(h.T_base_tcp[:3, 3], [0.0, 0.0, TCP_Z])
    assert h.T_base_tcp.flags.writeable is False
    # The wrist camera looks along +z of the gripper (a MuJoCo camera looks along its -z).
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, h.camera)
    np.testing.assert_allclose(-data.cam_xmat[cid].reshape(3, 3)[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    # Pads at the TCP height, on either side of it along y.
    for pad, sign in zip(h.pad_geoms, (1.0, -1.0), strict=True):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, pad)
        assert data.geom_xpos[gid][2] == pytest.approx(TCP_Z)
        assert np.sign(data.geom_xpos[gid][1]) == sign


def test_opens_and_closes_over_its_stroke() -> None:
    model, data, h = _gripper_world(np.eye(4))
    aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, h.actuator)
    assert h.open_ctrl == pytest.approx(MAX_OPENING) and h.closed_ctrl == 0.0
    np.testing.assert_allclose(model.actuator_ctrlrange[aid], [0.0, MAX_OPENING])
    assert model.actuator_forcerange[aid][1] == GRIP_FORCE
    for target in (h.open_ctrl, h.closed_ctrl, 0.04, h.open_ctrl):
        data.ctrl[aid] = target
        _run(model, data, 0.5)
        assert gripper_opening(model, data, h) == pytest.approx(target, abs=5e-4)
        left, right = (data.joint(j).qpos[0] for j in h.finger_joints)
        assert left == pytest.approx(right, abs=5e-4)  # the fingers move together


def _grip_box(
    T_w_base: np.ndarray,
    half: tuple[float, float, float],
    mass: float,
    T_tcp_box: np.ndarray,
    *,
    tuned: bool = False,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Close on a box placed between the open fingers (gravity off while closing), then turn gravity on.

    Returns the opening [m] once gripped and ``T_tcp_box`` when the load is on and 2 s later.
    """
    T_w_box = T_w_base @ _translation(0, 0, TCP_Z) @ T_tcp_box
    model, data, h = _gripper_world(T_w_base, (half, mass, T_w_box), tuned=tuned)
    aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, h.actuator)
    gravity = model.opt.gravity.copy()
    model.opt.gravity[:] = 0.0
    data.qpos[[model.joint(j).qposadr[0] for j in h.finger_joints]] = MAX_OPENING / 2
    data.ctrl[aid] = h.closed_ctrl
    _run(model, data, 0.5)
    model.opt.gravity[:] = gravity
    _run(model, data, 0.2)  # let the contacts settle under load
    T_tcp_w = np.linalg.inv(T_w_base @ h.T_base_tcp)
    T_tcp_box_start = T_tcp_w @ _body_pose(model, data, "box")
    opening = gripper_opening(model, data, h)
    _run(model, data, 2.0)
    return opening, T_tcp_box_start, T_tcp_w @ _body_pose(model, data, "box")


def _angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _pointing(R: np.ndarray, height: float = 0.6) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[2, 3] = height
    return T


DOWN = _pointing(_rot_x(np.pi))
SIDEWAYS = _pointing(_rot_y(np.pi / 2))  # approach horizontal, fingers closing horizontally


@pytest.mark.parametrize(
    ("mass", "T_w_base", "tuned", "max_slip"),
    [(0.5, DOWN, False, 5e-3), (1.0, DOWN, False, 5e-3), (1.0, SIDEWAYS, False, 5e-3), (1.0, DOWN, True, 5e-4)],
    ids=["0.5kg-down", "1kg-down", "1kg-sideways", "1kg-down-tuned-options"],
)
def test_holds_a_box_against_gravity(mass: float, T_w_base: np.ndarray, tuned: bool, max_slip: float) -> None:
    opening, start, end = _grip_box(T_w_base, (0.02, 0.025, 0.02), mass, np.eye(4), tuned=tuned)
    assert opening == pytest.approx(0.05, abs=2e-3)  # squeezing the 5 cm box
    assert np.linalg.norm(start[:3, 3]) < 1e-2  # it did not drop while gripping
    assert np.linalg.norm(end[:3, 3] - start[:3, 3]) < max_slip
    assert _angle(start[:3, :3].T @ end[:3, :3]) < np.radians(1.0)


@pytest.mark.parametrize(("tuned", "max_deg"), [(False, 1.0), (True, 0.2)], ids=["default-options", "tuned-options"])
def test_off_centre_grasp_does_not_spin(tuned: bool, max_deg: float) -> None:
    """A long box gripped 5 cm from its centre (0.25 N m about the pad normal) must not turn in the fingers."""
    _, start, end = _grip_box(DOWN, (0.1, 0.025, 0.02), 0.5, _translation(0.05, 0, 0), tuned=tuned)
    assert np.degrees(_angle(start[:3, :3].T @ end[:3, :3])) < max_deg
    assert np.linalg.norm(end[:3, 3] - start[:3, 3]) < 5e-3


@pytest.mark.parametrize("opening", [0.0, 0.03, MAX_OPENING])
def test_hand_boxes_match_the_built_geoms(opening: float) -> None:
    from comok.worlds.gripper import hand_boxes_tcp

    model, data, h = _gripper_world(np.eye(4))
    for joint in h.finger_joints:
        data.joint(joint).qpos[0] = opening / 2
    mujoco.mj_forward(model, data)
    centres, halves = hand_boxes_tcp(opening)
    names = ["g/palm", "g/left_finger_link", h.pad_geoms[0], "g/right_finger_link", h.pad_geoms[1]]
    T_tcp_w = np.linalg.inv(h.T_base_tcp)  # the base is at the world origin
    for name, centre, half in zip(names, centres, halves, strict=True):
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
        np.testing.assert_allclose(T_tcp_w[:3, :3] @ data.geom_xpos[gid] + T_tcp_w[:3, 3], centre, atol=1e-12)
        np.testing.assert_allclose(model.geom_size[gid], half, atol=1e-12)
        np.testing.assert_allclose(data.geom_xmat[gid].reshape(3, 3), np.eye(3), atol=1e-12)
    # The pads' inner faces are opening / 2 from the TCP.
    assert centres[2, 1] - halves[2, 1] == pytest.approx(opening / 2)
    assert centres[4, 1] + halves[4, 1] == pytest.approx(-opening / 2)

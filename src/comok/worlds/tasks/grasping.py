"""Grasps: candidate generation in the object frame and the physics check (close, lift, shake).

A grasp is a TCP pose ``T_obj_tcp`` in the object frame (gripper convention: +z approach, fingers
close along ±y). Candidates are verified once per object instance in a small world with only the
table, the object and the floating gripper, so a scene only transforms and filters them. The mug's
set (:func:`verified_mug_grasps`) is cached per process and, when ``$COMOK_CACHE_DIR`` is set, on
disk (:mod:`comok.worlds.tasks.cache`).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action.examples import rotation, translation
from comok.geometry.numpy_api import inverse
from comok.worlds.assets import ObjectAsset
from comok.worlds.floating import FloatingExecutor, HandDriver, add_floating_gripper, attach_offset
from comok.worlds.mj import require_mujoco
from comok.worlds.tasks.base import CheckResult
from comok.worlds.tasks.cache import Arrays, decode_results, disk_cached, encode_results
from comok.worlds.world import World, WorldBuilder

Pose = NDArray[np.float64]
PREGRASP = 0.10  # [m] pre-grasp stand-off along -z of the TCP
LIFT = 0.15  # [m]
SHAKE_ANGLE = 0.5  # [rad] about the TCP x and y axes
MAX_SLIP = 0.02  # [m] largest change of the object's offset from the TCP that still counts as held
OBJ = "object"


def pregrasp_pose(T_w_tcp: Pose, standoff: float = PREGRASP) -> Pose:
    """The pre-grasp TCP pose: ``standoff`` [m] back along the approach axis."""
    return T_w_tcp @ translation(0.0, 0.0, -standoff)


def mug_rim_grasps(asset: ObjectAsset, n_azimuth: int = 24, depth: float = 0.012) -> Pose:
    """Top-down rim grasps ``(n, 4, 4)`` of a mug: the fingers straddle the wall at ``n_azimuth``
    azimuths (the handle sector included; the physics check removes what fails), TCP ``depth`` [m]
    below the rim, fingers closing radially."""
    p = asset.params
    r_mid = p["radius"] + p["taper"] - p["wall"] / 2
    grasps = []
    for k in range(n_azimuth):
        phi = 2 * math.pi * k / n_azimuth
        T = rotation((0.0, 0.0, 1.0), phi) @ translation(r_mid, 0.0, p["height"] - depth)
        grasps.append(T @ rotation((1.0, 0.0, 0.0), math.pi) @ rotation((0.0, 0.0, 1.0), math.pi / 2))
    return np.stack(grasps)


def lift_and_shake(executor: HandDriver, obj: str) -> CheckResult:
    """With the object grasped: lift it, shake it about two axes, and check it is still held."""
    world = executor.world
    before = attach_offset(world, executor.handles, obj)
    executor.move_base(executor.T_w_base_cmd @ translation(0.0, 0.0, -LIFT))
    lifted = world.lowest_point(obj)
    for axis in ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)):
        for sign in (1.0, -2.0, 1.0):
            executor.move_base(executor.T_w_base_cmd @ rotation(axis, sign * SHAKE_ANGLE), speed_scale=2.0)
    after = attach_offset(world, executor.handles, obj)
    slip = float(np.linalg.norm(after[:3, 3] - before[:3, 3]))
    height = world.lowest_point(obj)
    figures = {"slip_m": slip, "lift_height_m": lifted, "final_height_m": height}
    if lifted < 0.05:
        return CheckResult(False, f"object not lifted (lowest point {lifted:.3f} m)", figures)
    if height < 0.05 or slip > MAX_SLIP:
        return CheckResult(False, f"object slipped {slip * 1000:.0f} mm during the shake", figures)
    return CheckResult(True, f"held through lift and shake (slip {slip * 1000:.1f} mm)", figures)


class GraspTester:
    """A reusable world (table, one object, floating gripper) for checking grasps of one asset."""

    def __init__(self, asset: ObjectAsset, T_w_obj: Pose | None = None) -> None:
        builder = WorldBuilder()
        self.T_w_obj = translation(0.5, 0.0, 0.0) if T_w_obj is None else T_w_obj
        builder.add_object(OBJ, asset, self.T_w_obj)
        self.handles = add_floating_gripper(builder)
        self.world: World = builder.compile()

    def check(self, T_obj_tcp: Pose) -> CheckResult:
        """Reset, approach from the pre-grasp pose, close, then :func:`lift_and_shake`."""
        mujoco = require_mujoco()
        w = self.world
        mujoco.mj_resetData(w.model, w.data)
        w.set_pose(OBJ, self.T_w_obj)
        ex = FloatingExecutor(w, self.handles)
        T_w_tcp = self.T_w_obj @ T_obj_tcp
        opening = ex.preshape(T_w_tcp @ inverse(ex.T_base_tcp))
        if opening < 0.01:
            return CheckResult(False, "no finger opening fits around the object at this grasp")
        ex.teleport_tcp(pregrasp_pose(T_w_tcp))
        ex.grip(close=False, settle=0.05, opening=opening)
        if w.contacts(self.handles.base_body, OBJ) or _gripper_contacts(w, self.handles.geoms):
            return CheckResult(False, "gripper collides at the pre-grasp pose")
        w.step(100)
        ex.move_base(T_w_tcp @ inverse(ex.T_base_tcp), speed_scale=0.5)
        if _gripper_touches_table(w, self.handles.geoms):
            return CheckResult(False, "gripper hits the table")
        ex.grip(close=True)
        return lift_and_shake(ex, OBJ)


def _gripper_geom_ids(world: World, names: tuple[str, ...]) -> set[int]:
    mujoco = require_mujoco()
    return {int(mujoco.mj_name2id(world.model, mujoco.mjtObj.mjOBJ_GEOM, n)) for n in names}


def _gripper_contacts(world: World, names: tuple[str, ...]) -> bool:
    ids = _gripper_geom_ids(world, names)
    return any(
        (c.geom1 in ids) != (c.geom2 in ids) and c.dist < -1e-3
        for c in (world.data.contact[i] for i in range(world.data.ncon))
    )


def _gripper_touches_table(world: World, names: tuple[str, ...]) -> bool:
    ids = _gripper_geom_ids(world, names)
    owners = world.geom_body_names()
    for i in range(world.data.ncon):
        c = world.data.contact[i]
        pair = (c.geom1, c.geom2)
        if any(g in ids for g in pair) and any(owners[g] == "table" for g in pair):
            return True
    return False


MugGrasps = tuple[Pose, tuple[CheckResult, ...]]


def check_mug_grasps(split: str, index: int) -> MugGrasps:
    """Rim grasps of mug (split, index) that pass the physics check, ``(n, 4, 4)`` in the mug
    frame, and every candidate's check result (uncached)."""
    from comok.worlds.objects import get_asset

    asset = get_asset("mug", split, index)
    tester = GraspTester(asset)
    candidates = mug_rim_grasps(asset)
    results = tuple(tester.check(T) for T in candidates)
    ok = np.array([r.success for r in results], dtype=bool)
    return candidates[ok], results


def encode_mug_grasps(value: MugGrasps) -> dict[str, NDArray[Any]]:
    """``(poses, results)`` as arrays: ``poses`` float64 ``(n, 4, 4)`` and ``results_*``
    (:func:`~comok.worlds.tasks.cache.encode_results`)."""
    poses, results = value
    return {"poses": np.asarray(poses, dtype=np.float64), **encode_results(results)}


def decode_mug_grasps(arrays: Arrays) -> MugGrasps:
    """The exact inverse of :func:`encode_mug_grasps`."""
    poses = np.array(arrays["poses"], dtype=np.float64)
    results = decode_results(arrays)
    if poses.shape[1:] != (4, 4) or len(poses) != sum(r.success for r in results):
        raise ValueError("inconsistent mug grasp arrays")
    return poses, results


@lru_cache(maxsize=256)
@disk_cached(encode_mug_grasps, decode_mug_grasps)
def verified_mug_grasps(split: str, index: int) -> MugGrasps:
    """Rim grasps of mug (split, index) that pass the physics check, ``(n, 4, 4)`` in the mug
    frame, and every candidate's check result; :func:`check_mug_grasps` cached per process and in
    ``$COMOK_CACHE_DIR`` when set."""
    return check_mug_grasps(split, index)

"""Mug on rack: grasp a mug, then thread its handle onto the rack's stick (two stages).

Stage 1 (gripper): ``[pre-grasp, grasp]`` TCP frames of a rim grasp. Stage 2 (mug, keypoint =
handle-hole centre, z along the hole axis): three frames along the stick at +2, 0 and -3 cm from
its tip (outside the tip, at the tip, on the stick), z along the stick. Ground truth is the full
set: every physics-checked rim grasp x both threading directions, keeping the pairs whose gripper
clears the rack at every stage-2 frame (task-oriented grasping).

Success: after release the mug hangs by its handle: it is off the table, touches the rack and not
the gripper, and the stick passes through the handle hole, both 2 s after release and 1 s later.
"""

from __future__ import annotations

import math

import numpy as np

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.geometry.numpy_api import inverse
from comok.worlds.assets import frame_from_axes
from comok.worlds.floating import FloatingExecutor, lead_in
from comok.worlds.objects import get_asset, num_instances
from comok.worlds.objects.mugs import in_handle_hole
from comok.worlds.tasks.base import CheckResult, Pose, TaskScene, add_hand, check_seed, check_twice
from comok.worlds.tasks.grasping import pregrasp_pose, verified_mug_grasps
from comok.worlds.world import WorldBuilder

TASK = "mug_on_rack"
MUG, RACK = "mug", "rack"
TASK_TEXT = "hang the mug on the rack"
STAGE_TEXTS = ("grasp the mug", "hang the mug on the rack")
STICK_OFFSETS = (0.02, 0.0, -0.03)
"""Stage-2 frames along the stick [m] from its tip: outside the tip, at the tip, on the stick."""
SETTLE = 2.0  # [s] after release before checking


def sample(seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene:
    """A reproducible scene: one mug on the table, one rack, optional floating gripper."""
    seed = check_seed(seed)
    rng = np.random.default_rng([seed, 7])
    mug_index = int(rng.integers(num_instances("mug", split)))
    rack_index = int(rng.integers(num_instances("rack", split)))
    T_w_mug = frame_from_axes([rng.uniform(0.40, 0.58), rng.uniform(-0.25, -0.08), 0.0], [0, 0, 1])
    T_w_mug = T_w_mug @ rotation((0, 0, 1), rng.uniform(-math.pi, math.pi))
    T_w_rack = frame_from_axes([rng.uniform(0.50, 0.66), rng.uniform(0.12, 0.24), 0.0], [0, 0, 1])
    T_w_rack = T_w_rack @ rotation((0, 0, 1), math.pi + rng.uniform(-0.8, 0.8))
    mug, rack = get_asset("mug", split, mug_index), get_asset("rack", split, rack_index)
    builder = WorldBuilder()
    builder.add_object(MUG, mug, T_w_mug)
    builder.add_object(RACK, rack, T_w_rack, free=False)
    handles = add_hand(builder, gripper, arm)
    world = builder.compile()
    world.step(100)  # let the mug settle on the table
    info = {
        "mug_index": mug_index,
        "rack_index": rack_index,
        "T_w_mug": world.pose(MUG),
        "T_w_rack": T_w_rack,
        "T_w_stick": T_w_rack @ rack.frame("stick")[0],
    }
    return TaskScene(TASK, seed, split, world, handles, TASK_TEXT, STAGE_TEXTS, ("gripper", MUG), (MUG, RACK), info)


def hanging_frames(T_w_stick: Pose) -> Pose:
    """Stage-2 action frames ``(3, 4, 4)`` along the stick (see :data:`STICK_OFFSETS`)."""
    return np.stack([T_w_stick @ translation(0.0, 0.0, s) for s in STICK_OFFSETS])


def ground_truth(scene: TaskScene) -> list[ActionChain]:
    """Every valid chain: verified grasps x threading directions whose gripper clears the rack."""
    handles = scene.require_gripper()
    mug = scene.world.objects[MUG]
    T_w_mug = scene.info["T_w_mug"]
    grasps, _ = verified_mug_grasps(scene.split, scene.info["mug_index"])
    frames = hanging_frames(scene.info["T_w_stick"])
    check = scene.world.scratch()
    T_base_tcp = np.asarray(handles.T_base_tcp)
    chains = []
    for T_mug_tcp in grasps:
        T_w_tcp = T_w_mug @ T_mug_tcp
        stage1 = Stage.gripper(STAGE_TEXTS[0], np.stack([pregrasp_pose(T_w_tcp), T_w_tcp]))
        for T_mug_aff in mug.frame("handle"):
            stage2 = Stage.held(STAGE_TEXTS[1], MUG, T_w_mug @ T_mug_aff, frames)
            chain = ActionChain((stage1, stage2))
            T_w_ee = chain.ee_targets(T_base_tcp)[1]
            if _clears_rack(check, handles.base_body, T_w_ee, T_mug_tcp @ inverse(T_base_tcp), T_w_mug):
                chains.append(chain)
    return chains


def _clears_rack(check, base: str, T_w_ee: Pose, T_mug_base: Pose, T_w_mug: Pose) -> bool:  # type: ignore[no-untyped-def]
    """Gripper and mug poses along stage 2 (lead-in and every frame): no gripper-rack penetration,
    and no mug-rack penetration before threading (lead-in and first frame)."""
    T_base_mug = inverse(T_mug_base)
    poses = [lead_in(T_w_ee), *T_w_ee]
    for k, T in enumerate(poses):
        check.set_pose(base, T)
        check.set_pose(MUG, T @ T_base_mug)
        if check.penetrating(base, RACK, tol=0.0):
            return False
        if k <= 1 and check.penetrating(MUG, RACK, tol=0.0):
            return False
    return True


def check_success(scene: TaskScene, executor: FloatingExecutor | None = None) -> CheckResult:
    """After release: the mug must hang, i.e. be off the table, touch the rack and not the gripper,
    both :data:`SETTLE` seconds after release and one second later (a swinging mug still hangs; one
    sliding off the stick does not)."""
    return check_twice(scene, _hanging, SETTLE)


def _hanging(scene: TaskScene) -> CheckResult:
    w = scene.world
    low = w.lowest_point(MUG)
    speed, _ = w.body_speed(MUG)
    figures = {"lowest_point_m": low, "speed_m_s": speed}
    if w.contacts(MUG, "table") or low < 0.01:
        return CheckResult(False, f"mug is on the table (lowest point {low:.3f} m)", figures)
    if scene.gripper is not None and w.contacts(MUG, scene.gripper.base_body):
        return CheckResult(False, "mug is still touching the gripper", figures)
    if not w.contacts(MUG, RACK):
        return CheckResult(False, "mug is not touching the rack", figures)
    if not threaded(scene):
        return CheckResult(False, "mug rests on the rack but the stick does not pass through its handle", figures)
    return CheckResult(True, f"mug hangs on the rack by its handle ({low:.3f} m above the table)", figures)


def threaded(scene: TaskScene) -> bool:
    """Does the stick pass through the handle hole now? The stick's centre line, from the post to
    the tip, is intersected with the mug's handle plane (y = 0 in the mug frame); the crossing must
    lie inside the hole (:func:`comok.worlds.objects.mugs.in_handle_hole`)."""
    w = scene.world
    mug = w.objects[MUG]
    rack = w.objects[RACK]
    T_mug_w = inverse(w.pose(MUG))
    T_w_tip = scene.info["T_w_stick"]
    length = rack.params["stick_length"] + rack.params["post_radius"]
    tip = (T_mug_w @ T_w_tip[:, 3])[:3]
    root = (T_mug_w @ (T_w_tip @ np.array([0.0, 0.0, -length, 1.0])))[:3]
    if (tip[1] > 0) == (root[1] > 0):  # the stick does not cross the handle plane
        return False
    crossing = root + (tip - root) * (root[1] / (root[1] - tip[1]))
    return in_handle_hole(dict(mug.params), crossing)


def perturb(chain: ActionChain, rng: np.random.Generator, shift: float = 0.03) -> ActionChain:
    """A wrong chain: the hanging frames moved ``shift`` [m] sideways off the stick, along the
    stick frame's y axis (horizontal, across the handle's narrow opening, so the stick meets the
    handle bar or the mug wall). A shift along the hole's long (vertical) axis is not used: a
    tall hole can still take the stick 3 cm off centre, and such a chain is not wrong."""
    grasp, hang = chain.stages
    offset = translation(0.0, shift if rng.random() < 0.5 else -shift, 0.0)
    moved = np.stack([T @ offset for T in hang.T_action_seq])
    return ActionChain((grasp, Stage.held(hang.task, hang.manipulated, hang.T_affordance, moved)), chain.score)

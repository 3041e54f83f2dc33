"""Grasp: pick up one object and hold it (one gripper stage).

Scene: one object on the table (a bottle, box, tripod or mug of the split, chosen evenly), resting
on one of its resting frames (:func:`~comok.worlds.tasks.antipodal.resting_frames`; a box on a
random face) at a random position and yaw, with the floating gripper parked above.

Stage 1 (gripper, ``T_affordance`` = TCP): ``[pre-grasp, grasp]`` TCP frames, the pre-grasp
:data:`~comok.worlds.tasks.grasping.PREGRASP` back along the approach axis. The executor closes the
fingers at the end of the stage.

Ground truth: every physics-checked antipodal grasp of the instance
(:func:`~comok.worlds.tasks.antipodal.verified_grasps`) moved into the scene, keeping those whose
gripper, opened as the executor opens it, penetrates neither the table nor another object at the
lead-in, pre-grasp, midway and grasp poses, and whose approach still descends at least
:data:`~comok.worlds.tasks.antipodal.MIN_DESCENT_DEG` (the lift goes back along the approach).

Success: with the gripper closed after the chain,
:func:`~comok.worlds.tasks.grasping.lift_and_shake` holds: the object is lifted at least 5 cm and
slips at most 2 cm relative to the TCP while shaken about two axes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from comok.action import ActionChain, Stage
from comok.action.examples import translation
from comok.worlds.floating import HandDriver, lead_in
from comok.worlds.gripper import GripperHandles
from comok.worlds.objects import get_asset, num_instances
from comok.worlds.tasks.antipodal import (
    MIN_DESCENT_DEG,
    GripperProbe,
    VerifiedGrasps,
    resting_frames,
    resting_pose,
    verified_grasps,
)
from comok.worlds.tasks.base import CheckResult, Pose, TaskScene, add_hand, check_seed
from comok.worlds.tasks.grasping import lift_and_shake, pregrasp_pose
from comok.worlds.world import World, WorldBuilder

TASK = "grasp"
FAMILIES = ("bottle", "box", "tripod", "mug")
SETTLE_STEPS = 150  # let the object settle after spawning
OPENING_STEP = 0.005  # [m] the executor's pre-shape search step
OPENING_MARGIN = 0.004  # [m] and its margin
SHIFT = 0.03  # [m] sideways shift of the perturbed grasp, along the closing axis
BACK = 0.06  # [m] and back along its approach


def sample(seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene:
    """A reproducible scene: one object at a random resting pose, optional floating gripper.

    ``info``: ``family``, ``index``, ``face`` (its resting frame), ``object`` (its instance name, the
    family) and ``T_w_obj`` (after settling).
    """
    seed = check_seed(seed)
    rng = np.random.default_rng([seed, 11])
    family = FAMILIES[int(rng.integers(len(FAMILIES)))]
    index = int(rng.integers(num_instances(family, split)))
    asset = get_asset(family, split, index)
    rests = resting_frames(asset)
    face = int(rng.integers(len(rests)))
    T_w_obj = resting_pose(rests[face], rng.uniform(0.38, 0.6), rng.uniform(-0.2, 0.2), rng.uniform(-math.pi, math.pi))
    builder = WorldBuilder()
    builder.add_object(family, asset, T_w_obj)
    handles = add_hand(builder, gripper, arm)
    world = builder.compile()
    world.step(SETTLE_STEPS)
    info = {"family": family, "index": index, "face": face, "object": family, "T_w_obj": world.pose(family)}
    texts = (f"grasp the {family}",)
    return TaskScene(TASK, seed, split, world, handles, f"pick up the {family}", texts, ("gripper",), (family,), info)


def executor_opening(probe: GripperProbe, T_w_tcp: Pose, others: Sequence[str]) -> float:
    """The pre-grasp opening [m] :meth:`FloatingExecutor.preshape` picks at ``T_w_tcp``: the widest
    opening in 5 mm steps at which the fingers penetrate nothing, less a 4 mm margin."""
    top = probe.handles.open_ctrl
    for opening in np.arange(top, 0.0, -OPENING_STEP):
        if probe.gripper_clear(T_w_tcp, float(opening), others, tol=0.0):
            return float(top) if opening >= top else float(max(opening - OPENING_MARGIN, 0.0))
    return 0.0


def approach_path(T_w_tcp: Pose) -> list[Pose]:
    """TCP poses the executor passes on the way in: lead-in, pre-grasp, midway, grasp."""
    pre = pregrasp_pose(T_w_tcp)
    return [lead_in(np.stack([pre, T_w_tcp])), pre, pregrasp_pose(T_w_tcp, 0.05), T_w_tcp]


def feasible_grasps(
    world: World, handles: GripperHandles, obj: str, T_w_obj: Pose, grasps: VerifiedGrasps
) -> list[tuple[int, Pose]]:
    """``(index into grasps, T_w_tcp)`` of the grasps of ``obj`` at ``T_w_obj`` that the executor can
    reach: the approach descends steeply enough and the gripper, opened as the executor opens it,
    penetrates nothing along :func:`approach_path`."""
    probe = GripperProbe(world, handles)
    others = [n for n in probe.bodies if n != handles.base_body]
    min_descent = math.sin(math.radians(MIN_DESCENT_DEG - 2.0))  # settling tilts objects a little
    out = []
    for i, (T_obj_tcp, width) in enumerate(zip(grasps.T_obj_tcp, grasps.width, strict=True)):
        T_w_tcp = T_w_obj @ T_obj_tcp
        if -T_w_tcp[2, 2] < min_descent:
            continue
        opening = executor_opening(probe, T_w_tcp, others)
        if opening < width + 0.002:
            continue
        if all(probe.gripper_clear(T, opening, others) for T in approach_path(T_w_tcp)):
            out.append((i, T_w_tcp))
    return out


def grasp_stage(text: str, T_w_tcp: Pose) -> Stage:
    """The gripper stage ``[pre-grasp, grasp]`` for the TCP grasp pose ``T_w_tcp``."""
    return Stage.gripper(text, np.stack([pregrasp_pose(T_w_tcp), T_w_tcp]))


def ground_truth(scene: TaskScene) -> list[ActionChain]:
    """Every verified grasp moved into the scene that the executor can reach (module docstring)."""
    handles = scene.require_gripper()
    info = scene.info
    grasps = verified_grasps(info["family"], scene.split, info["index"])
    feasible = feasible_grasps(scene.world, handles, info["object"], info["T_w_obj"], grasps)
    return [ActionChain((grasp_stage(scene.stage_texts[0], T_w_tcp),)) for _, T_w_tcp in feasible]


def check_success(scene: TaskScene, executor: HandDriver) -> CheckResult:
    """With the fingers closed after the chain: lift, shake, and the object must stay in hand."""
    return lift_and_shake(executor, scene.info["object"])


def perturb(chain: ActionChain, rng: np.random.Generator, shift: float = SHIFT, back: float = BACK) -> ActionChain:
    """A wrong grasp: the TCP frames moved ``shift`` [m] sideways along the closing axis (the sign
    drawn from ``rng``) and ``back`` [m] back along the approach. With ``back`` > 5.75 cm the pads
    close inside the space the palm (4.5 cm behind the TCP, wider than the stroke) filled at the
    true grasp, which was free of the object: they close on air."""
    stage = chain.stages[0]
    offset = translation(0.0, float(rng.choice([-1.0, 1.0])) * shift, -back)
    moved = np.stack([T @ offset for T in stage.T_action_seq])
    return ActionChain((Stage.gripper(stage.task, moved), *chain.stages[1:]), chain.score)

"""Cable insertion: grasp a rope lying on the table, then press its end into the slot of a clamp (two stages).

Scene: one rope (a MuJoCo flex cable, :mod:`comok.worlds.objects.ropes`) lying on the table as a
gentle arc at a random position and yaw, one static clamp (:mod:`comok.worlds.objects.clamps`)
whose slot is 1.3 - 2.0 rope diameters wide, at least :data:`ROPE_CLAMP_GAP` from the rope, and the
floating gripper. The scene uses the rope physics (discrete integrator, Newton) and a smooth table
and rope (friction :data:`ROPE_FRICTION`); no other task world does.

Grasp model: the pads do not touch the rope (their contype leaves out the rope's collision bit,
so the fingers close fully without crushing it) and the grasp is the rope's equality model: once
the fingers have closed, ``info["on_grip"]`` attaches the vertex between the pads (and one
neighbour each side) to the gripper base; just before they open it lets go. With no vertex
between the pads nothing is attached.

Stage 1 (gripper): ``[pre-grasp, grasp]`` top-down at rope vertex ``i``: TCP over the rope's centre
line, x along the rope, fingers closing across it, pre-grasp 10 cm above. The finger links reach
``info["finger_reach"]`` (15 mm) past the TCP, so the TCP stops with the fingertips
:data:`FINGERTIP_CLEARANCE` above the table, over the centre line (the rope is held between the
fingertips, about 11 - 14 mm below the TCP).

Stage 2 (rope, ``deformable=True``; keypoint = the patch frame of vertex ``i`` at scene time,
``ropes.patch_frame(points, i)`` turned by pi about its z where needed so that x points along the
rope towards the free end that goes into the slot): ``[pre-insert, insert]``, vertical. The
keypoint is thus defined by what the cloud shows (which end is inserted), not by the rope's
hidden vertex order. The pads are wider than any slot, so the hand stays outside the clamp:
insert puts the patch origin on the slot's axis just outside one end of the clamp (fingers
:data:`ENTRY_GAP` from it), :data:`FLOOR_GAP` above the slot floor, x along the slot, so that the
rope's free end beyond the patch (along the keypoint's +x) lies along the slot; pre-insert is
:data:`PRE_INSERT` above it. (Stopping the patch higher, so that the drooping free end touches
down rather than being pushed, was measured worse, before the release hold and with free ends
reaching the far end: with ``benchmarks/bench_worlds.py``'s protocol (one ground-truth chain per
held-out scene, drawn with the scene seed) and the constant changed, the expert succeeded in 88 of
100 scenes with a 4 mm floor gap and 82 of 96 with 10 mm, against 91 of 100 with 1 mm.) For a slot frame ``S`` of
``"slot_set"`` the frame is ``S`` moved by ``-entry`` along its x, ``entry`` = half the slot
length + finger half-length + gap.

Ground truth (the full valid set): a hanging rope is controlled only within about its bending
length (2.5 - 3 cm) of the grasp, so the grasp point decides what can be inserted: the free end
beyond the patch must be the rope's end, between ``stub_min`` and ``stub_min +`` :data:`STUB_BAND`,
where a straight end ``stub_min`` long reaches :data:`STUB_REACH` of the way from the slot's centre
to its far end (3/4 of the slot); longer free ends fold up on the jaws or out of the slot. With
free ends reaching the far end (``STUB_REACH = 1``) and the release hold, the benchmark's expert
failed in held-out scenes 8, 10, 23, 33, 36, 38 (6 of scenes 0 - 57) and 99, all in the 6 cm slot
of held-out clamp 0; with 1/2 it succeeds in all 100 scenes 0 - 99
(``benchmarks/results/worlds.md``). The set is every vertex whose lower- or higher-index side is
such an end x both slot directions x both grasps at the vertex (rotated by pi about the approach
axis), keeping the chains whose gripper clears the clamp and table at the grasp and along stage 2
and whose held patch clears the clamp: one vertex per rope end, i.e. 8 chains, in each of the 200
held-out scenes of ``comok generate --task cable_insertion --split heldout --num 200``.

Success: :data:`SETTLE` s after release the rope lies in the slot (``ropes.rope_in_slot``) and it
still does one second later. A wrong chain (:func:`perturb`) has the stage-2 frames 3 cm to the side.

``TaskScene.info``: ``rope_index``, ``clamp_index``, ``rope`` (:class:`~comok.worlds.objects.ropes.RopeHandles`),
``rope_radius``, ``points`` (vertices ``(n, 3)`` at scene time), ``T_w_clamp``, ``T_w_slot``,
``T_w_slot_set`` (``(2, 4, 4)``), ``slot_dimensions`` (width, depth, length [m]); with the gripper also
``finger_reach``, ``finger_half_length`` [m], ``on_grip`` and, after a grasp, ``grasped_vertex``.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.errors import InvalidInputError
from comok.geometry.numpy_api import inverse
from comok.worlds.assets import frame_from_axes
from comok.worlds.floating import FloatingExecutor, current_tcp, lead_in
from comok.worlds.gripper import GripperHandles
from comok.worlds.mj import require_mujoco
from comok.worlds.objects import clamps, num_instances, ropes
from comok.worlds.tasks.base import CheckResult, Pose, TaskScene, add_hand, check_seed
from comok.worlds.tasks.grasping import pregrasp_pose
from comok.worlds.world import TABLE, World, WorldBuilder

TASK = "cable_insertion"
ROPE, CLAMP = "rope", "clamp"
TASK_TEXT = "insert the cable into the clamp"
STAGE_TEXTS = ("grasp the cable", "insert the cable into the clamp slot")
SLOT_RATIO = (1.3, 2.0)
"""Slot width range as a multiple of the rope diameter."""
MAX_TURN = 0.8  # [rad] largest total turning angle of the rope's arc on the table
ROPE_CLAMP_GAP = 0.09  # [m] least distance between the rope and the clamp's bounding circle
ROPE_FRICTION = 0.3  # sliding friction of the rope and the table top in this scene (a pile spreads, not arches)
FINGERTIP_CLEARANCE = 0.002  # [m] fingertips above the table at the grasp
ENTRY_GAP = 0.003  # [m] between the fingers and the clamp's end at the insert frame
FLOOR_GAP = 0.001  # [m] between the rope and the slot floor at the insert frame
PRE_INSERT = 0.06  # [m] pre-insert frame above the insert frame
STUB_BAND = 0.015  # [m] range of free-end lengths that are inserted
STUB_REACH = 0.5  # shortest free end: reaches this fraction of the way from the slot centre to its far end
SETTLE = 1.0  # [s] after release before the first check
SETTLE_STEPS = 300  # steps the rope settles on the table after the scene is built
ROPE_CONTYPE = 2  # collision bit of the rope; the pads' contype (0) leaves it out, conaffinity stays 1


def sample(seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene:
    """A reproducible scene: one rope arc on the table, one static clamp, optional floating gripper."""
    seed = check_seed(seed)
    rng = np.random.default_rng([seed, 13])
    rope_index = int(rng.integers(num_instances("rope", split)))
    clamp_index = int(rng.integers(num_instances("clamp", split)))
    params = dataclasses.replace(ropes.make(split, rope_index), friction=ROPE_FRICTION)
    clamp = clamps.make(split, clamp_index, slot_width=2 * params.radius * rng.uniform(*SLOT_RATIO))
    points, T_w_clamp = _layout(rng, params, clamp.bounding_radius())

    builder = WorldBuilder()
    builder.add_object(CLAMP, clamp, T_w_clamp, free=False)
    start = np.eye(4)
    start[:3, 3] = points[0]
    rope = ropes.add_rope(builder.spec, ROPE, params, start, points[1] - points[0])
    builder.spec.flex(rope.flex_name).contype = ROPE_CONTYPE
    builder.spec.geom(f"{TABLE}/top").friction = [ROPE_FRICTION, 0.005, 0.0001]
    handles = add_hand(builder, gripper, arm)
    grasp = None
    if handles is not None:
        for pad in handles.pad_geoms:
            builder.spec.geom(pad).contype = 0  # pads still collide with everything but the rope
        grasp = ropes.add_rope_grasp_equality(builder.spec, rope, 0, handles.base_body)
    ropes.configure_rope_physics(builder.spec)
    world = builder.compile()
    _bend(world, rope, points)
    world.step(SETTLE_STEPS)

    info: dict[str, Any] = {
        "rope_index": rope_index,
        "clamp_index": clamp_index,
        "rope": rope,
        "rope_radius": params.radius,
        "points": rope_points(world, rope),
        "T_w_clamp": T_w_clamp,
        "T_w_slot": T_w_clamp @ clamp.frame("slot"),
        "T_w_slot_set": T_w_clamp @ clamp.frame("slot_set"),
        "slot_dimensions": clamps.slot_dimensions(clamp),
    }
    if handles is not None and grasp is not None:
        info["finger_reach"], info["finger_half_length"] = _finger_extent(world, handles)
        info["on_grip"] = _GraspSwitch(world, handles, grasp, info)
    return TaskScene(TASK, seed, split, world, handles, TASK_TEXT, STAGE_TEXTS, ("gripper", ROPE), (ROPE, CLAMP), info)


def _layout(
    rng: np.random.Generator, params: ropes.RopeParams, clamp_radius: float
) -> tuple[NDArray[np.float64], Pose]:
    """Rope vertices ``(n, 3)`` on a circular arc (or a line) and the clamp pose, not overlapping."""
    n = params.num_vertices
    s = np.linspace(-params.length / 2, params.length / 2, n)  # arc length from the rope's middle [m]
    for _ in range(1000):
        centre = np.array([rng.uniform(0.40, 0.60), rng.uniform(-0.22, -0.08)])
        yaw, turn = rng.uniform(-math.pi, math.pi), rng.uniform(-MAX_TURN, MAX_TURN)
        heading = yaw + turn * s / params.length
        if abs(turn) < 1e-3:
            xy = np.stack([s * math.cos(yaw), s * math.sin(yaw)], axis=1)
        else:
            R = params.length / turn
            xy = np.stack([R * (np.sin(heading) - math.sin(yaw)), R * (math.cos(yaw) - np.cos(heading))], axis=1)
        xy += centre
        T_w_clamp = frame_from_axes([rng.uniform(0.45, 0.62), rng.uniform(0.10, 0.22), 0.0], [0, 0, 1])
        T_w_clamp = T_w_clamp @ rotation((0, 0, 1), rng.uniform(-math.pi, math.pi))
        gap = float(np.min(np.linalg.norm(xy - T_w_clamp[:2, 3], axis=1))) - clamp_radius
        if gap >= ROPE_CLAMP_GAP and np.all(np.abs(xy[:, 1]) < 0.45) and np.all(xy[:, 0] > 0.2):
            return np.column_stack([xy, np.full(n, params.radius)]), T_w_clamp
    raise InvalidInputError("seed", "no rope and clamp layout found", "try another seed")  # pragma: no cover


def _bend(world: World, rope: ropes.RopeHandles, points: NDArray[np.float64]) -> None:
    """Move the (straight, just compiled) rope's vertices onto ``points`` ``(n, 3)`` via their slide joints."""
    m, d = world.model, world.data
    for body_name, p_w in zip(rope.body_names, points, strict=True):
        body = m.body(body_name)
        delta = p_w - d.xpos[body.id]
        for j in range(int(body.jntadr[0]), int(body.jntadr[0] + body.jntnum[0])):
            d.qpos[m.jnt_qposadr[j]] += float(delta @ d.xaxis[j])
    require_mujoco().mj_forward(m, d)


def rope_points(world: World, rope: ropes.RopeHandles) -> NDArray[np.float64]:
    """The rope's vertices ``(n, 3)`` [m] in the world now."""
    return ropes.rope_points(world.model, world.data, rope)


def _finger_extent(world: World, handles: GripperHandles) -> tuple[float, float]:
    """``(reach, half_length)`` [m] of the fingers in the TCP frame: how far they reach past the TCP
    along the approach axis z, and their half-length along x (the rope's direction in a grasp)."""
    m, d = world.model, world.data
    base = world.body_id(handles.base_body)
    T_tcp_w = inverse(current_tcp(world, handles))  # measured in the TCP frame, wherever the hand is
    reach = half_length = 0.0
    for name in handles.geoms:
        g = m.geom(name).id
        if int(m.geom_bodyid[g]) == base:
            continue  # palm, mount, camera: not fingers
        R = T_tcp_w[:3, :3] @ d.geom_xmat[g].reshape(3, 3)
        p = T_tcp_w[:3, :3] @ d.geom_xpos[g] + T_tcp_w[:3, 3]
        extent = np.abs(R) @ m.geom_size[g]  # boxes: half-extents along the TCP axes
        reach = max(reach, float(p[2] + extent[2]))
        half_length = max(half_length, float(abs(p[0]) + extent[0]))
    return reach, half_length


class _GraspSwitch:
    """``on_grip`` of a rope scene: hold the vertex between the fingers when they close, let go when they open.

    The vertex held is the one nearest the TCP among those between the fingers: within their
    half-length (plus half an edge) along the TCP x, the rope radius plus 4 mm along the closing
    axis y and their reach plus the rope radius along the approach z. ``info["grasped_vertex"]``
    records it (None when nothing was between the fingers).
    """

    def __init__(self, world: World, handles: GripperHandles, grasp: ropes.RopeGrasp, info: dict[str, Any]) -> None:
        self.world, self.handles, self.grasp, self.info = world, handles, grasp, info
        spacing = grasp.rope.length / (grasp.rope.num_vertices - 1)
        r = grasp.rope.radius
        self.box = np.array([info["finger_half_length"] + spacing / 2, r + 0.004, info["finger_reach"] + r])

    def __call__(self, closed: bool) -> None:
        m, d = self.world.model, self.world.data
        if not closed:
            ropes.set_rope_grasp(m, d, self.grasp, False)
            return
        T_w_tcp = current_tcp(self.world, self.handles)
        p_tcp = (rope_points(self.world, self.grasp.rope) - T_w_tcp[:3, 3]) @ T_w_tcp[:3, :3]
        between = np.flatnonzero(np.all(np.abs(p_tcp) <= self.box, axis=1))
        if len(between) == 0:
            self.info["grasped_vertex"] = None
            return
        k = int(between[np.argmin(np.linalg.norm(p_tcp[between], axis=1))])
        self.grasp = ropes.set_rope_grasp(m, d, self.grasp, True, vertex_index=k)
        self.info["grasped_vertex"] = k


def grasp_tcp(points: NDArray[np.float64], i: int, flip: bool, tcp_height: float) -> Pose:
    """Top-down grasp TCP ``(4, 4)`` at vertex ``i``: x along the rope tangent (reversed if ``flip``),
    z down, fingers closing across the rope; at the vertex in x-y and ``tcp_height`` [m] above the table
    (or the vertex height, if higher)."""
    tangent = ropes.patch_frame(points, i)[:3, 0]
    T = frame_from_axes(points[i], [0.0, 0.0, -1.0], -tangent if flip else tangent)
    T[2, 3] = max(points[i, 2], tcp_height)
    return T


def insert_frames(T_w_slot: Pose, entry: float, height: float) -> Pose:
    """Stage-2 frames ``(2, 4, 4)`` for one slot direction: pre-insert (:data:`PRE_INSERT` above) and insert.

    Insert: the keypoint's origin on the slot's axis ``entry`` [m] before the slot frame's centre
    (at ``-entry`` along its x, outside the clamp), ``height`` [m] below the slot top (negative:
    above), x along the slot's x: the rope beyond the keypoint's +x runs through the slot.
    """
    T_ins = T_w_slot @ translation(-entry, 0.0, -height)
    return np.stack([T_ins @ translation(0.0, 0.0, PRE_INSERT), T_ins])


def side_lengths(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Rope length [m] before and after each vertex along the rope, ``((n,), (n,))``."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    return arc, arc[-1] - arc


def ground_truth(scene: TaskScene) -> list[ActionChain]:
    """Every valid chain (see the module docstring): grasp vertices whose free end fits the slot x
    grasp rotation x slot direction, filtered for gripper and rope collisions."""
    handles = scene.require_gripper()
    info = scene.info
    points, radius = info["points"], info["rope_radius"]
    _, slot_depth, slot_length = info["slot_dimensions"]
    reach = info["finger_reach"]
    entry = slot_length / 2 + info["finger_half_length"] + ENTRY_GAP
    stub_min = entry + STUB_REACH * slot_length / 2
    before, after = side_lengths(points)
    T_base_tcp = np.asarray(handles.T_base_tcp)
    check = scene.world.scratch()
    chains = []
    for i in range(len(points)):
        T_w_patch = ropes.patch_frame(points, i)  # x towards the higher indices
        ends = ((T_w_patch, after[i]), (T_w_patch @ rotation((0, 0, 1), math.pi), before[i]))
        keypoints = [T for T, length in ends if stub_min <= length <= stub_min + STUB_BAND]  # x to the free end
        for flip in (False, True) if keypoints else ():
            T_w_tcp = grasp_tcp(points, i, flip, reach + FINGERTIP_CLEARANCE)
            stage1 = Stage.gripper(STAGE_TEXTS[0], np.stack([pregrasp_pose(T_w_tcp), T_w_tcp]))
            for T_w_slot, T_w_aff in itertools.product(info["T_w_slot_set"], keypoints):
                frames = insert_frames(T_w_slot, entry, slot_depth - radius - FLOOR_GAP)
                chain = ActionChain((stage1, Stage.held(STAGE_TEXTS[1], ROPE, T_w_aff, frames, deformable=True)))
                if _feasible(check, handles.base_body, chain, T_base_tcp, points[max(i - 1, 0) : i + 2], info):
                    chains.append(chain)
    return chains


def _feasible(
    check: World, base: str, chain: ActionChain, T_base_tcp: Pose, held: NDArray[np.float64], info: dict[str, Any]
) -> bool:
    """No gripper penetration of the clamp or table at the grasp and along stage 2 (lead-in and both
    frames), and the held patch ``held`` ``(k, 3)`` clear of the clamp's boxes at both stage-2 frames."""
    grasp_ee, insert_ee = chain.ee_targets(T_base_tcp)
    for T in (grasp_ee[-1], lead_in(insert_ee), *insert_ee):
        check.set_pose(base, T)
        if _penetrating(check, base, (CLAMP, TABLE)):
            return False
    clamp = check.objects[CLAMP]
    for dT in chain.stages[1].object_motion():
        p_w = held @ dT[:3, :3].T + dT[:3, 3]
        p_clamp = (p_w - info["T_w_clamp"][:3, 3]) @ info["T_w_clamp"][:3, :3]
        for g in clamp.geoms:
            p_geom = (p_clamp - g.T_obj_geom[:3, 3]) @ g.T_obj_geom[:3, :3]
            outside = np.linalg.norm(np.maximum(np.abs(p_geom) - np.asarray(g.size[:3]), 0.0), axis=1)
            if np.any(outside < info["rope_radius"]):
                return False
    return True


def _penetrating(world: World, a: str, others: tuple[str, ...]) -> bool:
    """Whether root body ``a`` penetrates any of ``others`` (geom contacts only: ``World.contacts``
    would read a flex contact's geom index -1 as the last geom's)."""
    owners = world.geom_body_names()
    for c in (world.data.contact[k] for k in range(world.data.ncon)):
        if min(c.geom1, c.geom2) >= 0 and c.dist < 0.0:
            pair = {owners[c.geom1], owners[c.geom2]}
            if a in pair and pair & set(others):
                return True
    return False


def check_success(scene: TaskScene, executor: FloatingExecutor | None = None) -> CheckResult:
    """After release: the rope lies in the slot :data:`SETTLE` s later and one second after that."""
    w = scene.world
    info = scene.info
    width, depth, length = info["slot_dimensions"]
    result = CheckResult(False, "not checked")
    for k, wait in enumerate((SETTLE, 1.0)):
        w.step(int(wait / w.model.opt.timestep))
        pts = rope_points(w, info["rope"])
        if not np.all(np.isfinite(pts)):
            return CheckResult(False, "the rope simulation diverged")
        p_slot = (pts - info["T_w_slot"][:3, 3]) @ info["T_w_slot"][:3, :3]
        inside = np.all(np.abs(p_slot[:, :2]) <= [length / 2, width / 2], axis=1)
        inside &= (p_slot[:, 2] <= 0.0) & (p_slot[:, 2] >= -depth)
        figures = {"vertices_in_slot": float(inside.sum()), "settled_s": SETTLE + k}
        if not ropes.rope_in_slot(pts, info["T_w_slot"], width, depth, length):
            when = "after release" if k == 0 else "one second later"
            return CheckResult(False, f"the rope is not in the clamp slot {when}", figures)
        result = CheckResult(True, "the rope lies in the clamp slot", figures)
    return result


def perturb(chain: ActionChain, rng: np.random.Generator, shift: float = 0.03) -> ActionChain:
    """A wrong chain: the stage-2 frames moved ``shift`` [m] sideways (along their y: horizontal and
    perpendicular to the slot), to a random side. Turning them about the vertical at the patch is
    not reliably wrong: the floppy free end still drops into the slot in about one run in five."""
    grasp, insert = chain.stages
    offset = translation(0.0, shift * float(rng.choice([-1.0, 1.0])), 0.0)
    moved = np.stack([T @ offset for T in insert.T_action_seq])
    stage2 = Stage.held(insert.task, insert.manipulated, insert.T_affordance, moved, deformable=insert.deformable)
    return ActionChain((grasp, stage2), chain.score)

"""Stable placement: pick up an object and stand it on a free spot of a cluttered table (two stages).

Scene: one object of the split (bottles, boxes and tripods, drawn evenly over all their instances,
so in proportion 20 : 10 : 5 on train) at a random position and yaw, resting on one of its
``"stable"`` frames (a box lies on a random face; bottles and tripods stand: a tapered bottle on
its side rolls like a cone and does not come to rest), and :data:`NUM_OBSTACLES` clutter obstacles
dropped at random non-overlapping places (footprint discs :data:`GAP` apart), with the floating
gripper parked above.

Stage 1 (gripper, ``T_affordance`` = TCP): ``[pre-grasp, grasp]`` of a verified antipodal grasp
(:func:`comok.worlds.tasks.grasp.feasible_grasps`, obstacles included).
Stage 2 (the object, ``T_affordance`` = one of its ``"stable"`` frames in the world at scene time):
``[pre-place, place]`` top-down: the place frame has its origin on the table (z = 0), z up and any
yaw; the pre-place is :data:`PRE_PLACE` above it.

Ground truth, as a set: feasible grasps x stable frames x free positions (a :data:`GRID` grid over the
placement area whose footprint disc clears every obstacle's by :data:`MARGIN` and which lies at
least :data:`MIN_MOVE` from where the object stands) x :data:`NUM_YAWS` yaws, keeping the chains whose
gripper clears the table at the place pose (task-oriented grasping: a grasp from under the face it
is placed on is useless) and clears table and obstacles at the place pose and along the retreat.
The set is usually tens of thousands of chains; :func:`ground_truth` returns a seeded uniform subsample
of at most :data:`MAX_CHAINS` of them, :func:`placement_set` the whole set in factored form.

Success (DESIGN §4), checked :data:`SETTLE` s after the release and again 1 s later: some stable
frame of the object has its origin within :data:`HEIGHT_TOL` of the table and its z axis within
:data:`TILT_TOL_DEG` of world z; the object touches no obstacle and no longer the gripper; and it has
been placed, i.e. moved at least :data:`MOVED` m or :data:`MOVED_DEG` from its scene pose (a chain that
leaves a standing object where it was has not placed it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain, Stage
from comok.action.examples import rotation, translation
from comok.worlds.assets import ObjectAsset
from comok.worlds.floating import FloatingExecutor
from comok.worlds.gripper import GripperHandles
from comok.worlds.objects import get_asset, num_instances
from comok.worlds.tasks.antipodal import GripperProbe, resting_pose, rigid_inverse, verified_grasps
from comok.worlds.tasks.base import CheckResult, Pose, TaskScene, add_hand, check_seed, check_twice
from comok.worlds.tasks.grasp import executor_opening, feasible_grasps, grasp_stage
from comok.worlds.world import TABLE, TABLE_CENTER, TABLE_HALF, TABLE_Z, World, WorldBuilder

TASK = "stable_placement"
FAMILIES = ("bottle", "box", "tripod")
NUM_OBSTACLES = 5
SETTLE_STEPS = 500  # [steps] after spawning the scene
OBJECT_AREA = ((0.38, 0.58), (-0.2, 0.2))  # [m] x and y ranges of the object's start
AREA = ((0.28, 0.70), (-0.32, 0.32))  # [m] obstacles and placements
GAP = 0.015  # [m] between footprint discs at scene time
MARGIN = 0.01  # [m] between a placed object's footprint and an obstacle's
MIN_MOVE = 0.06  # [m] placements at least this far from the object's start
GRID = 0.03  # [m]
NUM_YAWS = 8
PRE_PLACE = 0.10  # [m]
MAX_CHAINS = 500
SETTLE = 0.5  # [s]
HEIGHT_TOL = 0.01  # [m]
TILT_TOL_DEG = 15.0
MOVED, MOVED_DEG = 0.03, 20.0
TILT_DEG = (75.0, 90.0)  # perturbation: tilt range of the place frame [deg]
RAISE = 0.08  # [m] and its lift, so the tilted object clears the table
OFF_TABLE = 0.8  # [m] perturbation of boxes: the placement moved this far sideways


def footprint_radius(asset: ObjectAsset, T_obj_rest: Pose) -> float:
    """Radius [m] of a disc about the z axis of ``T_obj_rest`` that covers the object when that z
    points up (box corners exactly, round primitives by their end discs)."""
    T_rest_obj = rigid_inverse(T_obj_rest)
    radius = 0.0
    for g in asset.geoms:
        T = T_rest_obj @ g.T_obj_geom
        c, R = T[:3, 3], T[:3, :3]
        if g.kind == "box":
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * g.size[:3]
            reach = float(np.max(np.linalg.norm((c + corners @ R.T)[:, :2], axis=1)))
        elif g.kind in ("cylinder", "capsule"):
            ends = c + np.outer([-1.0, 1.0], R[:, 2] * g.size[1])
            extra = g.size[0] * (2.0 if g.kind == "capsule" else 1.0)
            reach = float(np.max(np.linalg.norm(ends[:, :2], axis=1))) + extra
        else:
            reach = float(np.linalg.norm(c[:2])) + max(g.size)
        radius = max(radius, reach)
    return radius


def _draw_object(rng: np.random.Generator, split: str) -> tuple[str, int]:
    counts = [num_instances(f, split) for f in FAMILIES]
    k = int(rng.integers(sum(counts)))
    for family, n in zip(FAMILIES, counts, strict=True):
        if k < n:
            return family, k
        k -= n
    raise AssertionError("unreachable")


def centred_rest(asset: ObjectAsset, T_obj_rest: Pose) -> Pose:
    """``T_obj_rest`` moved in its x-y plane under the middle of the object's primitives (for footprints)."""
    centre = np.mean([g.T_obj_geom[:3, 3] for g in asset.geoms], axis=0)
    c_rest = rigid_inverse(T_obj_rest) @ np.append(centre, 1.0)
    return T_obj_rest @ translation(float(c_rest[0]), float(c_rest[1]), 0.0)


def sample(seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene:
    """A reproducible scene: the object, up to :data:`NUM_OBSTACLES` obstacles, optional gripper.

    ``info``: ``family``, ``index``, ``face`` (its resting frame), ``object`` (its instance name, the
    family), ``obstacles`` (instance names), ``T_w_obj`` (after settling) and ``obstacle_discs``
    (``(x, y, radius)`` [m] footprint of each obstacle).
    """
    seed = check_seed(seed)
    rng = np.random.default_rng([seed, 13])
    family, index = _draw_object(rng, split)
    asset = get_asset(family, split, index)
    rests = asset.frame("stable").reshape(-1, 4, 4)
    face = int(rng.integers(len(rests)))
    x, y, yaw = rng.uniform(*OBJECT_AREA[0]), rng.uniform(*OBJECT_AREA[1]), rng.uniform(-math.pi, math.pi)
    T_obj_rest = rests[face]
    T_w_obj = resting_pose(T_obj_rest, x, y, yaw)
    discs = [
        (*(T_w_obj @ centred_rest(asset, T_obj_rest))[:2, 3], footprint_radius(asset, centred_rest(asset, T_obj_rest)))
    ]
    placed: list[tuple[str, ObjectAsset, Pose]] = []
    for k, clutter_index in enumerate(rng.permutation(num_instances("clutter", split))[:NUM_OBSTACLES]):
        obstacle = get_asset("clutter", split, int(clutter_index))
        frames = obstacle.frame("stable").reshape(-1, 4, 4)
        T_obs_rest = centred_rest(obstacle, frames[int(rng.integers(len(frames)))])
        r = footprint_radius(obstacle, T_obs_rest)
        for _ in range(50):
            ox, oy = rng.uniform(*AREA[0]), rng.uniform(*AREA[1])
            if all(math.hypot(ox - dx, oy - dy) >= r + dr + GAP for dx, dy, dr in discs):
                T_w_obs = translation(0.0, 0.0, 0.003) @ resting_pose(
                    T_obs_rest, ox, oy, rng.uniform(-math.pi, math.pi)
                )
                placed.append((f"obstacle{k}", obstacle, T_w_obs))
                discs.append((ox, oy, r))
                break
    world, handles = _build(family, asset, T_w_obj, placed, gripper, arm)
    info = {
        "family": family,
        "index": index,
        "face": face,
        "object": family,
        "obstacles": tuple(name for name, _, _ in placed),
        "T_w_obj": world.pose(family),
        "obstacle_discs": tuple(discs[1:]),
    }
    texts = (f"grasp the {family}", f"stand the {family} on a free spot of the table")
    return TaskScene(
        TASK, seed, split, world, handles, f"place the {family} stably on the table", texts,
        ("gripper", family), (family, TABLE), info,
    )  # fmt: skip


def _build(
    family: str,
    asset: ObjectAsset,
    T_w_obj: Pose,
    placed: list[tuple[str, ObjectAsset, Pose]],
    gripper: bool,
    arm: bool,
) -> tuple[World, GripperHandles | None]:
    builder = WorldBuilder()
    builder.add_object(family, asset, T_w_obj)
    for name, obstacle, T_w_obs in placed:
        builder.add_object(name, obstacle, T_w_obs)
    handles = add_hand(builder, gripper, arm)
    world = builder.compile()
    world.step(SETTLE_STEPS)  # the obstacles drop the last 3 mm and everything settles
    return world, handles


def place_frame(x: float, y: float, yaw: float) -> Pose:
    """The place frame: origin at ``(x, y)`` on the table, z up, yawed ``yaw`` [rad]."""
    return resting_pose(np.eye(4), x, y, yaw)


def place_frames(T_w_place: Pose) -> Pose:
    """Stage-2 frames ``(2, 4, 4)``: pre-place :data:`PRE_PLACE` above the place frame, then it."""
    return np.stack([translation(0.0, 0.0, PRE_PLACE) @ T_w_place, T_w_place])


@dataclass(frozen=True, eq=False)
class PlacementSet:
    """The ground-truth set of a scene in factored form.

    Attributes:
        grasps: ``(n_g, 4, 4)`` feasible TCP grasp poses in the world at scene time.
        T_obj_tcp: ``(n_g, 4, 4)`` the same grasps in the object frame.
        openings: ``(n_g,)`` the executor's finger opening [m] at each grasp (also the release opening).
        pairs: ``(n_p, 2)`` (grasp index, stable frame index) whose gripper clears the table when placed.
        positions: per stable frame, ``(n_s, 2)`` free place positions [m].
        yaws: ``(NUM_YAWS,)`` place yaws [rad].
    """

    grasps: Pose
    T_obj_tcp: Pose
    openings: NDArray[np.float64]
    pairs: NDArray[np.int64]
    positions: tuple[NDArray[np.float64], ...]
    yaws: NDArray[np.float64]

    def size_bound(self) -> int:
        """Chains before the obstacle check of the gripper: an upper bound of the set's size."""
        return int(sum(len(self.positions[s]) for _, s in self.pairs) * len(self.yaws))


def placement_set(scene: TaskScene) -> PlacementSet:
    """Feasible grasps, grasp x frame pairs that clear the table, and free positions per frame."""
    handles = scene.require_gripper()
    info = scene.info
    obj = info["object"]
    asset = scene.world.objects[obj]
    verified = verified_grasps(info["family"], scene.split, info["index"])
    feasible = feasible_grasps(scene.world, handles, obj, info["T_w_obj"], verified)
    probe = GripperProbe(scene.world, handles)
    others = [n for n in probe.bodies if n != handles.base_body]
    grasps = np.array([T for _, T in feasible]).reshape(-1, 4, 4)
    T_obj_tcp = verified.T_obj_tcp[[i for i, _ in feasible]].reshape(-1, 4, 4)
    openings = np.array([executor_opening(probe, T, others) for T in grasps])
    rests = asset.frame("stable").reshape(-1, 4, 4)
    pairs = []
    probe.place(obj, translation(0.0, 0.0, 5.0))  # out of the way
    for g in range(len(grasps)):
        for s, T_obj_rest in enumerate(rests):
            T_w_tcp = place_frame(0.5, -0.5, 0.0) @ rigid_inverse(T_obj_rest) @ T_obj_tcp[g]
            if probe.gripper_clear(T_w_tcp, openings[g], (TABLE,)):
                pairs.append((g, s))
    x0, y0 = info["T_w_obj"][:2, 3]
    xs = np.arange(AREA[0][0], AREA[0][1] + 1e-9, GRID)
    ys = np.arange(AREA[1][0], AREA[1][1] + 1e-9, GRID)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
    grid = grid[np.hypot(grid[:, 0] - x0, grid[:, 1] - y0) >= MIN_MOVE]
    positions = []
    for T_obj_rest in rests:
        r = footprint_radius(asset, T_obj_rest)
        free = np.ones(len(grid), bool)
        for ox, oy, orad in info["obstacle_discs"]:
            free &= np.hypot(grid[:, 0] - ox, grid[:, 1] - oy) >= r + orad + MARGIN
        positions.append(grid[free])
    yaws = 2 * math.pi * np.arange(NUM_YAWS) / NUM_YAWS
    return PlacementSet(grasps, T_obj_tcp, openings, np.array(pairs, np.int64).reshape(-1, 2), tuple(positions), yaws)


def _chain(scene: TaskScene, pset: PlacementSet, g: int, s: int, T_w_place: Pose) -> ActionChain:
    obj = scene.info["object"]
    T_w_aff = scene.info["T_w_obj"] @ scene.world.objects[obj].frame("stable").reshape(-1, 4, 4)[s]
    stage1 = grasp_stage(scene.stage_texts[0], pset.grasps[g])
    stage2 = Stage.held(scene.stage_texts[1], obj, T_w_aff, place_frames(T_w_place))
    return ActionChain((stage1, stage2))


def ground_truth(scene: TaskScene, max_chains: int = MAX_CHAINS) -> list[ActionChain]:
    """A seeded uniform subsample (at most ``max_chains``) of the valid set (module docstring)."""
    handles = scene.require_gripper()
    pset = placement_set(scene)
    obj = scene.info["object"]
    rests = scene.world.objects[obj].frame("stable").reshape(-1, 4, 4)
    sizes = np.array([len(pset.positions[s]) * len(pset.yaws) for _, s in pset.pairs], np.int64)
    total = int(sizes.sum())
    if total == 0:
        return []
    starts = np.concatenate([[0], np.cumsum(sizes)])
    probe = GripperProbe(scene.world, handles)
    blockers = [TABLE, *scene.info["obstacles"]]
    rng = np.random.default_rng([scene.seed, 17])
    chains = []
    for flat in rng.permutation(total):
        p = int(np.searchsorted(starts, flat, side="right") - 1)
        g, s = (int(v) for v in pset.pairs[p])
        pos, yaw = divmod(int(flat - starts[p]), len(pset.yaws))
        x, y = pset.positions[s][pos]
        T_w_place = place_frame(float(x), float(y), float(pset.yaws[yaw]))
        T_w_obj = T_w_place @ rigid_inverse(rests[s])
        T_w_tcp = T_w_obj @ pset.T_obj_tcp[g]
        probe.place(obj, T_w_obj)
        if probe.penetrating(obj, scene.info["obstacles"], tol=0.0):
            continue
        retreat = [T_w_tcp @ translation(0.0, 0.0, -d) for d in (0.0, 0.05, 0.10)]
        if all(probe.gripper_clear(T, pset.openings[g], blockers) for T in retreat):
            chains.append(_chain(scene, pset, g, s, T_w_place))
            if len(chains) >= max_chains:
                break
    return chains


def check_success(scene: TaskScene, executor: FloatingExecutor | None = None) -> CheckResult:
    """After release: the object stands on the table, clear of obstacles, :data:`SETTLE` s after the
    release and 1 s later (module docstring)."""
    return check_twice(scene, _standing, SETTLE)


def _pose_judged(scene: TaskScene, T_w_obj: Pose) -> CheckResult:
    """Whether the object at ``T_w_obj`` has been placed and stands, with the figures: the best
    stable frame's index ``face``, its height [m] and tilt [deg], whether it lies over the table top
    (``over_table``, 1 or 0), the move [m] and turn [deg] from the scene pose."""
    info = scene.info
    T_w_rest = T_w_obj @ scene.world.objects[info["object"]].frame("stable").reshape(-1, 4, 4)
    over = np.all(np.abs(T_w_rest[:, :2, 3] - TABLE_CENTER) <= TABLE_HALF[:2], axis=1)  # over the table top
    heights = np.abs(T_w_rest[:, 2, 3] - TABLE_Z)
    tilts = np.degrees(np.arccos(np.clip(T_w_rest[:, 2, 2], -1.0, 1.0)))
    best = int(np.argmin(tilts + 1000.0 * ((heights > HEIGHT_TOL) | ~over)))
    moved = float(np.linalg.norm(T_w_obj[:3, 3] - info["T_w_obj"][:3, 3]))
    cos = (np.trace(info["T_w_obj"][:3, :3].T @ T_w_obj[:3, :3]) - 1.0) / 2.0
    turned = math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))
    figures = {
        "face": best,
        "height_m": float(heights[best]),
        "tilt_deg": float(tilts[best]),
        "moved_m": moved,
        "turned_deg": turned,
        "over_table": float(over[best]),
    }
    failed = _stand_failure(figures)
    if failed == "not placed":
        return CheckResult(False, f"object not placed: it moved only {moved * 1000:.0f} mm", figures)
    if failed == "off the table":
        return CheckResult(False, "object does not stand: placement point off the table", figures)
    if failed is not None:  # tilt or height
        return CheckResult(
            False, f"object does not stand: placement point {heights[best]:.3f} m, tilt {tilts[best]:.0f} deg", figures
        )
    return CheckResult(True, f"object stands on face {best} (tilt {tilts[best]:.1f} deg)", figures)


def _stand_failure(f: dict[str, float]) -> str | None:
    """The first of the standing criteria that :func:`_pose_judged`'s figures fail (one of
    :data:`CRITERIA_FAILURES` but the first and the last), None when the object stands placed."""
    if f["moved_m"] < MOVED and f["turned_deg"] < MOVED_DEG:
        return "not placed"
    if not f["over_table"]:
        return "off the table"
    if f["tilt_deg"] > TILT_TOL_DEG:
        return "tilt"
    if f["height_m"] > HEIGHT_TOL:
        return "height"
    return None


def placement_criteria(scene: TaskScene, chain: ActionChain, scratch: World | None = None) -> CheckResult:
    """The paper's three criteria for a generated placement, judged without physics: the object,
    moved from its scene pose by the last stage's object motion ``T_action[-1] @ inv(T_affordance)``,
    has a stable frame whose origin lies over the table top and within :data:`HEIGHT_TOL` of it (1)
    and whose z axis is within :data:`TILT_TOL_DEG` of world z (2), and penetrates no obstacle (3, to
    any depth, as the ground truth's check); it must also have been moved (:data:`MOVED`). The grasp stage is not
    judged; :func:`check_success` after executing the chain judges the whole of it. ``scratch``: a
    :meth:`World.scratch` of the scene's world to reuse across candidates (the scene is not disturbed)."""
    obj = scene.info["object"]
    place = chain.stages[-1]
    if place.manipulated != obj:
        return CheckResult(False, f"the last stage moves {place.manipulated!r}, not the {obj}")
    T_w_obj = place.object_motion()[-1] @ scene.info["T_w_obj"]
    stands = _pose_judged(scene, T_w_obj)
    if not stands:
        return stands
    check = scratch or scene.world.scratch()
    check.set_pose(obj, T_w_obj)
    if check.penetrating(obj, scene.info["obstacles"], tol=0.0):
        return CheckResult(False, "the placed object penetrates an obstacle", stands.figures)
    return CheckResult(True, "the placement meets the three criteria", stands.figures)


CRITERIA_FAILURES = ("wrong object", "not placed", "off the table", "tilt", "height", "obstacle")
"""What :func:`placement_criteria` can find wrong, in the order it looks (:func:`criterion_failed`)."""


def criterion_failed(result: CheckResult) -> str | None:
    """The first of :data:`CRITERIA_FAILURES` that a :func:`placement_criteria` result failed, from
    its figures; None when it met all three."""
    if result.success:
        return None
    if not result.figures:  # judged before any pose: the last stage moves another object
        return "wrong object"
    return _stand_failure(result.figures) or "obstacle"


def _standing(scene: TaskScene) -> CheckResult:
    w, info = scene.world, scene.info
    obj = info["object"]
    stands = _pose_judged(scene, w.pose(obj))
    if not stands:
        return stands
    touching = [o for o in info["obstacles"] if w.contacts(obj, o)]
    if touching:
        return CheckResult(False, f"object touches {touching[0]}", stands.figures)
    if scene.gripper is not None and w.contacts(obj, scene.gripper.base_body):
        return CheckResult(False, "object still touches the gripper", stands.figures)
    return stands


def perturb(chain: ActionChain, rng: np.random.Generator) -> ActionChain:
    """A wrong chain. Bottles and tripods: the place frames tilted by 75-90 deg about a random
    horizontal axis through the place origin and raised :data:`RAISE`, so the object is let go on
    its edge and falls over. Boxes, which come to rest on some face whatever their tilt: the
    placement moved :data:`OFF_TABLE` sideways, beyond the table's edge."""
    grasp, place = chain.stages
    T_w_place = place.T_action_seq[-1]
    if place.manipulated == "box":
        y = float(T_w_place[1, 3])
        delta = translation(0.0, OFF_TABLE if y >= 0.0 else -OFF_TABLE, 0.0)
        moved = np.stack([delta @ T for T in place.T_action_seq])
    else:
        phi = rng.uniform(0.0, 2 * math.pi)
        tilt = rotation((math.cos(phi), math.sin(phi), 0.0), math.radians(rng.uniform(*TILT_DEG)))
        origin = translation(*T_w_place[:3, 3])
        about_origin = translation(0.0, 0.0, RAISE) @ origin @ tilt @ rigid_inverse(origin)
        moved = np.stack([about_origin @ T for T in place.T_action_seq])
    return ActionChain((grasp, Stage.held(place.task, place.manipulated, place.T_affordance, moved)), chain.score)

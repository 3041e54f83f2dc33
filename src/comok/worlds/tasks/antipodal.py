"""Antipodal grasps of any object built from primitives: analytic candidates, checks, a verified cache.

A grasp is a TCP pose ``T_obj_tcp`` in the object frame (gripper convention: +z approach, fingers
close along ±y, see :mod:`comok.worlds.gripper`). Candidates come from analytic families per
primitive:

- cylinder / capsule: the closing line crosses the axis at right angles, at up to three heights
  along it and closing azimuths every 30 deg; a cylinder no longer than :data:`MAX_WIDTH` is also
  grasped across its two end faces, near the rim;
- box / ellipsoid: across each pair of opposite faces (principal axes) no wider than :data:`MAX_WIDTH`,
  at the centre and, on long faces, at two offsets along the face;
- sphere: through the centre.

For every closing axis the approach turns about it in 30 deg steps (the rotations about the closing
axis); an approach is kept when it points at least :data:`MIN_DESCENT_DEG` below horizontal in one of
the object's resting poses (its ``"stable"`` frames; the canonical pose if it has none). The physics
check lifts along the approach axis, so flatter approaches cannot pass it.

The candidates are then checked on the whole object (other primitives may occlude the one a
candidate came from):

1. antipodal: rays cast along the closing line from both open fingers must hit surfaces at most
   :data:`MAX_WIDTH` apart, centred on the TCP within 5 mm, whose outward normals lie within
   :data:`FRICTION_ANGLE_DEG` of the closing axis (opposed within the friction cone);
2. de-duplicated: contact midpoints within 4 mm and approach and closing axes within 12 deg;
3. kinematic: in the resting pose where it comes most steeply from above, the gripper opened to the
   grasp width + 12 mm clears the object and the table at the pre-grasp and grasp poses;
4. physics: up to :data:`MAX_PHYSICS` well-spread candidates (farthest-point order in SE(3); for an
   object with several resting frames :data:`PER_REST_MIN` per frame, e.g. 30 for a box) go
   through :meth:`~comok.worlds.tasks.grasping.GraspTester.check` (close, lift, shake) in that pose.
   Each passing grasp also gives its twin, turned 180 deg about the approach (the fingers swapped,
   which the symmetric gripper does not notice), when the twin passes the kinematic check.

:func:`verified_grasps` runs this once per instance: cached per process and, when
``$COMOK_CACHE_DIR`` is set, on disk (:mod:`comok.worlds.tasks.cache`, entries
:func:`encode_verified` / :func:`decode_verified`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.worlds.assets import Geom, ObjectAsset
from comok.worlds.gripper import GripperHandles
from comok.worlds.mj import pose_to_pos_quat, require_mujoco
from comok.worlds.tasks.base import CheckResult
from comok.worlds.tasks.cache import Arrays, decode_results, disk_cached, encode_results
from comok.worlds.tasks.grasping import OBJ, GraspTester, pregrasp_pose
from comok.worlds.world import OBJECT_GROUP, World

Pose = NDArray[np.float64]
MAX_WIDTH = 0.08  # [m] widest antipodal pair the 0.085 m stroke may close on
MIN_WIDTH = 0.004  # [m]
FRICTION_ANGLE_DEG = 20.0  # contact normal within this of the closing axis (friction 1.0 allows 45)
MIN_DESCENT_DEG = 30.0  # approach at least this far below horizontal in some resting pose
FACE_DEPTH = 0.018  # [m] TCP depth behind the entry face of box, rim and cap grasps
OPEN_CLEARANCE = 0.012  # [m] pre-grasp opening beyond the grasp width for the kinematic check
MAX_PHYSICS = 14  # candidates per object that go through the physics check
PER_REST_MIN = 5  # and at least this many per resting frame of an object with several
STEP = math.radians(30.0)
_RAY_START = 0.044  # [m] ray origins: just outside the fully open pads (0.0425 m from the TCP)


def rigid_inverse(T: Pose) -> Pose:
    """Inverse of one rigid transform ``(4, 4)`` (numpy, no torch round trip)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def resting_frames(asset: ObjectAsset) -> Pose:
    """``(n, 4, 4)`` frames whose z points up when the object rests on them: ``"stable"``, else
    ``"bottom"``, else the object frame itself."""
    for name in ("stable", "bottom"):
        if name in asset.frames:
            return np.asarray(asset.frames[name], dtype=np.float64).reshape(-1, 4, 4)
    return np.eye(4)[None]


def resting_pose(T_obj_rest: Pose, x: float = 0.5, y: float = 0.0, yaw: float = 0.0) -> Pose:
    """``T_w_obj`` with the resting frame ``T_obj_rest`` on the table at ``(x, y, 0)`` [m], yawed [rad]."""
    T_w_rest = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T_w_rest[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T_w_rest[:3, 3] = (x, y, 0.0)
    return T_w_rest @ rigid_inverse(T_obj_rest)


def descents(T_obj_tcp: Pose, rests: Pose) -> NDArray[np.float64]:
    """Sine of the approach's angle below horizontal, ``(n, n_rest)``, for each grasp ``(n, 4, 4)``
    in each resting pose ``(n_rest, 4, 4)``."""
    approach = T_obj_tcp[:, :3, 2]  # (n, 3) in the object frame
    up = rests[:, :3, 2]  # (n_rest, 3): world z in the object frame when resting on that frame
    return np.asarray(-(approach @ up.T), dtype=np.float64)


def _frame(p: NDArray[np.float64], y: NDArray[np.float64], a: NDArray[np.float64]) -> Pose:
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, a), y, a], axis=1)
    T[:3, 3] = p
    return T


def _approaches(y: NDArray[np.float64], up: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    """Approach directions perpendicular to ``y`` every 30 deg that descend steeply enough in a resting pose."""
    e1 = np.cross(y, [0.0, 0.0, 1.0] if abs(y[2]) < 0.9 else [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(y, e1)
    limit = math.sin(math.radians(MIN_DESCENT_DEG)) - 1e-6
    dirs = [math.cos(k * STEP) * e1 + math.sin(k * STEP) * e2 for k in range(12)]
    return [a for a in dirs if float(np.max(-(up @ a))) >= limit]


def _support(axes: NDArray[np.float64], half: Iterable[float], d: NDArray[np.float64]) -> float:
    """Half extent of a box (``axes`` (3, 3) columns, half-extents ``half``) along unit direction ``d``."""
    return float(sum(abs(float(axes[:, i] @ d)) * h for i, h in enumerate(half)))


def primitive_grasps(asset: ObjectAsset) -> Pose:
    """Analytic candidates ``(n, 4, 4)`` of every primitive (module docstring), before any check."""
    up = resting_frames(asset)[:, :3, 2]
    out: list[Pose] = []
    for g in asset.geoms:
        out += _geom_grasps(g, up)
    return np.stack(out) if out else np.zeros((0, 4, 4))


def _geom_grasps(g: Geom, up: NDArray[np.float64]) -> list[Pose]:
    R, c = g.T_obj_geom[:3, :3], g.T_obj_geom[:3, 3]
    out: list[Pose] = []
    if g.kind in ("cylinder", "capsule"):
        r, h = g.size[0], g.size[1]
        axis = R[:, 2]
        if 2 * r <= MAX_WIDTH:
            n_t = int(np.clip(round(2 * h / 0.03) + 1, 1, 3))
            heights = np.linspace(-h + 0.006, h - 0.006, n_t) if h > 0.006 else np.zeros(1)
            for k in range(6):  # closing azimuths over 180 deg; the other half are the twins
                y = math.cos(k * STEP) * R[:, 0] + math.sin(k * STEP) * R[:, 1]
                out += [_frame(c + t * axis, y, a) for a in _approaches(y, up) for t in heights]
        if g.kind == "cylinder" and 2 * h <= MAX_WIDTH and r > FACE_DEPTH:
            for a in _approaches(axis, up):
                out.append(_frame(c - (r - FACE_DEPTH) * a, axis, a))
    elif g.kind in ("box", "ellipsoid"):
        half = g.size[:3]
        for i in range(3):
            if not MIN_WIDTH <= 2 * half[i] <= MAX_WIDTH:
                continue
            y = R[:, i]
            for a in _approaches(y, up):
                x = np.cross(y, a)
                if g.kind == "ellipsoid":
                    out.append(_frame(c, y, a))
                    continue
                s_a, s_x = _support(R, half, a), _support(R, half, x)
                p = c - a * (s_a - min(FACE_DEPTH, s_a))
                offsets = (0.0, -(s_x - 0.015), s_x - 0.015) if s_x > 0.03 else (0.0,)
                out += [_frame(p + o * x, y, a) for o in offsets]
    elif g.kind == "sphere" and 2 * g.size[0] <= MAX_WIDTH:
        for y in np.eye(3):
            out += [_frame(c, y, a) for a in _approaches(y, up)]
    return out


def antipodal_width(world: World, T_w_tcp: Pose, body: str = OBJ) -> float | None:
    """Width [m] of the antipodal contact pair on the closing line of ``T_w_tcp``, or None when the
    pair is missing, too wide or narrow, off-centre (> 5 mm) or outside the friction cone."""
    mujoco = require_mujoco()
    groups = np.zeros(6, np.uint8)
    groups[OBJECT_GROUP] = 1
    geomid, normal = np.zeros(1, np.int32), np.zeros(3)
    p, y = T_w_tcp[:3, 3], T_w_tcp[:3, 1]
    cos_cone = math.cos(math.radians(FRICTION_ANGLE_DEG))
    target = world.body_id(body)
    hits = []
    for side in (1.0, -1.0):
        origin = p + side * _RAY_START * y
        dist = mujoco.mj_ray(world.model, world.data, origin, -side * y, groups, 1, -1, geomid, normal)
        if dist < 0 or int(world.model.body_rootid[world.model.geom_bodyid[geomid[0]]]) != target:
            return None
        if float(normal @ (side * y)) < cos_cone:
            return None
        hits.append(origin - side * y * dist)
    width = float((hits[0] - hits[1]) @ y)
    centre = float(((hits[0] + hits[1]) / 2 - p) @ y)
    if not MIN_WIDTH <= width <= MAX_WIDTH or abs(centre) > 0.005:
        return None
    return width


class GripperProbe:
    """Kinematic collision queries on a private copy of a world's state.

    Place free bodies and the gripper (a TCP pose and a finger opening), then ask whether one root
    body penetrates others. Nothing is simulated; the source world is not touched.
    """

    def __init__(self, world: World, handles: GripperHandles) -> None:
        mujoco = require_mujoco()
        self.world = world.scratch()
        self.handles = handles
        self.T_tcp_base = rigid_inverse(np.asarray(handles.T_base_tcp))
        m = self.world.model
        owners = self.world.geom_body_names()
        self._names = sorted(set(owners))
        self.bodies: tuple[str, ...] = tuple(self._names)
        """Every root body that owns a geom (instance names, the table, the gripper base, the floor)."""
        self._index = {n: i for i, n in enumerate(self._names)}
        self._masks: dict[tuple[str, ...], NDArray[np.bool_]] = {}
        self._owner = np.array([self._names.index(n) for n in owners], np.int64)
        self._fingers = [
            int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]) for j in handles.finger_joints
        ]

    def place(self, name: str, T_w_body: Pose) -> None:
        """Put free body ``name`` at ``T_w_body`` (takes effect at the next query)."""
        m = self.world.model
        joint = int(m.body_jntadr[self.world.body_id(name)])
        adr = int(m.jnt_qposadr[joint])
        pos, quat = pose_to_pos_quat(T_w_body)
        self.world.data.qpos[adr : adr + 7] = np.concatenate([pos, quat])

    def gripper(self, T_w_tcp: Pose, opening: float) -> None:
        """Put the gripper's TCP at ``T_w_tcp`` with the fingers ``opening`` [m] apart."""
        self.place(self.handles.base_body, T_w_tcp @ self.T_tcp_base)
        self.world.data.qpos[self._fingers] = min(opening, self.handles.open_ctrl) / 2

    def _mask(self, names: Iterable[str]) -> NDArray[np.bool_]:
        key = tuple(names)
        if key not in self._masks:
            mask = np.zeros(len(self._names), bool)
            mask[[self._index[n] for n in key if n in self._index]] = True
            self._masks[key] = mask
        return self._masks[key]

    def penetrating(self, a: str, others: Iterable[str], tol: float = 1e-4) -> bool:
        """Whether root body ``a`` penetrates any of ``others`` by more than ``tol`` [m] now."""
        mujoco = require_mujoco()
        m, d = self.world.model, self.world.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        if d.ncon == 0:
            return False
        deep = np.asarray(d.contact.dist) < -tol
        if not deep.any():
            return False
        own = self._owner[np.asarray(d.contact.geom).reshape(-1, 2)[deep]]
        ia, other = self._index[a], self._mask(others)
        return bool(np.any(((own[:, 0] == ia) & other[own[:, 1]]) | ((own[:, 1] == ia) & other[own[:, 0]])))

    def gripper_clear(self, T_w_tcp: Pose, opening: float, others: Iterable[str], tol: float = 1e-4) -> bool:
        """Whether the gripper at ``T_w_tcp``, opened ``opening`` [m], penetrates none of ``others``."""
        self.gripper(T_w_tcp, opening)
        return not self.penetrating(self.handles.base_body, others, tol)


def farthest_order(poses: Pose, first: int = 0, metres_per_rad: float = 0.03) -> list[int]:
    """Indices of ``poses`` ``(n, 4, 4)`` in farthest-point order from ``first``; the distance of two
    poses is their translation [m] plus ``metres_per_rad`` times their rotation angle."""
    n = len(poses)
    if n == 0:
        return []

    def dist_to(i: int) -> NDArray[np.float64]:
        cos = (np.einsum("ij,nij->n", poses[i, :3, :3], poses[:, :3, :3]) - 1.0) / 2.0
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        return np.asarray(np.linalg.norm(poses[:, :3, 3] - poses[i, :3, 3], axis=1) + metres_per_rad * angle)

    order = [first]
    dist = dist_to(first)
    while len(order) < n:
        nxt = int(np.argmax(dist))
        if dist[nxt] <= 0.0:
            break
        order.append(nxt)
        dist = np.minimum(dist, dist_to(nxt))
    return order


def _is_duplicate(T: Pose, kept: list[Pose]) -> bool:
    cos12 = math.cos(math.radians(12.0))
    return any(
        np.linalg.norm(T[:3, 3] - K[:3, 3]) < 0.004 and T[:3, 2] @ K[:3, 2] > cos12 and abs(T[:3, 1] @ K[:3, 1]) > cos12
        for K in kept
    )


@dataclass(frozen=True, eq=False)
class VerifiedGrasps:
    """Physics-checked grasps of one object instance.

    Attributes:
        T_obj_tcp: ``(n, 4, 4)`` grasps that passed (with their 180-deg twins), object frame.
        width: ``(n,)`` antipodal width [m] of each.
        tested: ``(m, 4, 4)`` the candidates that went through the physics check.
        results: ``m`` check results, in the order of ``tested``.
        num_candidates: How many analytic candidates there were before any check.
    """

    T_obj_tcp: Pose
    width: NDArray[np.float64]
    tested: Pose
    results: tuple[CheckResult, ...]
    num_candidates: int

    def __post_init__(self) -> None:
        for array in (self.T_obj_tcp, self.width, self.tested):
            array.setflags(write=False)  # shared through the cache

    def __len__(self) -> int:
        return int(self.T_obj_tcp.shape[0])


def verify_asset(asset: ObjectAsset, max_physics: int = MAX_PHYSICS) -> VerifiedGrasps:
    """Run the whole pipeline of the module docstring on ``asset``."""
    rests = resting_frames(asset)
    testers: dict[int, tuple[GraspTester, GripperProbe]] = {}

    def tester(k: int) -> tuple[GraspTester, GripperProbe]:
        if k not in testers:
            t = GraspTester(asset, resting_pose(rests[k]))
            testers[k] = (t, GripperProbe(t.world, t.handles))
        return testers[k]

    raw = primitive_grasps(asset)
    desc = descents(raw, rests) if len(raw) else np.zeros((0, len(rests)))
    ray_world = tester(0)[0]
    kept: list[Pose] = []
    info: list[tuple[float, int]] = []  # (width, resting frame)
    for T, d in zip(raw, desc, strict=True):
        width = antipodal_width(ray_world.world, ray_world.T_w_obj @ T)
        if width is None or _is_duplicate(T, kept):
            continue
        k = int(np.argmax(d))
        if _kinematic_ok(tester(k), T, width):
            kept.append(T)
            info.append((width, k))
    if not kept:
        return VerifiedGrasps(np.zeros((0, 4, 4)), np.zeros(0), np.zeros((0, 4, 4)), (), len(raw))
    poses = np.stack(kept)
    chosen = _spread_selection(poses, np.array([k for _, k in info]), rests, max_physics)
    grasps, widths, results = [], [], []
    twin = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 deg about the approach axis
    for i in chosen:
        width, k = info[i]
        t, probe = tester(k)
        result = t.check(poses[i])
        results.append(result)
        if not result:
            continue
        grasps.append(poses[i])
        widths.append(width)
        if _kinematic_ok((t, probe), poses[i] @ twin, width):
            grasps.append(poses[i] @ twin)
            widths.append(width)
    return VerifiedGrasps(
        np.stack(grasps) if grasps else np.zeros((0, 4, 4)),
        np.asarray(widths, dtype=np.float64),
        poses[chosen],
        tuple(results),
        len(raw),
    )


def _spread_selection(poses: Pose, rest_of: NDArray[np.int64], rests: Pose, max_physics: int) -> list[int]:
    """Which candidates go to physics: per resting frame, the farthest-point order (from the most
    top-down one) of the candidates checked in it, up to ``max(PER_REST_MIN, max_physics // n_rest)``
    each (``max_physics`` for an object with one resting frame)."""
    n_rest = len(rests)
    quota = max_physics if n_rest == 1 else max(PER_REST_MIN, max_physics // n_rest)
    chosen: list[int] = []
    for k in range(n_rest):
        idx = np.flatnonzero(rest_of == k)
        if len(idx):
            first = int(np.argmax(descents(poses[idx], rests[k : k + 1])[:, 0]))
            chosen += [int(idx[j]) for j in farthest_order(poses[idx], first)[:quota]]
    return chosen


def _kinematic_ok(tester: tuple[GraspTester, GripperProbe], T_obj_tcp: Pose, width: float) -> bool:
    t, probe = tester
    T_w_tcp = t.T_w_obj @ T_obj_tcp
    opening = min(width + OPEN_CLEARANCE, t.handles.open_ctrl)
    return all(probe.gripper_clear(T, opening, (OBJ, "table")) for T in (T_w_tcp, pregrasp_pose(T_w_tcp)))


def encode_verified(v: VerifiedGrasps) -> dict[str, NDArray[Any]]:
    """``v`` as arrays for the disk cache: ``T_obj_tcp``, ``width``, ``tested`` (float64),
    ``num_candidates`` (0-d int64) and ``results_*`` (:func:`~comok.worlds.tasks.cache.encode_results`)."""
    return {
        "T_obj_tcp": np.asarray(v.T_obj_tcp, dtype=np.float64),
        "width": np.asarray(v.width, dtype=np.float64),
        "tested": np.asarray(v.tested, dtype=np.float64),
        "num_candidates": np.array(v.num_candidates, dtype=np.int64),
        **encode_results(v.results),
    }


def decode_verified(arrays: Arrays) -> VerifiedGrasps:
    """The exact inverse of :func:`encode_verified`."""
    T, width, tested = (np.array(arrays[k], dtype=np.float64) for k in ("T_obj_tcp", "width", "tested"))
    results = decode_results(arrays)
    if T.shape[1:] != (4, 4) or tested.shape[1:] != (4, 4) or width.shape != T.shape[:1] or len(results) != len(tested):
        raise ValueError("inconsistent VerifiedGrasps arrays")
    return VerifiedGrasps(T, width, tested, results, int(arrays["num_candidates"]))


@lru_cache(maxsize=256)
@disk_cached(encode_verified, decode_verified)
def verified_grasps(family: str, split: str, index: int) -> VerifiedGrasps:
    """The physics-checked antipodal grasps of instance (family, split, index), cached per process
    and in ``$COMOK_CACHE_DIR`` when set (:mod:`comok.worlds.tasks.cache`)."""
    from comok.worlds.objects import get_asset

    return verify_asset(get_asset(family, split, index))

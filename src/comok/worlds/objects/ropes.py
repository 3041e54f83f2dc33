"""Deformable ropes (MuJoCo 4 flex cables), their grasp model and the cable-insertion success check.

A rope is not an :class:`~comok.worlds.assets.ObjectAsset`: :func:`make` returns its
:class:`RopeParams` and :func:`add_rope` puts it into an ``mujoco.MjSpec``. Parameters (uniform
per instance; train and held-out use disjoint seed streams):

| name | range | meaning |
|---|---|---|
| length | 0.25 - 0.5 | rope length [m] |
| radius | 0.003 - 0.006 | rope radius [m] (collision capsule radius of the flex) |
| bending_stiffness | 1e-5 - 6e-5 | ``E I`` [N m^2], as thin electrical cables |
| damping | 0.002 - 0.02 | Rayleigh damping of the elasticity [s] |

The flex's Young's modulus follows as ``E = 4 E I / (pi r^4)`` (circular section), the mass from a
density of 1100 kg/m^3 (rubber-sheathed cable). Bending stiffness rather than Young's modulus is
drawn so that thickness and floppiness vary independently: every instance sags like a cable (its
bending length ``(E I / (rho g A))^(1/3)`` stays below 7 cm), none behaves like a rod.

**How the flex is built (MuJoCo 4).** ``<composite>`` and the cable plugin are gone. A rope is a
1D ``<flexcomp type="grid" dim="1" count="n 1 1">`` with ``<edge equality="true"/>`` (inextensible
edges, stiff ``solref``) and ``<elasticity young=... damping=...>`` (discrete elastic rod bending
and torsion). ``MjsBody.make_flex`` takes no elasticity arguments, and the per-edge twist bodies
and hinges the rod model needs are only generated while the flexcomp macro expands (setting
``young`` afterwards leaves a rod without them), so :func:`add_rope` parses a one-flexcomp MJCF
snippet with ``mujoco.MjSpec.from_string`` and merges it with ``spec.attach(child, frame=...,
prefix=f"{name}/")``. Each vertex gets a body ``{name}/rope_<i>`` with three slide joints; the
twist bodies ``{name}/rope_twist_<j>`` hang under the world body.

**Physics.** Rod elasticity needs ``integrator="discrete"`` (Euler at 2 ms diverges within a few
steps: the twist joints have a tiny polar inertia). :func:`configure_rope_physics` sets it and the
Newton solver; the default timestep 0.002 s is then stable. Every scene with a rope must call it.

**Grasp model.** Frictional pinching of a thin flex between rigid fingers is unreliable in
simulation, so a rope grasp uses the standard shortcut: when the fingers close, ``connect``
equalities attach the grasped patch (vertex ``i`` and ``half_span`` neighbours each side) to the
gripper body at their current offsets; opening deactivates them. :func:`add_rope_grasp_equality`
adds them, inactive, at build time; :func:`set_rope_grasp` closes (optionally at another vertex)
and opens the grasp at run time. Holding three consecutive vertices also holds the tangent, so
the patch frame follows the gripper.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from comok.errors import InvalidInputError, UnknownNameError
from comok.worlds.assets import SPLITS, family_rng
from comok.worlds.mj import mat_to_wxyz, require_mujoco

Pose = NDArray[np.float64]
FAMILY = "rope"
NUM_INSTANCES = {"train": 24, "heldout": 3}
PARAM_SPACE: dict[str, tuple[float, float]] = {
    "length": (0.25, 0.5),
    "radius": (0.003, 0.006),
    "bending_stiffness": (1e-5, 6e-5),
    "damping": (0.002, 0.02),
}
DENSITY = 1100.0  # [kg/m^3]
SEGMENT_LENGTH = 0.0125  # target edge length [m]
RGBA = (0.85, 0.35, 0.12, 1.0)
EDGE_SOLREF = (0.004, 1.0)  # stiff inextensibility: time constant = 2 timesteps at 2 ms
EDGE_SOLIMP = (0.95, 0.99, 0.001, 0.5, 2.0)
GRASP_SOLREF = (0.004, 1.0)  # a firm pinch: the held patch follows the gripper body


@dataclass(frozen=True)
class RopeParams:
    """One rope instance.

    Attributes:
        split: ``"train"`` or ``"heldout"``.
        index: Instance index within its split.
        length: Rope length [m].
        radius: Rope radius [m].
        bending_stiffness: Bending stiffness ``E I`` [N m^2].
        damping: Rayleigh damping of the elasticity [s].
        density, friction: Material density [kg/m^3]; sliding friction coefficient of the flex.
        segment_length: Target edge length [m]; the vertex count is derived from it.
    """

    split: str
    index: int
    length: float
    radius: float
    bending_stiffness: float
    damping: float
    density: float = DENSITY
    friction: float = 1.0
    segment_length: float = SEGMENT_LENGTH

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise InvalidInputError("split", f"unknown split {self.split!r}", f"use one of {SPLITS}")
        for key in ("length", "radius", "bending_stiffness", "density", "segment_length", "damping"):
            value = getattr(self, key)
            if not (math.isfinite(value) and (value > 0 or (key == "damping" and value == 0))):
                raise InvalidInputError(key, f"must be finite and > 0, got {value}")
        if self.segment_length < 2 * self.radius:
            raise InvalidInputError("segment_length", f"{self.segment_length} m is shorter than the rope diameter")

    @property
    def name(self) -> str:
        """Stable identifier, e.g. ``"rope-train-003"``."""
        return f"{FAMILY}-{self.split}-{self.index:03d}"

    @property
    def num_vertices(self) -> int:
        """Number of flex vertices (edges are ``length / (num_vertices - 1)`` long)."""
        return max(8, round(self.length / self.segment_length) + 1)

    @property
    def mass(self) -> float:
        """Total mass [kg]."""
        return self.density * math.pi * self.radius**2 * self.length

    @property
    def young(self) -> float:
        """Young's modulus [Pa] of the flex elasticity giving :attr:`bending_stiffness` for a circular section."""
        return 4 * self.bending_stiffness / (math.pi * self.radius**4)

    @property
    def params(self) -> dict[str, float]:
        """The sampled shape/material parameters by name (the keys of :data:`PARAM_SPACE`)."""
        return {k: float(getattr(self, k)) for k in PARAM_SPACE}


def make(split: str, index: int) -> RopeParams:
    """Rope ``index`` of ``split`` (deterministic)."""
    if split in SPLITS and not 0 <= index < (n := NUM_INSTANCES[split]):
        raise InvalidInputError("index", f"rope has {n} {split} instances, got index {index}", f"use 0..{n - 1}")
    rng = family_rng(FAMILY, split, index)
    p = {k: float(rng.uniform(lo, hi)) for k, (lo, hi) in PARAM_SPACE.items()}
    return RopeParams(split=split, index=index, **p)


@dataclass(frozen=True)
class RopeHandles:
    """Names of one rope in a compiled model.

    Attributes:
        name: The name given to :func:`add_rope` (prefix of everything below).
        flex_name: Name of the flex.
        body_names: Vertex body names, in order from one end (vertex 0) to the other.
        twist_joint_names: Per-edge twist hinge joints of the rod model (their state is part of the rope's).
        length, radius: Rope length and radius [m].
    """

    name: str
    flex_name: str
    body_names: tuple[str, ...]
    twist_joint_names: tuple[str, ...]
    length: float
    radius: float

    @property
    def num_vertices(self) -> int:
        """Number of vertices."""
        return len(self.body_names)


def configure_rope_physics(spec: Any) -> None:
    """Set the solver options a scene with ropes needs: discrete integrator (rod elasticity) and Newton."""
    mujoco = require_mujoco()
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_DISCRETE
    spec.option.solver = mujoco.mjtSolver.mjSOL_NEWTON


def _fmt(*values: Any) -> str:
    return " ".join(f"{float(v):.17g}" for v in np.ravel(values))


def _rope_mjcf(params: RopeParams, pos: NDArray[np.float64], quat: NDArray[np.float64], group: int) -> str:
    n = params.num_vertices
    return f"""<mujoco><worldbody>
    <flexcomp name="rope" type="grid" dim="1" count="{n} 1 1" spacing="{_fmt(params.length / (n - 1), 1, 1)}"
              radius="{_fmt(params.radius)}" mass="{_fmt(params.mass)}" group="{group}"
              rgba="{_fmt(RGBA)}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">
      <contact condim="3" friction="{_fmt(params.friction, 0.005, 0.0001)}" selfcollide="none"/>
      <edge equality="true" solref="{_fmt(EDGE_SOLREF)}" solimp="{_fmt(EDGE_SOLIMP)}"/>
      <elasticity young="{_fmt(params.young)}" damping="{_fmt(params.damping)}"/>
    </flexcomp>
</worldbody></mujoco>"""


def add_rope(
    spec: Any, name: str, params: RopeParams, T_w_start: Pose, direction: ArrayLike | None = None, *, group: int = 2
) -> RopeHandles:
    """Add a straight rope to ``spec`` (see the module docstring for the mechanism).

    Args:
        spec: The ``mujoco.MjSpec`` of the scene; call :func:`configure_rope_physics` on it too.
        name: Unique rope name; every element it creates is prefixed ``{name}/``.
        params: The rope instance.
        T_w_start: Shape ``(4, 4)``; its origin is the centre of vertex 0 [m] (for a rope lying on a
            table at height ``h`` use ``z = h + radius``).
        direction: Shape ``(3,)``, world direction from vertex 0 to the last vertex; defaults to the
            x axis of ``T_w_start``.
        group: Geom group of the flex (objects use 2).

    Returns:
        The :class:`RopeHandles` naming the flex, its vertex bodies and twist joints.
    """
    mujoco = require_mujoco()
    T_w_start = np.asarray(T_w_start, dtype=np.float64)
    if T_w_start.shape != (4, 4) or not np.all(np.isfinite(T_w_start)):
        raise InvalidInputError("T_w_start", f"must be a finite (4, 4) pose, got shape {T_w_start.shape}")
    x_axis = T_w_start[:3, 0] if direction is None else np.asarray(direction, dtype=np.float64).reshape(3)
    if not np.linalg.norm(x_axis) > 1e-9:
        raise InvalidInputError("direction", "must be a non-zero 3-vector")
    T_w_rope = patch_frame(np.stack([np.zeros(3), x_axis]), 0)  # x along the rope, z up-ish
    centre = T_w_start[:3, 3] + T_w_rope[:3, 0] * params.length / 2  # the grid is centred on its pos
    child = mujoco.MjSpec.from_string(_rope_mjcf(params, centre, mat_to_wxyz(T_w_rope[:3, :3]), group))
    spec.attach(child, frame=spec.worldbody.add_frame(), prefix=f"{name}/")
    n = params.num_vertices
    twist = (*(f"{name}/rope_twist_{j}" for j in range(n - 2)), f"{name}/rope_twist")
    return RopeHandles(
        name=name,
        flex_name=f"{name}/rope",
        body_names=tuple(f"{name}/rope_{i}" for i in range(n)),
        twist_joint_names=twist,
        length=params.length,
        radius=params.radius,
    )


def rope_points(model: Any, data: Any, handles: RopeHandles) -> NDArray[np.float64]:
    """World positions [m] of the rope's vertices in order, Shape ``(n, 3)`` (valid after a forward pass)."""
    mujoco = require_mujoco()
    fid = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, handles.flex_name))
    if fid < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_FLEX, i) for i in range(model.nflex)]
        raise UnknownNameError("flex", handles.flex_name, names)
    adr, num = int(model.flex_vertadr[fid]), int(model.flex_vertnum[fid])
    return np.array(data.flexvert_xpos[adr : adr + num], dtype=np.float64)


def nearest_vertex(points: ArrayLike, p_w: ArrayLike) -> int:
    """Index of the vertex in ``points`` (Shape ``(n, 3)``) closest to the point ``p_w`` (Shape ``(3,)``)."""
    pts = np.asarray(points, dtype=np.float64)
    return int(np.argmin(np.linalg.norm(pts - np.asarray(p_w, dtype=np.float64), axis=1)))


def patch_frame(points: ArrayLike, i: int) -> Pose:
    """Frame ``T_w_patch`` of the local rope patch at vertex ``i``, Shape ``(4, 4)``.

    Origin at vertex ``i``; x along the rope tangent (towards higher indices, central difference
    inside, one-sided at the ends); z the world up direction made orthogonal to x (x cross world y
    if the tangent is vertical); y = z cross x. This is the rope's ``T_affordance`` when grasped at ``i``.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or (n := len(pts)) < 2:
        raise InvalidInputError("points", f"must have shape (n >= 2, 3), got {pts.shape}")
    if not -n <= i < n:
        raise InvalidInputError("i", f"vertex index {i} out of range for {n} vertices", f"use 0..{n - 1}")
    i %= n
    tangent = pts[min(i + 1, n - 1)] - pts[max(i - 1, 0)]
    if not np.linalg.norm(tangent) > 1e-12:
        raise InvalidInputError("points", f"degenerate tangent at vertex {i} (coincident neighbours)")
    x_axis = tangent / np.linalg.norm(tangent)
    z_axis = np.array([0.0, 0.0, 1.0]) - x_axis[2] * x_axis
    if np.linalg.norm(z_axis) < 1e-6:
        z_axis = np.cross(x_axis, [0.0, 1.0, 0.0])
    z_axis /= np.linalg.norm(z_axis)
    T = np.eye(4)
    T[:3, :3] = np.stack([x_axis, np.cross(z_axis, x_axis), z_axis], axis=1)
    T[:3, 3] = pts[i]
    return T


def rope_in_slot(
    points: ArrayLike,
    T_w_slot: Pose,
    slot_width: float,
    slot_depth: float,
    slot_length: float,
    *,
    min_coverage: float = 0.5,
    resolution: float = 0.002,
) -> bool:
    """Whether the rope lies in the clamp slot (the cable-insertion success check).

    The slot volume, in the slot frame (origin at the centre of the top opening, z up, x along the
    slot), is ``|x| <= slot_length / 2``, ``|y| <= slot_width / 2``, ``-slot_depth <= z <= 0``. The
    rope's centre line (the polyline through ``points``, resampled every ``resolution`` [m]) must
    lie inside it along at least ``min_coverage`` of the slot's length.

    Args:
        points: Shape ``(n, 3)``, rope vertices in the world frame [m], in order.
        T_w_slot: Shape ``(4, 4)``, the clamp's ``"slot"`` frame in the world.
        slot_width, slot_depth, slot_length: Slot dimensions [m] (``clamps.slot_dimensions``).
        min_coverage: Fraction in (0, 1] of the slot length the rope must occupy.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        raise InvalidInputError("points", f"must have shape (n >= 2, 3), got {pts.shape}")
    if not 0 < min_coverage <= 1:
        raise InvalidInputError("min_coverage", f"must be in (0, 1], got {min_coverage}")
    T_slot_w = np.linalg.inv(np.asarray(T_w_slot, dtype=np.float64))
    p_slot = pts @ T_slot_w[:3, :3].T + T_slot_w[:3, 3]
    samples = [p_slot[:1]]
    for a, b in itertools.pairwise(p_slot):
        k = max(1, math.ceil(np.linalg.norm(b - a) / resolution))
        samples.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    s = np.concatenate(samples)
    inside = (np.abs(s[:, 0]) <= slot_length / 2) & (np.abs(s[:, 1]) <= slot_width / 2)
    inside &= (s[:, 2] <= 0.0) & (s[:, 2] >= -slot_depth)
    bins = max(1, math.ceil(slot_length / resolution))
    occupied = np.unique(np.clip(((s[inside, 0] / slot_length + 0.5) * bins).astype(int), 0, bins - 1))
    return bool(len(occupied) >= min_coverage * bins)


@dataclass(frozen=True)
class RopeGrasp:
    """The equalities that hold a grasped rope patch on a gripper body.

    Attributes:
        eq_names: Names of the ``connect`` equalities, one per held vertex.
        vertex_indices: The held vertices (the centre vertex and its neighbours), in order.
        body_name: The gripper body the patch is attached to.
        rope, half_span: The rope's handles; neighbours held on each side of the centre vertex.
    """

    eq_names: tuple[str, ...]
    vertex_indices: tuple[int, ...]
    body_name: str
    rope: RopeHandles
    half_span: int


def _span(n: int, vertex_index: int, half_span: int) -> tuple[int, ...]:
    if not 0 <= vertex_index < n:
        raise InvalidInputError("vertex_index", f"{vertex_index} out of range for {n} vertices", f"use 0..{n - 1}")
    lo = min(max(vertex_index - half_span, 0), max(n - 1 - 2 * half_span, 0))
    return tuple(range(lo, min(lo + 2 * half_span + 1, n)))


def add_rope_grasp_equality(
    spec: Any, handles: RopeHandles, vertex_index: int, body_name: str, *, half_span: int = 1
) -> RopeGrasp:
    """Add the (inactive) grasp equalities attaching the patch at ``vertex_index`` to ``body_name``.

    One ``connect`` equality per held vertex, named ``{rope}/grasp_<k>``. At an end the window of
    ``2 half_span + 1`` vertices shifts inwards. Activate and release with :func:`set_rope_grasp`,
    which sets the anchors at activation time, so the grasp holds the patch where it is.
    """
    mujoco = require_mujoco()
    if half_span < 0:
        raise InvalidInputError("half_span", f"must be >= 0, got {half_span}")
    held = _span(handles.num_vertices, vertex_index, half_span)
    names = tuple(f"{handles.name}/grasp_{k}" for k in range(len(held)))
    for eq_name, v in zip(names, held, strict=True):
        spec.add_equality(
            name=eq_name,
            type=mujoco.mjtEq.mjEQ_CONNECT,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=handles.body_names[v],
            name2=body_name,
            active=False,
            solref=list(GRASP_SOLREF),
            solimp=list(EDGE_SOLIMP),
        ).data[:3] = [0.0, 0.0, 0.0]  # the vertex sits at its body's origin
    return RopeGrasp(names, held, body_name, handles, half_span)


def set_rope_grasp(model: Any, data: Any, grasp: RopeGrasp, active: bool, vertex_index: int | None = None) -> RopeGrasp:
    """Close (``active``) or open the rope grasp; returns the grasp as now configured.

    On closing, each held vertex is attached to the gripper body at its current offset (call after
    a forward pass); with ``vertex_index`` the equalities are first moved to the patch centred on
    that vertex (e.g. the one nearest the fingers, :func:`nearest_vertex`). This edits
    ``model.eq_obj1id``/``model.eq_data`` in place; do not call ``mj_setConst`` while a grasp is held.
    """
    mujoco = require_mujoco()
    ids = [int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, n)) for n in grasp.eq_names]
    if min(ids) < 0:
        raise UnknownNameError("equality", grasp.eq_names[ids.index(min(ids))], grasp.eq_names)
    if not active:
        data.eq_active[ids] = 0
        return grasp
    held = grasp.vertex_indices
    if vertex_index is not None:
        held = _span(grasp.rope.num_vertices, vertex_index, grasp.half_span)
        grasp = RopeGrasp(grasp.eq_names, held, grasp.body_name, grasp.rope, grasp.half_span)
    hand = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, grasp.body_name))
    R_w_hand = data.xmat[hand].reshape(3, 3)
    for eq_id, v in zip(ids, held, strict=True):
        body = int(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, grasp.rope.body_names[v]))
        model.eq_obj1id[eq_id] = body
        model.eq_data[eq_id, :3] = 0.0  # the vertex sits at its body's origin
        model.eq_data[eq_id, 3:6] = R_w_hand.T @ (data.xpos[body] - data.xpos[hand])
        data.eq_active[eq_id] = 1
    return grasp

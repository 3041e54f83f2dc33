"""Ropes (MuJoCo 4 flex cables), the clamp, the rope grasp model and the cable-insertion check."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest

from comok.errors import InvalidInputError
from comok.worlds.assets import frame_from_axes
from comok.worlds.objects import clamps, get_asset, num_instances, ropes

mujoco = pytest.importorskip("mujoco")

HAND = "hand"
STIFFEST = ropes.RopeParams("train", 0, length=0.25, radius=0.003, bending_stiffness=6e-5, damping=0.002)
"""The corner of the parameter space that sags least (shortest, thinnest = lightest, stiffest, least damped)."""


# ---------------------------------------------------------------------------------------------
# instances


def test_rope_instances_are_deterministic_and_split() -> None:
    assert ropes.NUM_INSTANCES == {"train": 24, "heldout": 3}
    assert num_instances("rope", "train") == 24
    seen = set()
    for split, n in ropes.NUM_INSTANCES.items():
        for i in range(n):
            p = ropes.make(split, i)
            assert p == ropes.make(split, i)
            assert (p.split, p.index, p.name) == (split, i, f"rope-{split}-{i:03d}")
            for key, (lo, hi) in ropes.PARAM_SPACE.items():
                assert lo <= p.params[key] <= hi
            assert p.num_vertices >= 8 and p.length / (p.num_vertices - 1) >= 2 * p.radius
            assert p.mass == pytest.approx(ropes.DENSITY * math.pi * p.radius**2 * p.length)
            assert p.young * math.pi * p.radius**4 / 4 == pytest.approx(p.bending_stiffness)
            seen.add(p.length)
    assert len(seen) == 27  # train and held-out instances are all different
    with pytest.raises(InvalidInputError):
        ropes.make("train", 24)
    with pytest.raises(InvalidInputError):
        ropes.make("test", 0)
    with pytest.raises(InvalidInputError):
        ropes.RopeParams("train", 0, length=0.3, radius=-0.004, bending_stiffness=1e-5, damping=0.01)


def test_clamp_instances_and_slot_frame() -> None:
    assert clamps.NUM_INSTANCES == {"train": 24, "heldout": 2}
    for split, n in clamps.NUM_INSTANCES.items():
        for i in range(n):
            a = get_asset("clamp", split, i)
            assert a.name == f"clamp-{split}-{i:03d}" and a.params == clamps.make(split, i).params
            for key, (lo, hi) in clamps.PARAM_SPACE.items():
                assert lo <= a.params[key] <= hi
    a = clamps.make("heldout", 1, slot_width=0.0123)
    w, depth, length = clamps.slot_dimensions(a)
    assert w == 0.0123 and 0.02 <= depth <= 0.04 and 0.03 <= length <= 0.06
    T_obj_slot = a.frame("slot")
    assert np.allclose(T_obj_slot[:3, :3], np.eye(3))
    assert np.allclose(T_obj_slot[:3, 3], [0, 0, a.params["base_height"] + depth])
    slot_set = a.frame("slot_set")
    assert slot_set.shape == (2, 4, 4) and np.allclose(slot_set[0], T_obj_slot)
    assert np.allclose(slot_set[1][:3, 2], [0, 0, 1]) and np.allclose(slot_set[1][:3, 0], [-1, 0, 0])
    # The jaws' inner faces bound the slot; the top faces are at the slot frame's height.
    base, *jaws = a.geoms
    inner = sorted(abs(g.T_obj_geom[1, 3]) - g.size[1] for g in jaws)
    assert np.allclose(inner, [w / 2, w / 2])
    assert all(g.T_obj_geom[2, 3] + g.size[2] == pytest.approx(T_obj_slot[2, 3]) for g in jaws)
    assert base.T_obj_geom[2, 3] + base.size[2] == pytest.approx(a.params["base_height"])
    with pytest.raises(InvalidInputError):
        clamps.make_clamp(slot_width=0.0)


# ---------------------------------------------------------------------------------------------
# geometry: patch frame and success predicate


def test_patch_frame_follows_the_tangent() -> None:
    s = np.linspace(0, 1, 11)
    arc = np.stack([np.cos(s), np.sin(s), 0.3 * s], axis=1)  # a rising helix
    for i in (0, 5, 10, -1):
        T = ropes.patch_frame(arc, i)
        R = T[:3, :3]
        assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
        assert np.allclose(T[:3, 3], arc[i])
        j = i % 11
        tangent = arc[min(j + 1, 10)] - arc[max(j - 1, 0)]
        assert np.allclose(R[:, 0], tangent / np.linalg.norm(tangent))
        assert R[2, 2] > 0.9  # z up-ish
    straight = np.stack([np.linspace(0, 0.3, 7), np.zeros(7), np.full(7, 0.004)], axis=1)
    assert np.allclose(ropes.patch_frame(straight, 3)[:3, :3], np.eye(3))
    vertical = np.stack([np.zeros(3), np.zeros(3), [0.0, 0.1, 0.2]], axis=1)
    R = ropes.patch_frame(vertical, 1)[:3, :3]
    assert np.allclose(R[:, 0], [0, 0, 1]) and np.allclose(R.T @ R, np.eye(3))
    with pytest.raises(InvalidInputError):
        ropes.patch_frame(straight, 7)


def test_rope_in_slot_predicate() -> None:
    w, depth, length = 0.012, 0.03, 0.04
    T_w_slot = frame_from_axes([0.3, 0.1, 0.05], [0, 0, 1], x_hint=[1, 1, 0])  # slot along world (1, 1, 0)

    def rope(x0: float, x1: float, y: float, z: float) -> np.ndarray:
        p_slot = np.stack([np.linspace(x0, x1, 9), np.full(9, y), np.full(9, z)], axis=1)
        return p_slot @ T_w_slot[:3, :3].T + T_w_slot[:3, 3]

    assert ropes.rope_in_slot(rope(-0.1, 0.1, 0.0, -0.02), T_w_slot, w, depth, length)
    assert ropes.rope_in_slot(rope(0.1, -0.1, 0.004, -0.005), T_w_slot, w, depth, length)  # either direction
    assert not ropes.rope_in_slot(rope(-0.1, 0.1, 0.0, 0.004), T_w_slot, w, depth, length)  # above the top
    assert not ropes.rope_in_slot(rope(-0.1, 0.1, 0.01, -0.02), T_w_slot, w, depth, length)  # in a jaw
    assert not ropes.rope_in_slot(rope(-0.1, 0.1, 0.0, -0.04), T_w_slot, w, depth, length)  # below the bottom
    assert not ropes.rope_in_slot(rope(0.01, 0.1, 0.0, -0.02), T_w_slot, w, depth, length)  # only a quarter in
    across = np.stack([np.zeros(9), np.linspace(-0.1, 0.1, 9), np.full(9, -0.02)], axis=1)
    assert not ropes.rope_in_slot(across @ T_w_slot[:3, :3].T + T_w_slot[:3, 3], T_w_slot, w, depth, length)


# ---------------------------------------------------------------------------------------------
# simulation helpers


@dataclass
class Scene:
    model: Any
    data: Any
    rope: ropes.RopeHandles
    grasp: ropes.RopeGrasp
    T_w_slot: np.ndarray | None

    def points(self) -> np.ndarray:
        return ropes.rope_points(self.model, self.data, self.rope)

    def vertex_speeds(self) -> np.ndarray:
        """Speeds [m/s] of the vertices (norm of each vertex body's three slide-joint velocities)."""
        adr = [self.model.body(n).dofadr[0] for n in self.rope.body_names]
        return np.array([np.linalg.norm(self.data.qvel[a : a + 3]) for a in adr])

    def step(self, n: int) -> float:
        """``n`` steps; returns the largest vertex speed seen."""
        vmax = 0.0
        for _ in range(n):
            mujoco.mj_step(self.model, self.data)
            vmax = max(vmax, float(self.vertex_speeds().max()))
        return vmax

    def hand_to(self, p_w: np.ndarray) -> None:
        """Put the stand-in hand (and its mocap target) at ``p_w`` at once."""
        adr = self.model.jnt(f"{HAND}/free").qposadr[0]
        self.data.qpos[adr : adr + 3] = p_w
        self.data.mocap_pos[0] = p_w
        mujoco.mj_forward(self.model, self.data)

    def move_hand(self, p_w: np.ndarray, speed: float = 0.1) -> float:
        """Drive the mocap target in a straight line to ``p_w`` at ``speed`` [m/s]; returns the peak vertex speed."""
        start = self.data.mocap_pos[0].copy()
        n = max(1, math.ceil(np.linalg.norm(p_w - start) / speed / self.model.opt.timestep))
        vmax = 0.0
        for k in range(n):
            self.data.mocap_pos[0] = start + (p_w - start) * (k + 1) / n
            vmax = max(vmax, self.step(1))
        return vmax


def _scene(
    p: ropes.RopeParams, T_w_start: np.ndarray, grasp_vertex: int, clamp: Any = None, height: float = 0.0
) -> Scene:
    """A floor (top at z = 0), optionally a static clamp at the origin, the rope and a stand-in gripper.

    The stand-in gripper is a free body ``hand`` welded to a mocap body, as the real gripper's
    palm would be driven by the arm; the rope patch is attached to it with the rope grasp model.
    """
    spec = mujoco.MjSpec()
    ropes.configure_rope_physics(spec)
    spec.option.cone = mujoco.mjtCone.mjCONE_ELLIPTIC  # as the task worlds
    spec.option.impratio = 10.0
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[1, 1, 0.1])
    T_w_slot = None
    if clamp is not None:
        clamp.add_to(spec.worldbody, "clamp", np.eye(4), free=False)
        T_w_slot = clamp.frame("slot")
    T_w_start = T_w_start.copy()
    T_w_start[2, 3] += height
    handles = ropes.add_rope(spec, "cable", p, T_w_start)
    spec.worldbody.add_body(name=f"{HAND}_target", mocap=True, pos=[0, 0, 0.5])
    hand = spec.worldbody.add_body(name=HAND, pos=[0, 0, 0.5])
    hand.add_freejoint(name=f"{HAND}/free")
    hand.add_geom(type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.01, 0, 0], mass=0.2, contype=0, conaffinity=0)
    weld = spec.add_equality(
        name=f"{HAND}/weld",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=HAND,
        name2=f"{HAND}_target",
        solref=[0.004, 1.0],  # stiff, like an arm under position control
    )
    weld.data[:11] = [0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1]  # anchor, identity relative pose, torque scale
    grasp = ropes.add_rope_grasp_equality(spec, handles, grasp_vertex, HAND)
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return Scene(model, data, handles, grasp, T_w_slot)


def _start(p: ropes.RopeParams, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, p.radius]
    return T


# ---------------------------------------------------------------------------------------------
# simulation


def test_add_rope_builds_a_flex_cable() -> None:
    p = ropes.make("heldout", 0)
    spec = mujoco.MjSpec()
    ropes.configure_rope_physics(spec)
    assert spec.option.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    T_w_start = frame_from_axes([0.1, 0.2, 0.05], [0, 0, 1])
    direction = np.array([1.0, 1.0, 0.0]) / math.sqrt(2)
    a = ropes.add_rope(spec, "a", p, T_w_start, direction)
    b = ropes.add_rope(spec, "b", p, T_w_start @ frame_from_axes([0, 0.1, 0], [0, 0, 1]))  # along its x
    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    assert model.nflex == 2 and a.flex_name == "a/rope"
    for h in (a, b):
        assert h.num_vertices == p.num_vertices and (h.length, h.radius) == (p.length, p.radius)
        for name in h.body_names:
            assert model.body(name).dofnum[0] == 3  # a point mass on three slide joints
        assert len(h.twist_joint_names) == h.num_vertices - 1
        for name in h.twist_joint_names:
            assert model.jnt(name).type[0] == mujoco.mjtJoint.mjJNT_HINGE
    fid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, "a/rope")
    assert model.flex_radius[fid] == pytest.approx(p.radius)
    pts = ropes.rope_points(model, data, a)
    expected = T_w_start[:3, 3] + np.linspace(0, p.length, p.num_vertices)[:, None] * direction
    assert np.allclose(pts, expected, atol=1e-9)
    pts_b = ropes.rope_points(model, data, b)
    assert np.allclose(pts_b[-1] - pts_b[0], [p.length, 0, 0], atol=1e-9)
    assert np.allclose(pts_b[0], [0.1, 0.3, 0.05])
    with pytest.raises(InvalidInputError):
        ropes.add_rope(spec, "c", p, np.eye(3))


@pytest.mark.parametrize("index", range(9))
def test_dropped_rope_comes_to_rest_on_the_floor(index: int) -> None:
    split, i = ("train", index) if index < 6 else ("heldout", index - 6)
    p = ropes.make(split, i)
    scene = _scene(p, _start(p, -p.length / 2), 0, height=0.02)
    vmax = scene.step(300)
    pts = scene.points()
    assert np.all(np.isfinite(scene.data.qpos)) and np.all(np.isfinite(scene.data.qvel))
    assert vmax < 1.0  # a 2 cm fall reaches ~0.63 m/s
    assert scene.vertex_speeds().max() < 0.02
    assert np.all(pts[:, 2] <= p.radius + 0.003) and np.all(pts[:, 2] >= p.radius - 0.002)
    assert np.linalg.norm(pts[-1] - pts[0]) == pytest.approx(p.length, rel=0.01)  # still straight


@pytest.mark.parametrize(
    "p", [ropes.make("train", 0), ropes.make("heldout", 2), STIFFEST], ids=["train0", "heldout2", "stiffest"]
)
def test_lifting_one_end_bends_the_rope(p: ropes.RopeParams) -> None:
    scene = _scene(p, _start(p), 0)
    pts = scene.points()
    scene.hand_to(pts[0])
    scene.grasp = ropes.set_rope_grasp(scene.model, scene.data, scene.grasp, True)
    assert scene.grasp.vertex_indices == (0, 1, 2)  # the window shifts inwards at the end
    vmax = scene.move_hand(pts[0] + [0, 0, 0.10])
    vmax = max(vmax, scene.step(250))
    pts = scene.points()
    assert pts[0, 2] == pytest.approx(p.radius + 0.10, abs=0.005)
    assert vmax < 1.0 and np.all(np.isfinite(scene.data.qvel))
    on_floor = pts[:, 2] <= p.radius + 0.003
    # A sag: the far part lies on the floor (a rigid rod would touch it only at its tip) ...
    assert on_floor[-3:].all() and on_floor.mean() >= 0.15
    # ... the lifted part curves down, and the rope does not stretch.
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() == pytest.approx(p.length, rel=0.02)
    assert np.all(np.diff(pts[:, 2]) <= 1e-3)


def test_grasp_retargets_and_releases() -> None:
    p = ropes.make("train", 1)
    scene = _scene(p, _start(p), 10)
    pts = scene.points()
    k = ropes.nearest_vertex(pts, pts[20] + [0.001, 0.002, 0.01])
    assert k == 20
    scene.hand_to(pts[k])
    scene.grasp = ropes.set_rope_grasp(scene.model, scene.data, scene.grasp, True, vertex_index=k)
    assert scene.grasp.vertex_indices == (19, 20, 21)
    scene.move_hand(pts[k] + [0, 0, 0.05])
    lifted = scene.points()
    assert lifted[20, 2] > p.radius + 0.04 and lifted[10, 2] < lifted[20, 2] - 0.02
    assert np.allclose(ropes.patch_frame(lifted, 20)[:3, :3], np.eye(3), atol=0.05)  # the patch keeps its pose
    ropes.set_rope_grasp(scene.model, scene.data, scene.grasp, False)
    scene.step(300)
    assert scene.points()[:, 2].max() <= p.radius + 0.003  # released: it falls back onto the floor


def _insert(p: ropes.RopeParams, clamp: Any, shift: float) -> tuple[Scene, int, float]:
    """Grasp ~5 cm from one end, carry the patch 2 cm above the slot (+ ``shift`` sideways), lower it 3 cm, release."""
    spacing = p.length / (p.num_vertices - 1)
    g = round(0.05 / spacing)
    scene = _scene(p, _start(p, -g * spacing, -0.1), g, clamp=clamp)  # vertex g at x = 0, beside the clamp
    assert scene.T_w_slot is not None
    pts = scene.points()
    scene.hand_to(pts[g])
    scene.grasp = ropes.set_rope_grasp(scene.model, scene.data, scene.grasp, True)
    T_w_pre = scene.T_w_slot.copy()
    T_w_pre[:3, 3] += [0.0, shift, 0.02]
    vmax = scene.move_hand(np.array([pts[g, 0], pts[g, 1], T_w_pre[2, 3]]))
    vmax = max(vmax, scene.move_hand(T_w_pre[:3, 3]))
    T_w_patch = ropes.patch_frame(scene.points(), g)
    assert np.allclose(T_w_patch[:3, 3], T_w_pre[:3, 3], atol=0.004)  # the patch is above the slot
    assert T_w_patch[:3, 0] @ scene.T_w_slot[:3, 0] > 0.95  # and along it
    vmax = max(vmax, scene.move_hand(T_w_pre[:3, 3] - [0, 0, 0.03]))
    vmax = max(vmax, scene.step(50))
    ropes.set_rope_grasp(scene.model, scene.data, scene.grasp, False)
    vmax = max(vmax, scene.step(400))
    return scene, g, vmax


@pytest.mark.parametrize(
    ("rope", "clamp", "ratio"), [(("train", 4), ("train", 2), 1.3), (("heldout", 1), ("heldout", 1), 2.0)]
)
def test_insertion_into_the_clamp_slot(rope: tuple[str, int], clamp: tuple[str, int], ratio: float) -> None:
    p = ropes.make(*rope)
    asset = clamps.make(*clamp, slot_width=2 * p.radius * ratio)
    w, depth, length = clamps.slot_dimensions(asset)

    scene, g, vmax = _insert(p, asset, 0.0)
    pts = scene.points()
    assert vmax < 2.0 and np.all(np.isfinite(scene.data.qpos))
    assert scene.T_w_slot is not None
    p_slot = (pts - scene.T_w_slot[:3, 3]) @ scene.T_w_slot[:3, :3]
    near = p_slot[g - 1 : g + 2]  # the vertices that were held
    assert np.all(np.abs(near[:, 1]) < w / 2) and np.all(near[:, 2] < 0) and np.all(near[:, 2] > -depth)
    assert ropes.rope_in_slot(pts, scene.T_w_slot, w, depth, length)

    scene, g, vmax = _insert(p, asset, 0.03)  # the same motion 3 cm to the side misses the slot
    assert vmax < 2.0 and np.all(np.isfinite(scene.data.qpos))
    assert scene.T_w_slot is not None
    assert not ropes.rope_in_slot(scene.points(), scene.T_w_slot, w, depth, length)

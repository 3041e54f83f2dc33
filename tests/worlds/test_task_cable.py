"""The cable-insertion task world: sampling, the ground-truth set, the grasp switch, expert and perturbed runs."""

from __future__ import annotations

import numpy as np
import pytest

from comok.errors import InvalidInputError
from comok.worlds.objects import ropes
from comok.worlds.tasks import run_expert, task_module

mujoco = pytest.importorskip("mujoco")
ci = task_module("cable_insertion")

SEEDS = (1, 3)
"""Held-out scenes (two ropes, both clamps): the expert runs their first ground-truth chain, then a perturbed copy."""


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    return ci.sample(SEEDS[0])


@pytest.fixture(scope="module")
def chains(scene):  # type: ignore[no-untyped-def]
    return ci.ground_truth(scene)


def test_sampling_is_reproducible_and_laid_out(scene) -> None:  # type: ignore[no-untyped-def]
    again = ci.sample(SEEDS[0])
    info = scene.info
    assert np.array_equal(info["points"], again.info["points"])
    assert np.array_equal(info["T_w_clamp"], again.info["T_w_clamp"])
    assert (info["rope_index"], info["clamp_index"]) == (again.info["rope_index"], again.info["clamp_index"])
    other = ci.sample(SEEDS[0] + 1, gripper=False)
    assert not np.allclose(other.info["points"][0, :2], info["points"][0, :2])  # another layout
    assert other.gripper is None and "on_grip" not in other.info
    # The rope lies on the table, the clamp's slot fits it with room to spare, and they do not overlap.
    p = ropes.make("heldout", info["rope_index"])
    pts = info["points"]
    assert pts.shape == (p.num_vertices, 3) and np.all(np.abs(pts[:, 2] - p.radius) < 0.001)
    assert np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)) == pytest.approx(p.length, rel=0.01)
    width, _, _ = info["slot_dimensions"]
    assert ci.SLOT_RATIO[0] <= width / (2 * p.radius) <= ci.SLOT_RATIO[1]
    clamp_radius = scene.world.objects[ci.CLAMP].bounding_radius()
    gap = np.linalg.norm(pts[:, :2] - info["T_w_clamp"][:2, 3], axis=1).min() - clamp_radius
    assert gap >= ci.ROPE_CLAMP_GAP
    assert scene.world.model.opt.integrator == mujoco.mjtIntegrator.mjINT_DISCRETE
    train = ci.sample(0, "train", gripper=False)
    assert train.split == "train" and 0 <= train.info["rope_index"] < ropes.NUM_INSTANCES["train"]


def test_bad_arguments_raise() -> None:
    for seed in (-1, 1.5, True, "3"):
        with pytest.raises(InvalidInputError):
            ci.sample(seed)
    with pytest.raises(InvalidInputError):
        ci.sample(0, "test")
    with pytest.raises(InvalidInputError):
        ci.ground_truth(ci.sample(0, gripper=False))


def test_ground_truth_is_the_valid_set_on_the_rope(scene, chains) -> None:  # type: ignore[no-untyped-def]
    info = scene.info
    pts = info["points"]
    T_w_slot = info["T_w_slot"]
    _, depth, length = info["slot_dimensions"]
    before, after = ci.side_lengths(pts)
    assert chains, "no valid chain"
    seen = set()
    for chain in chains:
        grasp, insert = chain.stages
        assert grasp.is_gripper and insert.manipulated == ci.ROPE and insert.deformable
        assert grasp.num_frames == 2 and insert.num_frames == 2
        # The keypoint is the patch frame of a rope vertex at scene time, x towards the inserted free end.
        T_w_aff = insert.T_affordance
        i = ropes.nearest_vertex(pts, T_w_aff[:3, 3])
        T_w_patch = ropes.patch_frame(pts, i)
        towards_higher = bool(T_w_aff[:3, 0] @ T_w_patch[:3, 0] > 0)
        turned = T_w_patch if towards_higher else T_w_patch @ np.diag([-1.0, -1.0, 1.0, 1.0])
        assert np.allclose(T_w_aff, turned)
        # Top-down grasp over that vertex, fingers closing across the rope, pre-grasp straight above.
        T_w_tcp = grasp.T_action_seq[-1]
        assert np.allclose(T_w_tcp[:2, 3], pts[i, :2]) and pts[i, 2] <= T_w_tcp[2, 3] < 0.02
        assert np.allclose(T_w_tcp[:3, 2], [0, 0, -1]) and abs(T_w_tcp[:3, 1] @ T_w_aff[:3, 0]) < 1e-9
        assert np.allclose(grasp.T_action_seq[0][:3, 3] - T_w_tcp[:3, 3], [0, 0, 0.10])
        # Insert: the patch on the slot's axis beside the clamp, low in the slot, the rope along the slot,
        # the keypoint's x (its free end) pointing into the slot; pre-insert straight above.
        pre, ins = insert.T_action_seq
        direction = round(float(ins[:3, 0] @ T_w_slot[:3, 0]))
        assert np.allclose(ins[:3, 2], [0, 0, 1]) and abs(direction) == 1
        assert np.allclose(pre[:3, 3] - ins[:3, 3], [0, 0, ci.PRE_INSERT])
        p_slot = (ins[:3, 3] - T_w_slot[:3, 3]) @ T_w_slot[:3, :3]
        assert abs(p_slot[1]) < 1e-9 and -depth < p_slot[2] < 0.0 and abs(p_slot[0]) > length / 2
        assert p_slot[0] * direction < 0  # outside the clamp, behind the slot along the keypoint's x
        free_end = after[i] if towards_higher else before[i]
        entry = length / 2 + info["finger_half_length"] + ci.ENTRY_GAP
        stub_min = entry + ci.STUB_REACH * length / 2  # the free end reaches 3/4 of the slot
        assert stub_min <= free_end <= stub_min + ci.STUB_BAND
        seen.add((i, direction, towards_higher, round(float(T_w_tcp[:3, 0] @ T_w_aff[:3, 0]))))
    assert len(seen) == len(chains)  # no duplicates
    # Both slot directions and both grasp rotations occur, and either end of the rope can be inserted.
    assert {s[1] for s in seen} == {-1, 1} and {s[3] for s in seen} == {-1, 1}
    assert {s[2] for s in seen} == {True, False}
    assert all(s[0] > len(pts) / 2 for s in seen if s[2]) and all(s[0] < len(pts) / 2 for s in seen if not s[2])


def test_grasp_switch_holds_only_a_vertex_between_the_pads() -> None:
    scene = ci.sample(SEEDS[0])
    switch = scene.info["on_grip"]
    switch(True)  # the gripper is parked far from the rope
    assert scene.info["grasped_vertex"] is None
    active = scene.world.data.eq_active
    assert not any(active[scene.world.model.equality(n).id] for n in switch.grasp.eq_names)


@pytest.mark.parametrize("seed", SEEDS)
def test_expert_inserts_and_a_perturbed_chain_fails(seed: int) -> None:
    chain = ci.ground_truth(ci.sample(seed))[0]
    scene = ci.sample(seed)
    result = run_expert(scene, chain)
    assert result, result.reason
    assert scene.info["grasped_vertex"] is not None
    wrong = ci.perturb(chain, np.random.default_rng(seed))
    T_ok, T_bad = chain.stages[1].T_action_seq[-1], wrong.stages[1].T_action_seq[-1]
    sideways = (T_bad[:3, 3] - T_ok[:3, 3]) @ T_ok[:3, 1]
    assert abs(sideways) == pytest.approx(0.03) and np.allclose(T_bad[:3, :3], T_ok[:3, :3])
    result = run_expert(ci.sample(seed), wrong)
    assert not result, result.reason

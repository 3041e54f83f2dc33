"""The held object imagined where a chain moves it (``PolicyConfig.moved_object``): what its moved
anchors read, in which frame, that the object's own points are left out, and that switching it on
starts as the model without it."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy
from comok.policy.moved import FEATURES, MovedObjectEncoder, moved_features
from comok.policy.patches import CloudIndex
from comok.policy.sampler import real_slots
from comok.policy.trainer import load_extended
from tests.policy.synthetic import REAL_SLOTS, TINY, random_inputs
from tests.policy.test_model import assert_padding_invisible, model, poses, run

RADIUS = 0.1
F64 = torch.float64


def translation(x: float, y: float, z: float) -> torch.Tensor:
    T = torch.eye(4, dtype=F64)
    T[:3, 3] = torch.tensor([x, y, z], dtype=F64)
    return T


def test_moved_anchor_reads_the_nearest_point_where_the_frame_puts_it() -> None:
    """An object moved 1 m along x by its frame: the anchor that lands 0.03 from a table point reads
    that point's offset, the one in free space reads nothing; the place on the object is seen from
    the frame."""
    anchors = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.5, 0.0]]], dtype=F64)  # (B, M, 3)
    table = torch.tensor([[[1.0, 0.0, -0.03], [3.0, 3.0, 3.0]]], dtype=F64)
    cloud = CloudIndex(table, torch.ones(1, 2, dtype=torch.bool))
    T_aff = torch.eye(4, dtype=F64).expand(1, 1, 4, 4)
    T_k = translation(1.0, 0.0, 0.0).expand(1, 1, 1, 4, 4)
    f = moved_features(cloud, anchors, T_aff, T_k, RADIUS)[0, 0, 0]  # (M, FEATURES)
    assert f.shape == (2, FEATURES)
    assert torch.allclose(f[0, :3], torch.tensor([0.0, 0.0, -0.3], dtype=F64))  # (p - q) / r
    assert f[0, 3] == pytest.approx(0.3) and f[0, 4] == 1.0
    assert torch.allclose(f[1, :5], torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0], dtype=F64))  # nothing in reach
    assert torch.allclose(f[:, 5:], anchors[0] / RADIUS)  # q - t_k: the anchor's place, unturned here


def test_moved_features_follow_the_object_motion_and_move_with_the_scene() -> None:
    """The anchors go where ``T_k inv(T_aff)`` takes them: the same features whatever the frames'
    common part; shifting scene and poses together changes nothing, turning them turns the
    vectors."""
    gen = torch.Generator().manual_seed(4)
    points = 0.3 * torch.randn(1, 500, 3, generator=gen, dtype=F64)
    cloud = CloudIndex(points, torch.ones(1, 500, dtype=torch.bool))
    anchors = 0.3 * torch.randn(1, 6, 3, generator=gen, dtype=F64)
    T_aff = se3.random_se3(1, 3, translation_std=0.3, generator=gen, dtype=F64)
    T_k = se3.random_se3(1, 3, 2, translation_std=0.1, generator=gen, dtype=F64)
    f = moved_features(cloud, anchors, T_aff, T_k, 0.3)
    assert f.shape == (1, 3, 2, 6, FEATURES) and bool((f[..., 4] > 0).any())
    # the explicit motion of each anchor and its nearest point, by brute force
    D = T_k @ torch.linalg.inv(T_aff)[:, :, None]
    q = torch.einsum("bnkij,bmj->bnkmi", D[..., :3, :3], anchors) + D[..., None, :3, 3]
    d = torch.cdist(q.reshape(1, -1, 3), points)
    nearest = points[0, d.argmin(-1)[0]].reshape(q.shape)
    close = (d.min(-1).values <= 0.3).reshape(q.shape[:-1])
    assert torch.equal(f[..., 4] > 0, close)
    assert torch.allclose(f[..., :3][close], ((nearest - q) / 0.3)[close], atol=1e-12)
    assert torch.allclose(f[..., 5:], (q - T_k[..., None, :3, 3]) / 0.3, atol=1e-12)
    G = se3.random_se3(translation_std=1.0, generator=gen, dtype=F64)
    moved = CloudIndex(points @ G[:3, :3].T + G[:3, 3], torch.ones(1, 500, dtype=torch.bool))
    g = moved_features(moved, anchors @ G[:3, :3].T + G[:3, 3], G @ T_aff, G @ T_k, 0.3)
    assert torch.equal(g[..., 4], f[..., 4])
    assert torch.allclose(g[..., 3], f[..., 3], atol=1e-10)
    assert torch.allclose(g[..., :3], f[..., :3] @ G[:3, :3].T, atol=1e-10)
    assert torch.allclose(g[..., 5:], f[..., 5:] @ G[:3, :3].T, atol=1e-10)


def moved_model(seed: int = 2) -> ComokPolicy:
    """A model with ``moved_object`` on and its zero-started projection given random weights."""
    m = model(replace(TINY, moved_object=True, moved_radius=0.3))
    assert m.moved is not None
    with torch.no_grad():
        m.moved.out.weight.normal_(generator=torch.Generator().manual_seed(seed))
    return m


def test_moved_object_starts_as_the_model_without_it_and_reads_the_scene() -> None:
    m, x = model(), random_inputs(2)
    T, s = poses()
    v = run(m, x, T, s)
    on = ComokPolicy(replace(TINY, moved_object=True, moved_radius=0.3)).eval()
    load_extended(on, m)
    assert torch.allclose(run(on, x, T, s), v, atol=1e-5)
    with torch.no_grad():
        assert on.moved is not None
        on.moved.out.weight.normal_(generator=torch.Generator().manual_seed(2))
    changed = run(on, x, T, s)
    assert not torch.allclose(changed, v, atol=1e-4)
    assert_padding_invisible(on, x, T, s)


def test_moved_object_term_is_zero_but_for_held_object_frames() -> None:
    """Gripper stages and affordance slots get no term; stage 1's frames (it moves the mug) do,
    and they read the cloud without the mug: moving the mug's own points changes nothing but the
    anchors."""
    m, x = moved_model(), random_inputs(2)
    T, _ = poses()
    memory = m.encode(x)
    assert m.moved is not None and memory.moved is not None
    L = T.shape[2]
    with torch.no_grad():
        term = m.moved(memory.moved, T, torch.arange(L))
    held_frames = [5, 6, 7]
    others = [i for i in range(L) if i not in held_frames]
    assert torch.equal(term[:, :, others], torch.zeros_like(term[:, :, others]))
    assert bool((term[:, :, held_frames].abs().sum(-1) > 0).all())
    assert memory.moved.clouds[0] is None and memory.moved.clouds[2] is None  # no object moved there
    mug = x.manipulated[0, 1]
    assert not memory.moved.clouds[1].valid[:, mug].any()  # type: ignore[union-attr]


def test_moved_object_on_the_sampler_slots_matches_the_whole_layout() -> None:
    """The sampler denoises only the real slots (``real_slots``): the term must find each frame's
    affordance among them and give every real slot what the whole layout gives it."""
    m, x = moved_model(), random_inputs(2)
    T, s = poses()
    with torch.no_grad():
        memory = m.encode(x)
        full = m.denoise(memory, T, s)
        slots, compact = real_slots(memory)
        assert slots.tolist() == list(REAL_SLOTS)
        part = m.denoise(compact, T[:, :, slots], s)
    assert torch.allclose(part, full[:, :, slots], atol=1e-5)


def test_moved_radius_is_validated() -> None:
    with pytest.raises(InvalidInputError, match="moved_radius"):
        PolicyConfig(moved_object=True, moved_radius=0.0)
    enc = MovedObjectEncoder(8, 3, 0.1)
    assert float(enc.out.weight.detach().abs().sum()) == 0.0  # zero start

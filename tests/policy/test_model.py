"""The policy network: output shape, and that padding (pose slots, points, stages) changes nothing."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.geometry.so3 import so3_exp
from comok.policy.config import PolicyConfig
from comok.policy.model import (
    ComokPolicy,
    PolicyInputs,
    as_vector,
    clean_estimate,
    pack_poses,
    pose_valid,
    scene_turn,
    unpack_poses,
)
from tests.policy.synthetic import (
    PADDED_SLOTS,
    REAL_SLOTS,
    TINY,
    box_faces,
    frame_angle,
    off_faces,
    random_inputs,
    randomise_output_layer,
)

B, N = 2, 3
L = TINY.num_pose_tokens


def model(cfg: PolicyConfig = TINY, seed: int = 0) -> ComokPolicy:
    torch.manual_seed(seed)
    m = ComokPolicy(cfg).eval()
    randomise_output_layer(m)
    return m


def poses(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy pose tokens ``(B, N, L, 4, 4)`` and levels ``(B, N)``."""
    gen = torch.Generator().manual_seed(seed)
    T = se3.random_se3(B, N, L, translation_std=0.5, generator=gen)
    s = torch.rand(B, N, generator=gen) * 0.9 + 0.05
    return T, s


def run(m: ComokPolicy, x: PolicyInputs, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        out: torch.Tensor = m(x, T, s)
    return out


@pytest.fixture(scope="module")
def reference() -> tuple[ComokPolicy, PolicyInputs, torch.Tensor, torch.Tensor, torch.Tensor]:
    m, x = model(), random_inputs(B)
    T, s = poses()
    return m, x, T, s, run(m, x, T, s)


Reference = tuple[ComokPolicy, PolicyInputs, torch.Tensor, torch.Tensor, torch.Tensor]


def test_layout_of_the_synthetic_inputs() -> None:
    x = random_inputs(B)
    valid = pose_valid(TINY, x.stage_mask, x.frame_mask, x.is_gripper)
    assert valid.shape == (B, L)
    assert valid[0].nonzero().flatten().tolist() == list(REAL_SLOTS)


def test_output_shape_finite_and_input_dependent(reference: Reference) -> None:
    m, x, T, s, v = reference
    assert v.shape == (B, N, L, 6)
    assert bool(torch.isfinite(v).all())
    # not a constant: the poses, the level and the scene all reach the output
    T2, s2 = poses(seed=5)
    assert not torch.allclose(run(m, x, T2, s), v, atol=1e-3)
    assert not torch.allclose(run(m, x, T, s2), v, atol=1e-3)
    assert not torch.allclose(run(m, random_inputs(B, seed=7), T, s), v, atol=1e-3)


def test_zero_initialised_output_is_the_zero_denoiser() -> None:
    torch.manual_seed(0)
    m = ComokPolicy(TINY).eval()
    T, s = poses()
    # the rotation estimate is the input rotation re-orthonormalised: zero up to float32 rounding
    assert torch.allclose(run(m, random_inputs(B), T, s), torch.zeros(B, N, L, 6), atol=1e-6)


def test_padded_pose_slots_do_not_change_real_slots(reference: Reference) -> None:
    m, x, T, s, v = reference
    T2 = T.clone()
    gen = torch.Generator().manual_seed(11)
    T2[:, :, list(PADDED_SLOTS)] = se3.random_se3(B, N, len(PADDED_SLOTS), translation_std=3.0, generator=gen)
    v2 = run(m, x, T2, s)
    real = list(REAL_SLOTS)
    assert torch.allclose(v2[:, :, real], v[:, :, real], atol=1e-6)
    # the real slots do see each other: moving one real slot changes the others
    T3 = T.clone()
    T3[:, :, 5, :3, 3] += 1.0
    v3 = run(m, x, T3, s)
    assert not torch.allclose(v3[:, :, [1, 2, 4]], v[:, :, [1, 2, 4]], atol=1e-4)


def test_masked_points_do_not_change_outputs(reference: Reference) -> None:
    m, x, T, s, v = reference
    gen = torch.Generator().manual_seed(12)
    points = x.points.clone()
    points[~x.point_mask] = 5.0 * torch.randn(int((~x.point_mask).sum()), 3, generator=gen)
    v2 = run(m, replace(x, points=points), T, s)
    assert torch.allclose(v2, v, atol=1e-6)
    # moving valid points does change the outputs
    moved = x.points.clone()
    moved[x.point_mask] += 0.1
    assert not torch.allclose(run(m, replace(x, points=moved), T, s), v, atol=1e-4)


def test_padded_stage_text_does_not_change_real_slots(reference: Reference) -> None:
    m, x, T, s, v = reference
    gen = torch.Generator().manual_seed(13)
    stage_text = x.stage_text.clone()
    stage_text[:, 2] = torch.randn(B, stage_text.shape[-1], generator=gen)
    v2 = run(m, replace(x, stage_text=stage_text), T, s)
    real = list(REAL_SLOTS)
    assert torch.allclose(v2[:, :, real], v[:, :, real], atol=1e-6)
    # a real stage's text does reach the outputs
    stage_text[:, 1] = torch.randn(B, stage_text.shape[-1], generator=gen)
    assert not torch.allclose(run(m, replace(x, stage_text=stage_text), T, s)[:, :, real], v[:, :, real], atol=1e-4)


def test_padded_stage_regions_do_not_change_real_slots(reference: Reference) -> None:
    m, x, T, s, v = reference
    manipulated, env = x.manipulated.clone(), x.env.clone()
    manipulated[:, 2] = x.env[:, 1]  # the rack as the padded stage's regions
    env[:, 2] = x.manipulated[:, 1]
    v2 = run(m, replace(x, manipulated=manipulated, env=env), T, s)
    real = list(REAL_SLOTS)
    assert torch.allclose(v2[:, :, real], v[:, :, real], atol=1e-6)


def test_real_stage_regions_change_outputs(reference: Reference) -> None:
    m, x, T, s, v = reference
    env = x.env.clone()
    env[:, 1] = x.manipulated[:, 1]  # stage 1's o_env: the mug instead of the rack
    assert not torch.allclose(run(m, replace(x, env=env), T, s), v, atol=1e-4)


def test_pack_unpack_round_trip() -> None:
    gen = torch.Generator().manual_seed(2)
    aff = se3.random_se3(B, 3, generator=gen)
    seq = se3.random_se3(B, 3, 3, generator=gen)
    packed = pack_poses(aff, seq)
    assert packed.shape == (B, 12, 4, 4)
    assert torch.equal(packed[:, 4], aff[:, 1]) and torch.equal(packed[:, 7], seq[:, 1, 2])
    aff2, seq2 = unpack_poses(packed, 3)
    assert torch.equal(aff2, aff) and torch.equal(seq2, seq)
    # with extra leading dims (candidates)
    aff3, seq3 = unpack_poses(pack_poses(aff[:, None].expand(B, 4, 3, 4, 4), seq[:, None].expand(B, 4, 3, 3, 4, 4)), 3)
    assert torch.equal(aff3[:, 2], aff) and torch.equal(seq3[:, 3], seq)


def test_stage_attention_mask_runs_and_is_finite(reference: Reference) -> None:
    _, x, T, s, v = reference
    masked = model(replace(TINY, stage_attention_mask=True))
    v2 = run(masked, x, T, s)
    assert v2.shape == v.shape and bool(torch.isfinite(v2).all())
    assert not torch.allclose(v2, v, atol=1e-4)  # same weights (same seed), other attention pattern
    allowed = masked.stage_allowed(TINY.groups_all + 2 * TINY.s_max * TINY.groups_per_region, 1 + TINY.s_max)
    assert allowed.shape == (L, TINY.groups_all + 2 * TINY.s_max * TINY.groups_per_region + 1 + TINY.s_max)
    first = TINY.groups_all
    g = TINY.groups_per_region
    assert bool(allowed[:, :first].all()) and bool(allowed[:, -(1 + TINY.s_max) :].all())
    assert bool(allowed[4, first + 2 * g : first + 4 * g].all())  # stage 1 sees its own two regions
    assert not bool(allowed[4, first : first + 2 * g].any())  # and not stage 0's
    # padded pose slots stay invisible with stage masks too
    T2 = T.clone()
    T2[:, :, list(PADDED_SLOTS)] = torch.eye(4)
    real = list(REAL_SLOTS)
    assert torch.allclose(run(masked, x, T2, s)[:, :, real], v2[:, :, real], atol=1e-6)


def test_policy_config_validation() -> None:
    with pytest.raises(InvalidInputError, match="heads"):
        PolicyConfig(width=30, heads=4)
    with pytest.raises(InvalidInputError, match="groups_all"):
        PolicyConfig(groups_all=0)
    with pytest.raises(InvalidInputError, match="valid keys"):
        PolicyConfig.from_dict({"widht": 3})
    for power in (0.0, 1.5, float("nan")):
        with pytest.raises(InvalidInputError, match="rotation_power"):
            PolicyConfig(rotation_power=power)
    assert PolicyConfig.from_dict(TINY.to_dict()) == TINY


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_denoising_vector_uses_the_schedules_rotation_noise(power: float) -> None:
    """Outputs naming the clean rotation give the schedule's normalised step back to it, and the
    network normalises with its own config's schedule."""
    from comok.geometry.so3 import rotmat_to_rot6d, so3_log
    from comok.policy.diffusion import NoiseSchedule, normalise, tangent_between

    gen = torch.Generator().manual_seed(4)
    T_s = se3.random_se3(3, 5, 2, translation_std=0.5, generator=gen).double()  # (B, N, L) tokens
    T_0 = T_s @ se3.random_se3(3, 5, 2, translation_std=0.0, generator=gen).double()
    s = torch.full((3, 5), 0.2, dtype=torch.float64)  # one level per chain
    schedule = NoiseSchedule(rotation_power=power)
    sigma = schedule.sigmas(s)[1][..., None, None]  # (B, N, 1, 1)
    sd = 1.0
    c_skip, c_out = sd**2 / (sigma**2 + sd**2), sigma * sd / torch.sqrt(sigma**2 + sd**2)
    f_r = (rotmat_to_rot6d(T_0[..., :3, :3]) - c_skip * rotmat_to_rot6d(T_s[..., :3, :3])) / c_out
    sigma_r = schedule.sigmas(s)[1]
    v = as_vector(T_s, sigma_r, *clean_estimate(T_s, sigma_r, torch.zeros(3, 5, 2, 3, dtype=torch.float64), f_r, sd))
    target = normalise(tangent_between(T_s, T_0), s[..., None].expand(3, 5, 2), schedule)
    assert torch.allclose(v[..., 3:], target[..., 3:], atol=1e-6)
    step = so3_log(T_s[..., :3, :3].transpose(-1, -2) @ T_0[..., :3, :3])
    assert torch.allclose(v[..., 3:] * sigma, step, atol=1e-6)
    assert ComokPolicy(replace(TINY, rotation_power=power)).schedule == schedule


def assert_padding_invisible(m: ComokPolicy, x: PolicyInputs, T: torch.Tensor, s: torch.Tensor) -> None:
    """Padded pose slots and masked points change no real output of ``m``."""
    v = run(m, x, T, s)
    T2 = T.clone()
    T2[:, :, list(PADDED_SLOTS)] = se3.random_se3(B, N, len(PADDED_SLOTS), translation_std=3.0)
    real = list(REAL_SLOTS)
    assert torch.allclose(run(m, x, T2, s)[:, :, real], v[:, :, real], atol=1e-6)
    points = x.points.clone()
    points[~x.point_mask] = 5.0 * torch.randn(int((~x.point_mask).sum()), 3)
    assert torch.allclose(run(m, replace(x, points=points), T, s), v, atol=1e-6)


def randomise_relative(m: ComokPolicy, seed: int = 3) -> None:
    """Give the (zero-started) relative-attention projections random weights."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in m.named_parameters():
            if ".rel_" in name or name.startswith("out_body."):
                p.copy_(0.2 * torch.randn(p.shape, generator=gen))


def test_relative_attention_matches_per_pair_keys_and_values() -> None:
    """The factored form equals attention with an explicit key ``k + W_k rel`` and value
    ``v + W_v rel`` for every (query, key) pair; masked keys get no weight."""
    from comok.policy.layers import Attention

    torch.manual_seed(0)
    W, h, F, Lq, Lk = 16, 2, 6, 5, 7
    attn = Attention(W, h, relative_dim=F).double()
    with torch.no_grad():
        attn.rel_k.weight.normal_()  # type: ignore[union-attr]
        attn.rel_v.weight.normal_()  # type: ignore[union-attr]
    x, mem = torch.randn(2, Lq, W, dtype=torch.float64), torch.randn(2, Lk, W, dtype=torch.float64)
    rel = torch.randn(2, Lq, Lk, F, dtype=torch.float64)
    allowed = torch.ones(2, 1, Lk, dtype=torch.bool)
    allowed[:, :, -2:] = False
    got = attn(x, mem, allowed, rel=rel)
    d = W // h
    q = attn.q(x).view(2, Lq, h, d)
    k, v = attn.kv(mem).chunk(2, dim=-1)
    k_pair = (k[:, None] + attn.rel_k(rel)).view(2, Lq, Lk, h, d)  # type: ignore[misc]
    v_pair = (v[:, None] + attn.rel_v(rel)).view(2, Lq, Lk, h, d)  # type: ignore[misc]
    logits = torch.einsum("bqhd,bqkhd->bhqk", q, k_pair) / d**0.5
    weights = torch.softmax(logits.masked_fill(~allowed[:, None], float("-inf")), dim=-1)
    expected = attn.out(torch.einsum("bhqk,bqkhd->bqhd", weights, v_pair).reshape(2, Lq, W))
    assert torch.allclose(got, expected, atol=1e-10)
    # changing a masked key's pair features changes nothing
    rel2 = rel.clone()
    rel2[:, :, -2:] = 100.0
    assert torch.allclose(attn(x, mem, allowed, rel=rel2), got, atol=1e-10)


def test_unfused_attention_equals_the_fused_kernel() -> None:
    """``fused=False`` (the decoder's self-attention) computes the fused kernel's values, per-query
    masks included, and masked keys get no weight."""
    from comok.policy.layers import Attention

    torch.manual_seed(0)
    fused = Attention(16, 2).double()
    plain = Attention(16, 2, fused=False).double()
    plain.load_state_dict(fused.state_dict())
    x, mem = torch.randn(3, 5, 16, dtype=torch.float64), torch.randn(3, 7, 16, dtype=torch.float64)
    allowed = torch.rand(3, 5, 7) < 0.6
    allowed[..., 0] = True  # every query may look at some key
    got = plain(x, mem, allowed)
    assert torch.allclose(got, fused(x, mem, allowed), atol=1e-12)
    mem2 = mem.clone()
    mem2[:, 3:] = 50.0
    allowed[..., 3:] = False
    assert torch.allclose(plain(x, mem2, allowed), plain(x, mem, allowed), atol=1e-12)


def test_relative_attention_starts_as_the_model_without_it(reference: Reference) -> None:
    from comok.policy.trainer import load_extended

    m, x, T, s, v = reference
    rel = ComokPolicy(replace(TINY, relative_attention=True)).eval()
    load_extended(rel, m)
    assert torch.allclose(run(rel, x, T, s), v, atol=1e-5)
    randomise_relative(rel)
    assert not torch.allclose(run(rel, x, T, s), v, atol=1e-4)  # and once trained it does change


def test_relative_features_see_points_from_the_pose() -> None:
    """A rigid motion of the pose and the point centres together leaves the features unchanged;
    turning the pose alone changes them."""
    torch.manual_seed(0)
    m = ComokPolicy(replace(TINY, relative_attention=True)).eval()
    from comok.policy.model import SceneMemory

    gen = torch.Generator().manual_seed(6)
    f64 = torch.float64  # the top band's wavelength is 1/128 of a unit
    T = se3.random_se3(B, N, L, translation_std=0.5, generator=gen, dtype=f64)
    centres = 0.3 * torch.randn(B, 10, 3, generator=gen, dtype=f64)
    A = torch.randn(B, 10, 3, 3, generator=gen, dtype=f64)
    shapes = A @ A.transpose(-1, -2)
    tokens = torch.zeros(B, 13, TINY.width)  # 10 point tokens, 3 text tokens
    allowed = torch.ones(B, 1, 13, dtype=torch.bool)
    memory = SceneMemory(tokens, [], allowed, tokens[:, :L], tokens[:, :L, 0] > 0, centres, shapes)
    f = m.relative_features(memory, T)
    assert f.shape == (B, N * L, 13, 6 * TINY.fourier_bands + 6)
    assert bool((f[:, :, 10:] == 0).all())  # the text tokens have no place
    G = se3.random_se3(translation_std=0.4, generator=gen, dtype=f64)
    R_G = G[:3, :3]
    moved = replace(memory, point_centres=centres @ R_G.T + G[:3, 3], point_shapes=R_G @ shapes @ R_G.T)
    assert torch.allclose(m.relative_features(moved, G @ T), f, atol=1e-9)
    turned = T.clone()
    turned[..., :3, :3] = T[..., :3, :3] @ se3.random_se3(translation_std=0.0, generator=gen, dtype=f64)[:3, :3]
    assert not torch.allclose(m.relative_features(memory, turned), f, atol=1e-2)
    # the shape entries: a patch elongated along the world x reads as elongated along the pose's
    # own axis that points along the world x
    line = torch.zeros(1, 1, 3, 3, dtype=f64)
    line[..., 0, 0] = 1.0
    yaw = torch.eye(4, dtype=f64)
    yaw[:2, :2] = torch.tensor([[0.0, -1.0], [1.0, 0.0]], dtype=f64)  # pose x = world y, pose y = world -x
    tok = tokens[:1, :1]
    one = SceneMemory(tok, [], allowed[:1, :, :1], tok, tok[..., 0] > 0, centres[:1, :1], line)
    entries = m.relative_features(one, yaw.expand(1, 1, 1, 4, 4))[0, 0, 0, -6:]
    from comok.policy.pointcloud import SHAPE_GAIN

    pose_frame = torch.tensor([0.0, 1.0, 0.0, 0.0, 0.0, 0.0], dtype=f64)  # (xx, yy, zz, xy, xz, yz)
    expected = SHAPE_GAIN * (pose_frame - torch.tensor([1, 1, 1, 0, 0, 0]) / 3)
    assert torch.allclose(entries, expected)


def test_group_shapes_are_trace_normalised_covariances() -> None:
    from comok.policy.pointcloud import Grouping, group_shapes

    gen = torch.Generator().manual_seed(8)
    stretch = torch.tensor([3.0, 1.0, 0.1], dtype=torch.float64)
    points = torch.randn(1, 20, 3, generator=gen, dtype=torch.float64) * stretch
    nb = torch.arange(20).view(1, 2, 10)
    mask = torch.ones(1, 2, 10, dtype=torch.bool)
    mask[0, 1, 1:] = False  # the second group has one point only
    g = Grouping(centre=nb[..., 0], neighbours=nb, neighbour_mask=mask, token_mask=torch.ones(1, 2, dtype=torch.bool))
    C = group_shapes(points, g)
    expected = torch.cov(points[0, :10].T)
    assert torch.allclose(C[0, 0], expected / expected.trace())
    assert torch.allclose(C[0, 1], torch.eye(3, dtype=torch.float64) / 3)


def test_relative_attention_keeps_padding_invisible(reference: Reference) -> None:
    _, x, T, s, _ = reference
    m = model(replace(TINY, relative_attention=True))
    randomise_relative(m)
    assert_padding_invisible(m, x, T, s)


def test_denoising_vector_body_term_acts_in_the_pose_frame() -> None:
    """With only the pose-frame outputs, the translation step is ``R_s u`` and the rotation step
    ``c_out w`` about the pose's own axes."""
    gen = torch.Generator().manual_seed(9)
    T_s = se3.random_se3(2, 3, 4, translation_std=0.5, generator=gen, dtype=torch.float64)
    sigma_r = torch.full((2, 3), 0.4, dtype=torch.float64)
    body = 0.5 * torch.randn(2, 3, 4, 6, generator=gen, dtype=torch.float64)
    zeros = torch.zeros(2, 3, 4, 3, dtype=torch.float64)
    v = as_vector(
        T_s, sigma_r, *clean_estimate(T_s, sigma_r, zeros, torch.zeros(2, 3, 4, 6, dtype=torch.float64), 1.0, body)
    )
    # f_r = 0 leaves the world-frame estimate at R_s (c_skip only rescales its columns)
    c_out = 0.4 / (0.4**2 + 1.0) ** 0.5
    assert torch.allclose(v[..., :3], (T_s[..., :3, :3] @ body[..., :3, None])[..., 0], atol=1e-10)
    assert torch.allclose(v[..., 3:] * 0.4, c_out * body[..., 3:], atol=1e-10)


def test_region_shape_starts_as_the_model_without_it_and_reads_the_region(reference: Reference) -> None:
    from comok.policy.trainer import load_extended

    m, x, T, s, v = reference
    shaped = ComokPolicy(replace(TINY, region_shape=True)).eval()
    load_extended(shaped, m)
    assert torch.allclose(run(shaped, x, T, s), v, atol=1e-5)
    with torch.no_grad():
        assert shaped.region_in is not None
        shaped.region_in.weight.normal_(generator=torch.Generator().manual_seed(2))
    assert not torch.allclose(run(shaped, x, T, s), v, atol=1e-4)
    assert_padding_invisible(shaped, x, T, s)


def test_pose_body_starts_as_the_model_without_it_and_steps_in_the_pose_frame(reference: Reference) -> None:
    """``pose_body`` adds only the zero-start head of the pose-frame step: a warm start computes
    the same function; once trained, the head's translation turns with each pose."""
    from comok.policy.trainer import load_extended

    m, x, T, s, v = reference
    bodied = ComokPolicy(replace(TINY, pose_body=True)).eval()
    load_extended(bodied, m)
    assert torch.allclose(run(bodied, x, T, s), v, atol=1e-5)
    assert bodied.out_body is not None
    with torch.no_grad():  # only the head's translation bias: the step is R_s u for a fixed u
        bodied.out_body.bias[:3] = torch.tensor([0.3, -0.2, 0.1])
    moved = run(bodied, x, T, s)
    expected = v[..., :3] + (T[..., :3, :3] @ bodied.out_body.bias[:3, None].detach())[..., 0]
    real = pose_valid(TINY, x.stage_mask, x.frame_mask, x.is_gripper)[:, None].expand(B, N, L)
    assert torch.allclose(moved[..., :3][real], expected[real], atol=1e-4)
    assert torch.allclose(moved[..., 3:], v[..., 3:], atol=1e-5)
    assert_padding_invisible(bodied, x, T, s)


def test_region_features_turn_with_the_pose_and_not_with_the_scene() -> None:
    """Turning scene and poses together about the vertical leaves each pose's view of its
    regions' shapes unchanged; turning the poses alone does not."""
    from comok.policy.model import SceneMemory

    m = ComokPolicy(replace(TINY, region_shape=True)).eval()
    f64 = torch.float64
    gen = torch.Generator().manual_seed(10)
    A = torch.randn(B, L, 2, 3, 3, generator=gen, dtype=f64)
    shapes = A @ A.transpose(-1, -2)
    shapes = shapes / shapes.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None]
    T = se3.random_se3(B, N, L, translation_std=0.5, generator=gen, dtype=f64)
    tok = torch.zeros(B, 1, TINY.width)
    memory = SceneMemory(tok, [], tok[..., 0] > 0, tok, tok[..., 0] > 0, slot_regions=shapes)
    f = m.region_features(memory, T)
    assert f.shape == (B, N, L, 12)
    G = se3.random_se3(translation_std=0.3, generator=gen, dtype=f64)
    turned = replace(memory, slot_regions=G[:3, :3] @ shapes @ G[:3, :3].T)
    assert torch.allclose(m.region_features(turned, G @ T), f, atol=1e-9)
    assert not torch.allclose(m.region_features(turned, T), f, atol=1e-3)


def test_region_shapes_average_each_regions_tokens() -> None:
    from comok.policy.pointcloud import region_shapes

    cfg = TINY
    T = cfg.groups_all + cfg.num_regions * cfg.groups_per_region
    gen = torch.Generator().manual_seed(11)
    shapes = torch.rand(1, T, 3, 3, generator=gen)
    mask = torch.ones(1, T, dtype=torch.bool)
    g = cfg.groups_per_region
    mask[0, cfg.groups_all + g : cfg.groups_all + 2 * g] = False  # region 1 (stage 0's o_env) is empty
    mask[0, cfg.groups_all] = False  # region 0 lost one token
    out = region_shapes(cfg, shapes, mask)
    assert out.shape == (1, cfg.s_max, 2, 3, 3)
    assert torch.allclose(out[0, 0, 0], shapes[0, cfg.groups_all + 1 : cfg.groups_all + g].mean(0))
    assert torch.allclose(out[0, 0, 1], torch.eye(3) / 3)
    assert torch.allclose(out[0, 1, 0], shapes[0, cfg.groups_all + 2 * g : cfg.groups_all + 3 * g].mean(0))


def test_canonical_yaw_names_the_principal_horizontal_axis() -> None:
    from comok.policy.pointcloud import canonical_yaw

    for angle in (-1.2, -0.3, 0.0, 0.7, 1.5):
        axis = torch.tensor([torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle)), 0.0])
        side = torch.tensor([-axis[1], axis[0], 0.0])
        up = torch.tensor([0, 0, 1.0])
        shape = 0.5 * torch.outer(axis, axis) + 0.2 * torch.outer(side, side) + 0.3 * torch.outer(up, up)
        R = canonical_yaw(shape)
        assert torch.allclose(R @ R.T, torch.eye(3), atol=1e-6) and torch.isclose(torch.det(R), torch.tensor(1.0))
        assert torch.isclose((R[:, 0] @ axis).abs(), torch.tensor(1.0), atol=1e-6)  # x along the axis, either way
        assert torch.allclose(R[2], torch.tensor([0, 0, 1.0]))  # a turn about z
        # the shape seen from the frame is diagonal in xy, the long side first
        seen = R.T @ shape @ R
        assert abs(float(seen[0, 1])) < 1e-6 and float(seen[0, 0]) > float(seen[1, 1])
    assert torch.allclose(canonical_yaw(torch.eye(3) / 3), torch.eye(3))  # isotropic: no turn


Turned = tuple[PolicyInputs, torch.Tensor, torch.Tensor]


def turned_about_z(x: PolicyInputs, T: torch.Tensor, angle: torch.Tensor) -> Turned:
    """The scenes and their poses turned about the vertical by ``angle (B,)`` [rad]; and the turns ``(B, 3, 3)``."""
    Rz = so3_exp(angle[:, None] * torch.tensor([0.0, 0.0, 1.0]))
    T2 = T.clone()
    T2[..., :3, :] = Rz[:, None, None] @ T[..., :3, :]
    return replace(x, points=x.points @ Rz.transpose(-1, -2)), T2, Rz


@pytest.mark.parametrize("frame", ["axis", "faces"])
def test_canonical_yaw_makes_the_model_invariant_to_turning_the_scene(reference: Reference, frame: str) -> None:
    """Scene and poses turned together about the vertical: the translation part of the vector
    turns with them and the rotation part (each pose's own frame) stays; without the option the
    network is not invariant. Turns stay off the half-turn cut of the axis angle."""
    from comok.policy.trainer import load_extended

    m, x, T, s, v = reference
    canon = ComokPolicy(replace(TINY, canonical_yaw=True, canonical_frame=frame)).eval()
    load_extended(canon, m)
    turn = scene_turn(x, frame)
    seen = torch.atan2(turn[:, 1, 0], turn[:, 0, 0])  # in (-pi/2, pi/2]
    angle = torch.where(seen < 0.5, torch.tensor(0.6), torch.tensor(-0.6))
    x2, T2, Rz = turned_about_z(x, T, angle)
    v_c, v_c2 = run(canon, x, T, s), run(canon, x2, T2, s)
    assert torch.allclose(v_c2[..., :3], (Rz[:, None, None] @ v_c[..., :3, None])[..., 0], atol=1e-4)
    assert torch.allclose(v_c2[..., 3:], v_c[..., 3:], atol=1e-4)
    v2 = run(m, x2, T2, s)
    assert not torch.allclose(v2[..., 3:], v[..., 3:], atol=1e-3)
    assert_padding_invisible(canon, x, T, s)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"canonical_yaw": True},
        {"canonical_yaw": True, "region_shape": True, "pose_patch": True},
        {"canonical_yaw": True, "canonical_frame": "faces", "pose_patch": True, "pose_body": True},
    ],
    ids=["plain", "canonical", "canonical-region-patch", "faces-patch-body"],
)
def test_clean_estimate_is_the_step_of_the_denoising_vector(reference: Reference, options: dict[str, bool]) -> None:
    """What the sampler steps from, ``estimate``, is ``T (+) sigma v`` of ``denoise`` without the
    log / exp round trip of the rotation: the same poses up to rounding, in double precision."""
    from comok.policy.diffusion import apply_tangent, denormalise

    _, x, _, s, _ = reference
    # poses made in double precision: a float32 rotation is orthonormal only to 1e-7, and the
    # log / exp round trip would project it
    Td = se3.random_se3(B, N, L, translation_std=0.5, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    m = model(replace(TINY, **options)).double()
    if m.out_body is not None:  # switch on the pose-frame head, which starts at zero
        torch.nn.init.normal_(m.out_body.weight, std=0.1)
    with torch.no_grad():
        memory = m.encode(replace(x, points=x.points.double(), task_text=x.task_text.double(),
                                  stage_text=x.stage_text.double()))  # fmt: skip
        sd = s.double()
        step = denormalise(m.denoise(memory, Td, sd), sd[..., None].expand(B, N, L), m.schedule)
        T0 = m.estimate(memory, Td, sd)
    assert torch.allclose(T0, apply_tangent(Td, step), atol=1e-9)
    assert not torch.allclose(T0, Td, atol=1e-3)  # the network did move the poses


def test_canonical_frame_must_be_known() -> None:
    with pytest.raises(InvalidInputError, match="valid: \\['axis', 'faces'\\]"):
        replace(TINY, canonical_frame="box")


def test_faces_frame_of_a_scene_is_that_of_its_last_stages_env_region() -> None:
    """``scene_turn(x, "faces")`` reads the last real stage's o_env: a box there gives a frame on
    its faces, and the axis frame of the same scene is another one."""
    x = random_inputs(1, 2048, seed=4)
    last = int(x.stage_mask[0].sum()) - 1
    region = x.env[0, last] & x.point_mask[0]
    yaw = 0.35
    box = box_faces(0.1, 0.1, yaw, n=int(region.sum()))[0]
    points = x.points.clone()
    points[0, region] = box
    x = replace(x, points=points)
    assert off_faces(frame_angle(scene_turn(x, "faces")[0]), yaw) < 1.5
    assert not torch.allclose(scene_turn(x, "faces"), scene_turn(x, "axis"), atol=1e-3)


@pytest.mark.parametrize("options", [{}, {"relative_attention": True}, {"stage_attention_mask": True}])
def test_a_scene_alone_gives_what_it_gives_in_a_batch(options: dict[str, bool]) -> None:
    """Alone (as the sampler sees a scene), the tokens the scene lacks are dropped and, where
    nothing is left to mask, no mask is applied, over the scene tokens and over the chain's real
    slots; the outputs are those the scene has in a batch beside one with a third stage, where
    the same tokens stay and are masked."""
    from comok.policy.sampler import real_slots

    m = model(replace(TINY, **options))
    x = random_inputs(B)
    gen = torch.Generator().manual_seed(4)
    x.stage_mask[1, 2] = x.frame_mask[1, 2, 0] = True  # scene 1 has a third stage, scene 0 does not
    x.stage_text[1, 2] = torch.nn.functional.normalize(torch.randn(x.stage_text.shape[-1], generator=gen), dim=-1)
    x.env[1, 2], x.manipulated[1, 2] = x.env[1, 1], x.manipulated[1, 1]
    T, s = poses()
    with torch.no_grad():
        batch = m.denoise(m.encode(x), T, s)
        memory = m.encode(x.index(slice(0, 1)))
        slots, compact = real_slots(memory)
        alone = m.denoise(compact, T[:1, :, slots], s[:1])
    assert memory.tokens.shape[1] < m.encode(x).tokens.shape[1]  # the third stage's tokens are gone
    assert compact.pose_valid.all() and (memory.cross_allowed is None) == (not options.get("stage_attention_mask"))
    assert torch.allclose(alone, batch[:1, :, slots], atol=1e-5)

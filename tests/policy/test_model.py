"""The policy network: output shape, and that padding (pose slots, points, stages) changes nothing."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy, PolicyInputs, denoising_vector, pack_poses, pose_valid, unpack_poses
from tests.policy.synthetic import PADDED_SLOTS, REAL_SLOTS, TINY, random_inputs, randomise_output_layer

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
    v = denoising_vector(T_s, schedule.sigmas(s)[1], torch.zeros(3, 5, 2, 3, dtype=torch.float64), f_r, sd)
    target = normalise(tangent_between(T_s, T_0), s[..., None].expand(3, 5, 2), schedule)
    assert torch.allclose(v[..., 3:], target[..., 3:], atol=1e-6)
    step = so3_log(T_s[..., :3, :3].transpose(-1, -2) @ T_0[..., :3, :3])
    assert torch.allclose(v[..., 3:] * sigma, step, atol=1e-6)
    assert ComokPolicy(replace(TINY, rotation_power=power)).schedule == schedule

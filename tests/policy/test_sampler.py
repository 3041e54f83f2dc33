"""The sampler's ranking scores: the last step's own denoising error and the re-noised one."""

from __future__ import annotations

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.policy.diffusion import NoiseSchedule, apply_tangent
from comok.policy.model import ComokPolicy, SceneMemory
from comok.policy.sampler import SamplerConfig, last_step_score, sample_candidates
from tests.policy.synthetic import TINY, random_inputs, randomise_output_layer

SCHEDULE = NoiseSchedule()


def memory_with_valid(valid: torch.Tensor) -> SceneMemory:
    """A scene memory of which the score reads only ``pose_valid (B, L)``."""
    B, L = valid.shape
    return SceneMemory(
        tokens=torch.zeros(B, 1, 4),
        kv=[],
        cross_allowed=torch.ones(B, 1, 1, dtype=torch.bool),
        pose_context=torch.zeros(B, L, 4),
        pose_valid=valid,
    )


def test_last_step_score_is_the_error_of_the_step_back_to_the_previous_estimate() -> None:
    """The last step's input is the previous clean estimate plus noise: a network that points
    exactly back to it scores 0, one that misses by more scores lower, and padded slots count for
    nothing."""
    gen = torch.Generator().manual_seed(0)
    B, N, L = 1, 5, 4
    valid = torch.tensor([[True, True, True, False]])
    T0_before = se3.random_se3(B, N, L, translation_std=0.3, generator=gen)
    s = torch.full((B, N, L), 0.004)
    sigma_t, sigma_r = SCHEDULE.sigmas(s)
    n = torch.randn(B, N, L, 6, generator=gen)
    T = apply_tangent(T0_before, torch.cat((sigma_t[..., None] * n[..., :3], sigma_r[..., None] * n[..., 3:]), -1))
    memory = memory_with_valid(valid)

    exact = last_step_score(memory, T, s, T0_before, T0_before, SCHEDULE)
    assert exact.shape == (B, N)
    assert torch.allclose(exact, torch.zeros(B, N), atol=1e-6)

    # candidate i misses by i times a fixed fraction of the noise, in translation and rotation
    miss = (
        0.5
        * torch.arange(N, dtype=torch.float32)[None, :, None, None]
        * torch.cat((sigma_t[..., None].expand(B, N, L, 3), sigma_r[..., None].expand(B, N, L, 3)), -1)
    )
    T0 = apply_tangent(T0_before, miss * torch.tensor([1.0, -1.0, 0.5, 0.3, -0.2, 0.8]))
    score = last_step_score(memory, T, s, T0, T0_before, SCHEDULE)
    assert torch.all(score[0, 1:] < score[0, :-1]), score
    garbage = T0.clone()
    garbage[..., 3, :3, 3] += 5.0  # a padded slot far off
    assert torch.allclose(last_step_score(memory, T, s, garbage, T0_before, SCHEDULE), score)


def test_both_rankings_score_the_same_candidates() -> None:
    """The ranking comes after the reverse process: the candidates are the same whichever ranks
    them, and each ranking scores every candidate (finite, at most 0)."""
    torch.manual_seed(0)
    model = ComokPolicy(TINY).eval()
    randomise_output_layer(model)
    x = random_inputs(1)
    out = {}
    for ranking in ("last_step", "renoise"):
        cfg = SamplerConfig(num_candidates=6, steps=4, ranking=ranking)
        out[ranking] = sample_candidates(model, x, cfg, torch.Generator().manual_seed(3))
    (T_a, score_a), (T_b, score_b) = out["last_step"], out["renoise"]
    assert torch.equal(T_a, T_b)
    for score in (score_a, score_b):
        assert score.shape == (1, 6) and bool(torch.isfinite(score).all()) and bool((score <= 0).all())
    assert not torch.allclose(score_a, score_b)


def test_sampler_config_rejects_unknown_rankings_and_a_last_step_without_a_step_before() -> None:
    with pytest.raises(InvalidInputError, match="renoise, last_step"):
        SamplerConfig(ranking="likelihood")
    with pytest.raises(InvalidInputError, match="steps >= 2"):
        SamplerConfig(steps=1, ranking="last_step")
    assert SamplerConfig(steps=1).steps == 1

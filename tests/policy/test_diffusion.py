"""SE(3) score matching: the noising/target algebra, the sampler, and recovery of a 4-mode mixture."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.geometry.so3 import rotmat_to_rot6d
from comok.policy.diffusion import (
    NoiseSchedule,
    add_noise,
    apply_tangent,
    denormalise,
    from_vectors,
    normalise,
    sample,
    tangent_between,
)

SCHEDULE = NoiseSchedule()


def modes() -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    return se3.random_se3(4, translation_std=0.4, generator=gen)


def test_tangent_roundtrip_and_target_is_the_step_back() -> None:
    gen = torch.Generator().manual_seed(1)
    T0 = se3.random_se3(64, translation_std=0.5, generator=gen)
    s = SCHEDULE.sample_levels((64,), gen)
    T_s, target = add_noise(T0, s, SCHEDULE, gen)
    back = apply_tangent(T_s, denormalise(target, s, SCHEDULE))
    assert torch.allclose(back, T0, atol=1e-4)
    v = tangent_between(T0, T_s)
    assert torch.allclose(apply_tangent(T0, v), T_s, atol=1e-4)
    assert torch.allclose(normalise(denormalise(v, s, SCHEDULE), s, SCHEDULE), v, atol=1e-5)
    small = s < 0.3  # below the wrap-around, the normalised target is a unit-variance Gaussian
    assert 0.8 < float(target[small].std()) < 1.2


def test_levels_and_validation() -> None:
    levels = SCHEDULE.sampling_levels(8)
    assert levels[0] == 1.0 and math.isclose(float(levels[-1]), SCHEDULE.s_min, rel_tol=1e-5)
    assert torch.all(levels[1:] < levels[:-1])
    train = SCHEDULE.sample_levels((10000,), torch.Generator().manual_seed(0))
    assert float(train.min()) >= SCHEDULE.s_min and float(train.max()) <= 1.0
    with pytest.raises(InvalidInputError, match="steps"):
        SCHEDULE.sampling_levels(0)
    with pytest.raises(InvalidInputError, match="s_min"):
        NoiseSchedule(s_min=2.0)
    with pytest.raises(InvalidInputError, match="eta"):
        sample(lambda T, s: T, (2,), SCHEDULE, eta=2.0)


@pytest.mark.parametrize("power", [1.0, 0.5])
def test_exact_denoiser_of_one_pose_converges_onto_it(power: float) -> None:
    """Also with the rotation annealed at its own rate (``rotation_power``)."""
    target = modes()[0]
    schedule = NoiseSchedule(rotation_power=power)
    assert torch.allclose(schedule.sigmas(torch.tensor(0.04))[1], torch.tensor(math.pi * 0.04**power))

    def exact(T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        return normalise(tangent_between(T, target.expand_as(T)), s, schedule)

    for eta in (0.0, 0.5, 1.0):
        gen = torch.Generator().manual_seed(2)
        out = sample(from_vectors(exact, schedule), (32,), schedule, steps=8, eta=eta, generator=gen)
        assert float(se3.translation_distance(out, target).max()) < 1e-5
        assert float(se3.rotation_distance(out, target).max()) < 1e-4


class MLPDenoiser(nn.Module):
    """Noisy pose (translation + 6D rotation) and log-level in, normalised denoising vector out."""

    def __init__(self, width: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(9 + 16, width), nn.SiLU(), nn.Linear(width, width), nn.SiLU(),
            nn.Linear(width, width), nn.SiLU(), nn.Linear(width, 6),
        )  # fmt: skip
        self.register_buffer("freqs", torch.exp(torch.linspace(0.0, 4.0, 8)))

    def forward(self, T: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        phase = torch.log(s)[..., None] * self.freqs
        x = torch.cat((T[..., :3, 3], rotmat_to_rot6d(T[..., :3, :3]), phase.sin(), phase.cos()), dim=-1)
        out: torch.Tensor = self.net(x)
        return out


def test_sampler_recovers_every_mode_of_a_mixture() -> None:
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    centres = modes()
    model = MLPDenoiser()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=3000)
    for _ in range(3000):
        T0 = centres[torch.randint(4, (256,), generator=gen)]
        s = SCHEDULE.sample_levels((256,), gen)
        T_s, target = add_noise(T0, s, SCHEDULE, gen)
        loss = ((model(T_s, s) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    out = sample(from_vectors(model, SCHEDULE), (400,), SCHEDULE, steps=16, generator=torch.Generator().manual_seed(5))
    dt = se3.translation_distance(out[:, None], centres[None])  # (400, 4)
    dr = se3.rotation_distance(out[:, None], centres[None])
    nearest = (dt + dr).argmin(dim=1)
    err_t = dt.gather(1, nearest[:, None])[:, 0]
    err_r = dr.gather(1, nearest[:, None])[:, 0]
    counts = torch.bincount(nearest, minlength=4)
    assert torch.all(counts >= 40), counts  # every mode found, none starved (25% each ideally)
    assert float(err_t.median()) < 0.01 and float(err_r.median()) < math.radians(3)
    assert float((err_t < 0.05).float().mean()) > 0.85  # the rest fall between modes

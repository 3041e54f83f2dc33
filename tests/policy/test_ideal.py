"""The ideal denoiser: exact with one label, the posterior mean (lowest squared error) with several."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch

from comok.geometry.so3 import so3_exp
from comok.policy.diffusion import NoiseSchedule, add_noise
from comok.policy.ideal import ideal_vectors, log_likelihood

SCHEDULE = NoiseSchedule()


def chains(rotations_deg: list[float], translations: list[float]) -> torch.Tensor:
    """Label chains ``(C, 2, 4, 4)``: two slots each, turned about z and shifted along x."""
    T = torch.eye(4).repeat(len(rotations_deg), 2, 1, 1)
    for c, (deg, x) in enumerate(zip(rotations_deg, translations, strict=True)):
        T[c, :, :3, :3] = so3_exp(torch.tensor([0.0, 0.0, math.radians(deg)]))
        T[c, :, 0, 3] = x
        T[c, 1, 1, 3] = 0.2  # the second slot elsewhere
    return T


def draws(labels: torch.Tensor, level: float, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Noisy chains ``(n, 2, 4, 4)`` of labels drawn uniformly, and their targets ``(n, 2, 6)``."""
    gen = torch.Generator().manual_seed(seed)
    pick = torch.randint(len(labels), (n,), generator=gen)
    return add_noise(labels[pick], torch.full((n, 2), level), SCHEDULE, gen)


def test_one_label_is_denoised_exactly() -> None:
    labels = chains([30.0], [0.1])
    real = torch.tensor([True, True])
    for level in (0.01, 0.1, 0.3):
        T_s, target = draws(labels, level, 64, seed=0)
        assert torch.allclose(ideal_vectors(T_s, labels, real, level, SCHEDULE), target, atol=1e-4)


def test_likelihood_is_zero_at_the_label_and_falls_off() -> None:
    labels = chains([0.0, 90.0], [0.0, 0.3])
    real = torch.tensor([True, True])
    ll = log_likelihood(labels[:1], labels, real, sigma_t=0.05, sigma_r=0.2)  # (1, 2)
    assert abs(float(ll[0, 0])) < 1e-5  # no offset, and the measure's factor is 1 at theta = 0
    assert float(ll[0, 1]) < -10.0


def test_padded_slots_do_not_weigh() -> None:
    labels = chains([0.0, 90.0], [0.0, 0.3])
    moved = labels.clone()
    moved[:, 1, :3, 3] += 5.0  # far away, in the slot that is not real
    T_s, _ = draws(labels, 0.1, 16, seed=1)
    only_first = torch.tensor([True, False])
    a = ideal_vectors(T_s, labels, only_first, 0.1, SCHEDULE)[:, 0]
    b = ideal_vectors(T_s, moved, only_first, 0.1, SCHEDULE)[:, 0]
    assert torch.allclose(a, b, atol=1e-5)


def test_the_posterior_mean_has_the_lowest_error() -> None:
    """Among predictors of the drawn label's target, the posterior mean of the true noise model has
    the least mean squared error: less than a likelihood of too little or too much noise, and less
    than taking the nearest label's target."""
    labels = chains([0.0, 50.0, 100.0], [0.0, 0.05, -0.05])
    real = torch.tensor([True, True])
    level = 0.12  # sigma_r 0.38 rad, sigma_t 0.12: the labels overlap
    T_s, target = draws(labels, level, 6000, seed=2)

    def mse(pred: torch.Tensor) -> float:
        return float(((pred - target) ** 2).mean())

    best = mse(ideal_vectors(T_s, labels, real, level, SCHEDULE))
    for factor in (0.6, 1.6):
        wrong = NoiseSchedule(sigma_t_max=SCHEDULE.sigma_t_max * factor, sigma_r_max=SCHEDULE.sigma_r_max * factor)
        # weights of the wrong noise, targets normalised by the true one
        sigma_t, sigma_r = (float(x) for x in wrong.sigmas(torch.tensor(level)))
        w = torch.softmax(log_likelihood(T_s, labels, real, sigma_t, sigma_r), dim=-1)
        single = [ideal_vectors(T_s, labels[c : c + 1], real, level, SCHEDULE) for c in range(len(labels))]
        mixed = (w[..., None, None] * torch.stack(single, dim=1)).sum(1)
        assert best < mse(mixed), factor
    ll = log_likelihood(T_s, labels, real, *(float(x) for x in SCHEDULE.sigmas(torch.tensor(level))))
    nearest = ll.argmax(-1)
    single = torch.stack([ideal_vectors(T_s, labels[c : c + 1], real, level, SCHEDULE) for c in range(len(labels))], 1)
    assert best < mse(single[torch.arange(len(T_s)), nearest])
    assert best < mse(torch.zeros_like(target))


def test_label_tokens_check_the_drawn_chain_against_the_sample(tmp_path: Path) -> None:
    """The drawn chain's tokens are the sample's targets; a chain index that names another chain
    of the record (the record's chains out of the label arrays' order) is a clear error."""
    from comok.data.loader import ComokDataset, LoaderConfig
    from comok.errors import InvalidInputError
    from comok.policy.ideal import label_tokens
    from tests.policy.synthetic import make_dataset

    dataset = ComokDataset(make_dataset(tmp_path / "data", num=2), LoaderConfig(splits=("train",), augment=None))
    item, record = dataset[0], dataset.record(0)
    assert len(record.chains) > 1
    tokens = label_tokens(record, item, 3, 3)
    assert tokens.shape[1:] == (12, 4, 4)
    other = dict(item)
    other["chain_index"] = (int(item["chain_index"]) + 1) % len(record.chains)
    with pytest.raises(InvalidInputError, match="not chain"):
        label_tokens(record, other, 3, 3)

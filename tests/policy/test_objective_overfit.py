"""The loss decreases and a tiny model overfits a 16-sample dataset; the sampler then lands on the
memorised chains.

Sized for one slow CPU thread (about 10 s). Two choices make 150 steps enough:

* the noise floor ``s_min`` is 0.05 instead of 2e-3: below that, regressing the unit-variance
  noise needs the memorised pose to a precision of ``s_min`` (1 mm scale), which no 150-step
  model reaches, so the loss ratio would mostly measure the schedule, not learning;
* target rotations are spread about 0.4 rad per axis around the identity (translations 0.3 per
  axis): memorising 96 uniformly random rotations takes thousands of steps of this network.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from comok.geometry import se3
from comok.geometry.so3 import so3_exp
from comok.policy.diffusion import NoiseSchedule
from comok.policy.model import ComokPolicy, PolicyInputs
from comok.policy.objective import denoising_loss
from comok.policy.pointcloud import make_grouping
from comok.policy.sampler import SamplerConfig, sample_candidates
from tests.policy.synthetic import PADDED_SLOTS, REAL_SLOTS, TINY, random_inputs

CFG = replace(TINY, s_min=0.05)
SCENES, STEPS, LR, DRAWS = 16, 150, 5e-3, 4


def dataset() -> tuple[PolicyInputs, torch.Tensor]:
    """16 fixed scenes (grouping precomputed) and one fixed target chain ``(16, L, 4, 4)`` each."""
    x = random_inputs(SCENES, points=128, seed=0)
    x.grouping = make_grouping(CFG, x.points, x.point_mask, x.regions)
    gen = torch.Generator().manual_seed(1)
    T0 = se3.random_se3(SCENES, CFG.num_pose_tokens, translation_std=0.3, generator=gen)
    T0[..., :3, :3] = so3_exp(0.4 * torch.randn(SCENES, CFG.num_pose_tokens, 3, generator=gen))
    T0[:, list(PADDED_SLOTS)] = torch.eye(4)
    return x, T0


def eval_loss(model: ComokPolicy, x: PolicyInputs, T0: torch.Tensor, schedule: NoiseSchedule) -> float:
    """The loss with fixed levels and noise, averaged over three draws of 8."""
    model.eval()
    with torch.no_grad():
        values = [
            float(denoising_loss(model, x, T0, schedule, 8, torch.Generator().manual_seed(100 + i))[0])
            for i in range(3)
        ]
    return sum(values) / len(values)


def test_tiny_model_overfits_16_scenes_and_samples_their_chains() -> None:
    x, T0 = dataset()
    schedule = NoiseSchedule(s_min=CFG.s_min)
    torch.manual_seed(0)
    model = ComokPolicy(CFG)
    initial = eval_loss(model, x, T0, schedule)
    assert 0.7 < initial < 1.3  # the zero denoiser: the unit-variance target's mean square

    optimizer = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=0.0)
    gen = torch.Generator().manual_seed(2)
    model.train()
    for _ in range(STEPS):
        loss, parts = denoising_loss(model, x, T0, schedule, DRAWS, gen)
        optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        assert torch.isfinite(loss)
        assert abs((parts["loss_t"] + parts["loss_r"]) / 2 - float(loss.detach())) < 1e-4  # the parts average to it
    final = eval_loss(model, x, T0, schedule)
    assert final < 0.5 * initial, (initial, final)

    real = list(REAL_SLOTS)
    for b in (0, 5):
        T, score = sample_candidates(
            model, x.index(slice(b, b + 1)), SamplerConfig(num_candidates=4, steps=8), torch.Generator().manual_seed(3)
        )
        assert T.shape == (1, 4, CFG.num_pose_tokens, 4, 4) and score.shape == (1, 4)
        assert torch.equal(T[0, :, list(PADDED_SLOTS)], torch.eye(4).expand(4, len(PADDED_SLOTS), 4, 4))
        t = T[0][:, real, :3, 3]  # (4, 6, 3)
        own = float((t - T0[b, real, :3, 3]).norm(dim=-1).mean())
        others = [float((t - T0[c, real, :3, 3]).norm(dim=-1).mean()) for c in range(SCENES) if c != b]
        # the prior's translations are N(0, I): about 1.6 from any target; the targets of two scenes
        # are about 0.7 apart; the memorised chain is about 0.1 away
        assert own < 0.35, own
        assert own < 0.5 * sum(others) / len(others), (own, others)
        rot = float(se3.rotation_distance(T[0][:, real], T0[b, real].expand(4, -1, 4, 4)).mean())
        assert rot < 1.2, rot  # a uniform rotation is about 2.2 rad from the target on average


def test_affordance_weight_is_a_weighted_mean_over_slots() -> None:
    """loss(w) = (w A + F) / (w n_A + n_F), A / F the summed squared errors of the keypoint / frame
    slots: solve A and F from w = 1 and 3, then predict w = 5."""
    from comok.policy.model import pose_valid

    x, T0 = dataset()
    schedule = NoiseSchedule(s_min=CFG.s_min)
    torch.manual_seed(0)
    model = ComokPolicy(CFG).eval()
    valid = pose_valid(CFG, x.stage_mask, x.frame_mask, x.is_gripper)
    is_aff = model.slot_index == 0
    n_a, n_f = float((valid & is_aff).sum()) * 2 * 6, float((valid & ~is_aff).sum()) * 2 * 6
    assert n_a > 0 and n_f > 0  # the synthetic scenes have held-object stages

    def loss(w: float) -> float:
        with torch.no_grad():
            return float(denoising_loss(model, x, T0, schedule, 2, torch.Generator().manual_seed(7), w)[0])

    l1, l3 = loss(1.0), loss(3.0)
    # l1 (n_a + n_f) = A + F and l3 (3 n_a + n_f) = 3 A + F
    A = (l3 * (3 * n_a + n_f) - l1 * (n_a + n_f)) / 2
    F = l1 * (n_a + n_f) - A
    assert A > 0 and F > 0
    assert abs(loss(5.0) - (5 * A + F) / (5 * n_a + n_f)) < 1e-5
    assert abs(l3 - l1) > 1e-4  # the weight changes the loss

"""Helpers of the policy tests: a tiny network config, random network inputs with a fixed stage
layout, a fake sentence model, and a producer for small generated datasets with few texts."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Sequence
from pathlib import Path

import torch

from comok.data.generate import generate
from comok.data.schema import SceneSample
from comok.policy.config import TEXT_DIM, PolicyConfig
from comok.policy.model import PolicyInputs
from tests.data import synthetic_producer

TINY = PolicyConfig(
    width=32, heads=2, encoder_layers=1, decoder_layers=1, groups_all=8, groups_per_region=4, group_size=8
)
"""A network small enough for many forward passes per test on one CPU thread."""

S, K = 3, 3
STAGE_MASK = (True, True, False)
FRAME_MASK = ((True, True, False), (True, True, True), (False, False, False))
IS_GRIPPER = (True, False, False)
REAL_SLOTS = (1, 2, 4, 5, 6, 7)
"""Real pose slots of the layout: stage 0 (gripper, 2 frames) has no affordance slot (0) and no
third frame (3); stage 1 (object, 3 frames) has all four (4..7); stage 2 (8..11) is padded."""
PADDED_SLOTS = (0, 3, 8, 9, 10, 11)


def random_inputs(batch: int = 2, points: int = 256, seed: int = 0) -> PolicyInputs:
    """Scenes of three point blobs (mug, rack, table) in normalised units, every eighth point masked
    out (in every blob, so in every region); stage 0 is a gripper stage (env: mug), stage 1 moves the mug onto the rack,
    stage 2 is padding (no text, empty regions)."""
    gen = torch.Generator().manual_seed(seed)
    n = points // 4
    centres = torch.tensor([[-0.4, -0.3, 0.1], [0.4, 0.3, 0.3], [0.0, 0.0, -0.2]])
    spread = torch.tensor([0.08, 0.12, 0.5])
    instance = torch.cat((torch.zeros(n), torch.ones(n), torch.full((points - 2 * n,), 2.0))).long()
    pts = centres[instance] + spread[instance, None] * torch.randn(batch, points, 3, generator=gen)
    point_mask = torch.ones(batch, points, dtype=torch.bool)
    point_mask[:, 7::8] = False
    mug, rack = instance == 0, instance == 1
    manipulated = torch.zeros(batch, S, points, dtype=torch.bool)
    env = torch.zeros(batch, S, points, dtype=torch.bool)
    env[:, 0] = mug
    manipulated[:, 1] = mug
    env[:, 1] = rack
    stage_text = torch.nn.functional.normalize(torch.randn(batch, S, TEXT_DIM, generator=gen), dim=-1)
    stage_text[:, 2] = 0.0
    return PolicyInputs(
        points=pts,
        point_mask=point_mask,
        manipulated=manipulated,
        env=env,
        task_text=torch.nn.functional.normalize(torch.randn(batch, TEXT_DIM, generator=gen), dim=-1),
        stage_text=stage_text,
        stage_mask=torch.tensor(STAGE_MASK).expand(batch, S).clone(),
        frame_mask=torch.tensor(FRAME_MASK).expand(batch, S, K).clone(),
        is_gripper=torch.tensor(IS_GRIPPER).expand(batch, S).clone(),
        deformable=torch.zeros(batch, S, dtype=torch.bool),
    )


def randomise_output_layer(model: torch.nn.Module, seed: int = 1) -> None:
    """Give ``model.out`` (zero-initialised: the zero denoiser) random weights, so outputs depend
    on the inputs and invariance tests are not vacuous."""
    gen = torch.Generator().manual_seed(seed)
    out = model.out
    assert isinstance(out, torch.nn.Linear)
    with torch.no_grad():
        out.weight.copy_(0.3 * torch.randn(out.weight.shape, generator=gen))
        out.bias.copy_(0.1 * torch.randn(out.bias.shape, generator=gen))


class FakeSentenceModel:
    """Stands in for all-MiniLM-L6-v2 (about 10 s to load on the test machine): a fixed unit vector
    per string, derived from its SHA-256, so embeddings are deterministic across processes."""

    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def encode(self, texts: Sequence[str], convert_to_tensor: bool, normalize_embeddings: bool) -> torch.Tensor:
        assert convert_to_tensor and normalize_embeddings
        self.calls.append(list(texts))
        rows = []
        for t in texts:
            seed = int.from_bytes(hashlib.sha256(t.encode()).digest()[:8], "little")
            rows.append(torch.randn(TEXT_DIM, generator=torch.Generator().manual_seed(seed)))
        return torch.nn.functional.normalize(torch.stack(rows), dim=-1)

    def eval(self) -> FakeSentenceModel:
        return self


def few_text_producer(task: str, split: str, seed: int) -> SceneSample:
    """:func:`tests.data.synthetic_producer` with one task text for every scene (three texts in all)."""
    return dataclasses.replace(synthetic_producer(task, split, seed), task_text="hang the mug on the rack")


FEW_TEXTS = "tests.policy.synthetic:few_text_producer"


def make_dataset(out: Path, num: int = 8, num_points: int = 128) -> Path:
    """A small generated dataset (mug_on_rack, train split; two-stage chains with K = 2 and 3)."""
    generate(
        "mug_on_rack",
        "train",
        num,
        out,
        seed=0,
        num_points=num_points,
        shard_size=num,
        sampling="random",
        producer=FEW_TEXTS,
        progress=False,
    )
    return out


def box_faces(length: float, width: float, yaw: float, n: int = 1500, seed: int = 0) -> torch.Tensor:
    """``(1, n, 3)``: points on the top and two side faces a camera above one corner sees of a
    ``length x width x 0.08`` box turned by ``yaw`` [rad], each face sampled by its area."""
    gen = torch.Generator().manual_seed(seed)
    h = 0.08
    areas = torch.tensor([length * width, length * h, width * h])
    face = torch.multinomial(areas, n, replacement=True, generator=gen)
    u, v = torch.rand(n, generator=gen) - 0.5, torch.rand(n, generator=gen)
    top = torch.stack((u * length, (v - 0.5) * width, torch.full_like(u, h)), -1)
    long_side = torch.stack((u * length, torch.full_like(u, width / 2), v * h), -1)
    short_side = torch.stack((torch.full_like(u, length / 2), u * width, v * h), -1)
    pts = torch.where((face == 0)[:, None], top, torch.where((face == 1)[:, None], long_side, short_side))
    c, s = math.cos(yaw), math.sin(yaw)
    turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (pts @ turn.T)[None]


def frame_angle(R: torch.Tensor) -> float:
    """The turn about z of ``R (3, 3)`` [deg]."""
    return math.degrees(math.atan2(float(R[1, 0]), float(R[0, 0])))


def off_faces(angle: float, yaw: float) -> float:
    """How far [deg] a frame at ``angle`` lies from the nearest face direction of a box at ``yaw`` [rad]."""
    return abs((angle - math.degrees(yaw) + 45) % 90 - 45)

"""The shipped default model loads, knows every task's texts, and samples valid chains."""

from __future__ import annotations

import torch

from comok.policy.checkpoint import DEFAULT_MODEL, FORMAT, load_default_policy
from comok.policy.sampler import SamplerConfig, sample_candidates
from comok.tasks import TASK_NAMES
from tests.policy.synthetic import random_inputs


def test_shipped_model_loads_and_samples() -> None:
    policy = load_default_policy()
    assert policy.config["format"] == FORMAT and policy.config["step"] == policy.config["train"]["steps"]
    size = sum(p.stat().st_size for p in DEFAULT_MODEL.iterdir())
    assert size <= 25 * 2**20, size
    texts = set(policy.texts.table)
    for needed in ("hang the mug on the rack", "pour water into the container", "insert the cable into the clamp"):
        assert needed in texts
    # every table of the report whose first column is the task names known tasks only
    first_cells: list[str] = []
    header: str | None = None
    for line in (DEFAULT_MODEL / "actions.md").read_text().splitlines():
        if not line.startswith("|"):
            header = None  # a table ends at the first line that is not one of its rows
            continue
        cell = line.split("|")[1].strip()
        if header is None:
            header = cell
        elif header == "task" and not cell.startswith("---"):
            first_cells.append(cell)
    assert first_cells and set(first_cells) <= set(TASK_NAMES)
    x = random_inputs(1, points=1024)
    x.task_text = policy.texts.embed(["hang the mug on the rack"])
    x.stage_text[:] = policy.texts.embed_nested([["grasp the mug", "hang the mug on the rack"]], policy.model.cfg.s_max)
    T, score = sample_candidates(
        policy.model, x, SamplerConfig(num_candidates=4, steps=4), torch.Generator().manual_seed(1)
    )
    R = T[..., :3, :3]
    assert torch.isfinite(T).all() and torch.isfinite(score).all()
    assert torch.allclose(R.transpose(-1, -2) @ R, torch.eye(3).expand_as(R), atol=1e-4)


def test_the_shipped_model_carries_its_ranking_heads() -> None:
    """The shipped folder's ranking heads load beside its weights (their digest matches), one for
    grasp and placement, one for mug on rack and one for pour, each reading the held object and ranking its
    held-back scenes' candidates better than the sampler's order."""
    policy = load_default_policy()
    assert policy.ranker is not None
    assert [h.tasks for h in policy.ranker.heads] == [("grasp", "stable_placement"), ("mug_on_rack",), ("pour",)]
    for head in policy.ranker.heads:
        assert head.cfg.moved
        for task in head.tasks:
            assert head.figures[task]["top6_ranker"] > head.figures[task]["top6_sampler"]

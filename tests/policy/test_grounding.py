"""Region grounding: instance splitting, the network's invariances, overfitting a small dataset,
training save -> resume -> load, and the observation path for unlabelled clouds."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from comok.policy import text as text_module
from comok.policy.grounding import GroundingConfig, GroundingNet, grounding_loss, iou, split_instances
from comok.policy.grounding_train import (
    DEFAULT_TRAIN,
    Grounder,
    evaluate_grounding,
    load_grounding,
    train_grounding,
)
from comok.policy.text import TextCache
from tests.policy.synthetic import FakeSentenceModel, make_dataset

TINY = GroundingConfig(width=32, heads=2, layers=1, groups=16, group_size=16)


def test_split_instances_separates_blobs_and_drops_specks() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal((0.0, 0.0, 0.0), 0.01, (200, 3))
    b = rng.normal((0.3, 0.0, 0.0), 0.01, (120, 3))
    speck = rng.normal((0.0, 0.3, 0.0), 0.001, (5, 3))
    points = np.concatenate([a, b, speck, rng.normal((0, 0, 1), 0.01, (50, 3))])
    mask = np.zeros(len(points), bool)
    mask[:325] = True  # a, b and the speck; not the last blob
    parts = split_instances(points, mask, link=0.02, min_points=20)
    assert [int(p.sum()) for p in parts] == [200, 120]
    assert parts[0][:200].all() and parts[1][200:320].all()
    assert split_instances(points, np.zeros(len(points), bool)) == []


def test_network_is_equivariant_to_point_order() -> None:
    torch.manual_seed(0)
    net = GroundingNet(TINY).eval()
    points = torch.rand(1, 300, 3)
    text, role = torch.randn(1, 2, 384), torch.tensor([[0, 1]])
    perm = torch.randperm(300)
    with torch.no_grad():
        a = net(points, text, role)
        b = net(points[:, perm], text, role)
    assert a.shape == (1, 2, 300)
    assert torch.allclose(a[:, :, perm], b, atol=1e-4)


def test_loss_ignores_padded_queries() -> None:
    logits = torch.randn(1, 2, 50)
    target = torch.rand(1, 2, 50) > 0.5
    mask = torch.tensor([[True, False]])
    other = logits.clone()
    other[:, 1] = 100.0  # the padded query's logits are anything
    assert torch.allclose(grounding_loss(logits, target, mask), grounding_loss(other, target, mask))
    assert torch.equal(iou(target, target), torch.ones(1, 2))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("grounding")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(text_module, "_MODEL", FakeSentenceModel())
        data = make_dataset(root / "data", num=8, num_points=256)
        cfg = dataclasses.replace(DEFAULT_TRAIN, steps=120, batch_size=4, warmup=10, checkpoint_every=60, log_every=20)
        train_grounding(data, root / "run", TINY, cfg, progress=False)
    return data, root / "run"


def test_training_learns_the_regions(trained: tuple[Path, Path]) -> None:
    data, run = trained
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["loss"] < 0.6 * rows[0]["loss"]
    results = evaluate_grounding(load_grounding(run), data, split="train", per_task=8)
    assert results["all"]["iou"] > 0.6, results


def test_resume_continues_to_the_same_weights(trained: tuple[Path, Path], tmp_path: Path) -> None:
    data, run = trained
    cfg = dataclasses.replace(DEFAULT_TRAIN, steps=120, batch_size=4, warmup=10, checkpoint_every=60, log_every=20)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(text_module, "_MODEL", FakeSentenceModel())
        train_grounding(data, tmp_path / "r", TINY, cfg, progress=False, max_steps=50)  # interrupted
        assert json.loads((tmp_path / "r" / "checkpoint" / "config.json").read_text())["step"] == 50
        train_grounding(data, tmp_path / "r", resume=True, progress=False)
        with pytest.raises(ValueError, match="--resume"):
            train_grounding(data, tmp_path / "r", TINY, cfg, progress=False)
    a, b = load_grounding(run).net.state_dict(), load_grounding(tmp_path / "r").net.state_dict()
    for key in a:
        assert torch.allclose(a[key], b[key], atol=1e-5), key


def test_grounder_gives_instances_in_metres(trained: tuple[Path, Path]) -> None:
    _, run = trained
    model = load_grounding(run)
    grounder = Grounder(model, min_points=1)
    points = np.random.default_rng(0).uniform(-1, 1, (256, 3))
    (found,) = grounder.instances(points, 0.5, [("grasp the mug", 1)])
    assert all(m.shape == (256,) and m.dtype == bool for m in found)
    assert isinstance(model.texts, TextCache) and "grasp the mug" in model.texts.table

"""Model folders: the save/load round trip, and errors that name the damaged file; the text cache."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from comok.errors import InvalidInputError
from comok.policy import text as text_module
from comok.policy.checkpoint import CONFIG, TEXTS, WEIGHTS, CheckpointError, load_policy, save_model_folder
from comok.policy.config import TEXT_DIM
from comok.policy.model import ComokPolicy
from comok.policy.sampler import SamplerConfig, sample_candidates
from comok.policy.text import TextCache
from tests.policy.synthetic import TINY, random_inputs, randomise_output_layer

SAMPLER = SamplerConfig(num_candidates=3, steps=4)


def random_texts(*names: str, seed: int = 0) -> TextCache:
    gen = torch.Generator().manual_seed(seed)
    return TextCache({n: torch.nn.functional.normalize(torch.randn(TEXT_DIM, generator=gen), dim=0) for n in names})


@pytest.fixture(autouse=True)
def no_sentence_model(monkeypatch: pytest.MonkeyPatch) -> None:
    """Nothing here may load the sentence model (every string is cached)."""

    def fail() -> None:
        raise AssertionError("the sentence model was asked for")

    monkeypatch.setattr(text_module, "sentence_model", fail)


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    model = ComokPolicy(TINY)
    randomise_output_layer(model)
    out = tmp_path / "model"
    save_model_folder(out, model, random_texts("grasp the mug", "hang it"), {"policy": TINY.to_dict(), "step": 7})
    return out


def sample(model: ComokPolicy) -> tuple[torch.Tensor, torch.Tensor]:
    return sample_candidates(model, random_inputs(2, 128), SAMPLER, torch.Generator().manual_seed(4))


def test_round_trip_gives_identical_samples(folder: Path) -> None:
    torch.manual_seed(0)
    original = ComokPolicy(TINY)
    randomise_output_layer(original)
    loaded = load_policy(folder)
    assert loaded.path == folder and loaded.config["step"] == 7 and loaded.config["format"] == "comok.policy/1"
    assert loaded.model.cfg == TINY and not loaded.model.training
    assert loaded.texts.missing(["grasp the mug", "hang it", ""]) == []
    T_a, score_a = sample(original)
    T_b, score_b = sample(loaded.model)
    assert torch.equal(T_a, T_b) and torch.equal(score_a, score_b)
    # the samples depend on the weights: another initialisation differs
    torch.manual_seed(1)
    other = ComokPolicy(TINY)
    randomise_output_layer(other, seed=2)
    assert not torch.allclose(sample(other)[0], T_a, atol=1e-4)
    # a run folder loads its model/ sub-folder; saving again replaces the folder atomically
    assert load_policy(folder.parent).path == folder
    save_model_folder(folder, loaded.model, loaded.texts, {"policy": TINY.to_dict(), "step": 8})
    assert load_policy(folder).config["step"] == 8
    assert sorted(p.name for p in folder.parent.iterdir()) == ["model"]  # no .tmp / .old left behind


@pytest.mark.parametrize("damage", ["truncate", "header", "empty"])
def test_corrupt_weights_name_the_file(folder: Path, damage: str) -> None:
    path = folder / WEIGHTS
    data = path.read_bytes()
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "header":
        data = b"\xff" * 8 + data[8:]  # the header length
    else:
        data = b""
    path.write_bytes(data)
    with pytest.raises(CheckpointError, match=WEIGHTS) as info:
        load_policy(folder)
    assert str(path) in str(info.value)


def test_missing_files_and_wrong_format_name_the_file(folder: Path) -> None:
    config = json.loads((folder / CONFIG).read_text())
    (folder / CONFIG).write_text(json.dumps({**config, "format": "comok.policy/0"}))
    with pytest.raises(CheckpointError, match=r"config\.json: format 'comok\.policy/0'"):
        load_policy(folder)
    (folder / CONFIG).write_text("{not json")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_policy(folder)
    (folder / CONFIG).write_text(json.dumps({**config, "policy": {**config["policy"], "widht": 3}}))
    with pytest.raises(CheckpointError, match="widht"):
        load_policy(folder)
    (folder / CONFIG).write_text(json.dumps(config))
    (folder / TEXTS).write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match=TEXTS):
        load_policy(folder)
    (folder / WEIGHTS).unlink()
    with pytest.raises(CheckpointError, match=f"{WEIGHTS}: missing"):
        load_policy(folder)
    (folder / CONFIG).unlink()
    with pytest.raises(CheckpointError, match=f"{CONFIG}: missing"):
        load_policy(folder)


def test_weights_of_another_network_are_rejected(folder: Path) -> None:
    config = json.loads((folder / CONFIG).read_text())
    wider = replace(TINY, width=64, heads=2)
    (folder / CONFIG).write_text(json.dumps({**config, "policy": wider.to_dict()}))
    with pytest.raises(CheckpointError, match="shapes do not match"):
        load_policy(folder)
    deeper = replace(TINY, decoder_layers=2)
    (folder / CONFIG).write_text(json.dumps({**config, "policy": deeper.to_dict()}))
    with pytest.raises(CheckpointError, match=r"missing \['decoder\.1\."):
        load_policy(folder)


def test_text_cache_round_trip(tmp_path: Path) -> None:
    cache = random_texts("grasp the mug", "hang the mug on the rack", "stage 1 of the mug", "é ünïcode")
    cache.save(tmp_path / "texts.safetensors")
    back = TextCache.load(tmp_path / "texts.safetensors")
    assert set(back.table) == set(cache.table)
    for t, v in cache.table.items():
        assert torch.equal(back.table[t], v), t
    assert torch.equal(back.table[""], torch.zeros(TEXT_DIM))
    emb = back.embed_nested([["grasp the mug", "stage 1 of the mug"], ["é ünïcode"]], 3)
    assert emb.shape == (2, 3, TEXT_DIM)
    assert torch.equal(emb[0, 1], cache.table["stage 1 of the mug"])
    assert torch.equal(emb[1, 1:], torch.zeros(2, TEXT_DIM))
    assert back.embed(["hang the mug on the rack"]).shape == (1, TEXT_DIM)
    with pytest.raises(InvalidInputError, match="not a sentence"):
        back.add(["   "])  # rejected before the sentence model is asked


def test_text_cache_rejects_wrong_widths(tmp_path: Path) -> None:
    TextCache({"short": torch.zeros(10)}).save(tmp_path / "bad.safetensors")
    with pytest.raises(InvalidInputError, match="short"):
        TextCache.load(tmp_path / "bad.safetensors")

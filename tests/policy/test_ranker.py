"""The learned ranking head: its features, its fit, its files and how the sampler uses it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from comok.errors import InvalidInputError
from comok.geometry import se3
from comok.policy.checkpoint import load_policy
from comok.policy.model import ComokPolicy
from comok.policy.ranker import (
    RANKER_CONFIG,
    RANKER_WEIGHTS,
    Ranker,
    RankerConfig,
    RankerError,
    RankingHead,
    candidate_features,
    feature_size,
    fit_head,
    load_ranker,
    save_ranker,
    top_k_success,
    weights_digest,
)
from comok.policy.sampler import SamplerConfig, real_slots, sample_candidates
from tests.policy.synthetic import PADDED_SLOTS, TINY, random_inputs, randomise_output_layer


def tiny_model() -> ComokPolicy:
    torch.manual_seed(0)
    model = ComokPolicy(TINY).eval()
    randomise_output_layer(model)
    return model


def test_features_of_the_full_layout_equal_those_of_the_compacted_slots() -> None:
    """The sampler hands the head its compacted real slots, the fit the whole layout: the same
    candidates give the same features, whatever the padded slots hold."""
    model = tiny_model()
    x = random_inputs(2)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        memory = model.encode(x)
        T = se3.random_se3(2, 5, memory.pose_valid.shape[1], translation_std=0.3, generator=gen)
        full = candidate_features(model, memory, T)
        slots, compact = real_slots(memory)
        assert torch.allclose(candidate_features(model, compact, T[:, :, slots]), full, atol=1e-5)
        junk = T.clone()
        junk[:, :, list(PADDED_SLOTS), :3, 3] += 3.0
        assert torch.allclose(candidate_features(model, memory, junk), full, atol=1e-5)
    assert full.shape == (2, 5, feature_size(model, False))
    D = model.cfg.width
    assert torch.equal(full[..., 4 * D :], torch.zeros(2, 5, 2 * D))  # stage 2 is padding
    assert not torch.equal(full[..., : 2 * D], full[..., 2 * D : 4 * D])


def test_the_held_objects_summary_is_zero_but_for_held_stages_and_leaves_the_network_alone() -> None:
    """With ``moved``: the summary of the held mug's stage is there, in the full layout and the
    compacted slots alike; the gripper stage's and the padded stage's parts are zero; and encoding
    the held objects for the head does not change the network's output."""
    from comok.policy.ranker import moved_summary

    model = tiny_model()
    x = random_inputs(2)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        plain, memory = model.encode(x), model.encode(x, moved=True)
        T = se3.random_se3(2, 4, memory.pose_valid.shape[1], translation_std=0.3, generator=gen)
        assert torch.equal(
            model.denoise(plain, T, torch.full((2, 4), 0.1)), model.denoise(memory, T, torch.full((2, 4), 0.1))
        )
        full = candidate_features(model, memory, T, moved=True)
        slots, compact = real_slots(memory)
        assert torch.allclose(candidate_features(model, compact, T[:, :, slots], moved=True), full, atol=1e-5)
        summary = moved_summary(model, memory, model.into_seen(memory, T), torch.arange(T.shape[2])).view(2, 4, 3, -1)
    assert full.shape == (2, 4, feature_size(model, True))
    assert torch.equal(summary[:, :, 0], torch.zeros_like(summary[:, :, 0]))  # gripper stage
    assert torch.equal(summary[:, :, 2], torch.zeros_like(summary[:, :, 2]))  # padded stage
    assert bool(torch.isfinite(summary).all()) and summary[:, :, 1].abs().sum() > 0
    with pytest.raises(InvalidInputError, match="moved=True"):
        candidate_features(model, plain, T, moved=True)


def test_the_head_learns_which_candidates_succeed() -> None:
    """Candidates whose success is a noisy function of their features: the fit head's top 4 of 16
    succeed far more often than the candidates at large, on scenes it was not fit on."""
    gen = torch.Generator().manual_seed(0)
    f = torch.randn(60, 16, 12, generator=gen)
    signal = f[..., 0] + 0.5 * f[..., 3]
    ok = (signal + 0.3 * torch.randn(60, 16, generator=gen)) > 0.0
    cfg = RankerConfig(hidden=16, steps=300, batch=128, lr=3e-3)
    head = fit_head(f, ok, torch.arange(40), cfg, progress=False)
    with torch.no_grad():
        held = head(f[40:])
    assert held.shape == (20, 16)
    best = top_k_success(signal[40:], ok[40:], 4)  # ranked by the true signal
    assert top_k_success(held, ok[40:], 4) > 0.9 * best
    assert best > 0.9 > 0.6 > float(ok[40:].float().mean())


def test_ranker_config_names_the_bad_field() -> None:
    with pytest.raises(InvalidInputError, match=r"ranker\.hidden"):
        RankerConfig(hidden=0)
    with pytest.raises(InvalidInputError, match=r"ranker\.val_share"):
        RankerConfig(val_share=1.0)
    with pytest.raises(InvalidInputError, match=r"ranker\.lr"):
        RankerConfig(lr=0.0)


def fake_model_folder(tmp_path: Path, model: ComokPolicy) -> Path:
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(b"weights")  # only its digest is read here
    return folder


def test_save_load_round_trip_and_the_weights_it_was_fit_on(tmp_path: Path) -> None:
    model = tiny_model()
    folder = fake_model_folder(tmp_path, model)
    assert load_ranker(folder, model) is None  # no head: the sampler ranks alone
    torch.manual_seed(2)
    head = RankingHead(feature_size(model, False), RankerConfig(hidden=8, moved=False))
    save_ranker(folder, Ranker(head, ("grasp",), RankerConfig(hidden=8, moved=False), weights_digest(folder), {"x": 1}))
    loaded = load_ranker(folder, model)
    assert loaded is not None and loaded.tasks == ("grasp",) and loaded.figures == {"x": 1}
    f = torch.randn(3, feature_size(model, False))
    with torch.no_grad():
        assert torch.equal(loaded.head(f), head.eval()(f))

    (folder / "model.safetensors").write_bytes(b"other weights")
    with pytest.raises(RankerError, match="other network weights"):
        load_ranker(folder, model)
    (folder / RANKER_WEIGHTS).write_bytes(b"not safetensors")
    with pytest.raises(RankerError, match="unreadable ranking head"):
        load_ranker(folder, model)
    (folder / RANKER_CONFIG).write_text("{")
    with pytest.raises(RankerError, match="comok ranker fit"):
        load_ranker(folder, model)


def test_the_sampler_ranks_by_the_head_where_it_knows_the_task() -> None:
    """``auto``: the head's logits for scenes of its tasks, the renoise score for the others, the
    candidates themselves unchanged; ``learned`` asks for the head and names what is missing."""
    model = tiny_model()
    x = random_inputs(2)
    torch.manual_seed(3)
    ranker = Ranker(
        RankingHead(feature_size(model, False), RankerConfig(hidden=8, moved=False)).eval(),
        ("grasp",),
        RankerConfig(moved=False),
        "",
    )
    cfg = SamplerConfig(num_candidates=5, steps=3)
    T_plain, renoise = sample_candidates(model, x, cfg, torch.Generator().manual_seed(4))
    T, score = sample_candidates(model, x, cfg, torch.Generator().manual_seed(4), ranker, ["grasp", "pour"])
    assert torch.equal(T, T_plain)
    assert torch.equal(score[1], renoise[1])
    with torch.no_grad():
        memory = model.encode(x)
        expected = ranker.scores(model, memory, T)
    assert torch.allclose(score[0], expected[0], atol=1e-5)
    assert not torch.allclose(score[0], renoise[0])

    learned = SamplerConfig(num_candidates=5, steps=3, ranking="learned")
    with pytest.raises(InvalidInputError, match="does not know \\['pour'\\]"):
        sample_candidates(model, x, learned, None, ranker, ["grasp", "pour"])
    with pytest.raises(InvalidInputError, match="comok ranker fit"):
        sample_candidates(model, x, learned)


@pytest.mark.slow
def test_label_fit_and_predict_with_the_shipped_model(tmp_path: Path) -> None:
    """End to end on two generated training grasp scenes: label the first, then the one after
    it, then both (which labels nothing more), fit, load with the model, and the sampler ranks by
    the head."""
    from comok.cli.main import main
    from comok.data.loader import collate
    from comok.policy.checkpoint import DEFAULT_MODEL
    from comok.policy.evaluate import eval_dataset
    from comok.policy.predict import predict_batch
    from comok.policy.ranker_train import fit_ranker, label_candidates, read_labels

    data = tmp_path / "data"
    assert main(["generate", "--task", "grasp", "--split", "train", "--num", "2", "--out", str(data),
                 "--workers", "1", "--no-progress"]) == 0  # fmt: skip
    folder = tmp_path / "model"
    shutil.copytree(DEFAULT_MODEL, folder, ignore=shutil.ignore_patterns("ranker.*"))
    policy = load_policy(folder)
    labels = tmp_path / "labels"
    assert label_candidates(policy, [data], labels, ["grasp"], 1, candidates=4, progress=False) == 1
    assert label_candidates(policy, [data], labels, ["grasp"], 1, candidates=4, progress=False, first=1) == 1
    assert label_candidates(policy, [data], labels, ["grasp"], 2, candidates=4, progress=False) == 0
    with pytest.raises(InvalidInputError, match="another job"):
        label_candidates(policy, [data], labels, ["grasp"], 2, candidates=4, seed=1, progress=False)
    manifest, scenes = read_labels(labels)
    assert manifest["split"] == "train" and len(scenes) == 2
    assert all(t.shape == (4, policy.model.cfg.s_max * (1 + policy.model.cfg.k_max), 4, 4) for _, _, t, _ in scenes)

    ranker = fit_ranker(policy, labels, RankerConfig(steps=5, val_share=0.5), progress=False)
    assert ranker.tasks == ("grasp",) and ranker.figures["val_scenes"] == 1
    # two jobs' folders fit as one; a scene in both is refused
    halves = [tmp_path / "half0", tmp_path / "half1"]
    for half, file in zip(halves, sorted((labels / "scenes").iterdir()), strict=True):
        (half / "scenes").mkdir(parents=True)
        shutil.copy(labels / "labels.json", half / "labels.json")
        shutil.copy(file, half / "scenes" / file.name)
    both = fit_ranker(policy, halves, RankerConfig(steps=5, val_share=0.5), progress=False)
    assert both.figures["scenes"] == 2 and both.figures["labels"] == [str(h) for h in halves]
    with pytest.raises(InvalidInputError, match=r"as .* does"):
        fit_ranker(policy, [labels, halves[0]], RankerConfig(steps=5, val_share=0.5), progress=False)
    with pytest.raises(InvalidInputError, match="no labelled scenes of"):
        fit_ranker(policy, labels, RankerConfig(steps=5), progress=False, tasks=["pour"])
    save_ranker(folder, ranker)
    json.loads((folder / RANKER_CONFIG).read_text())
    loaded = load_policy(folder)
    assert loaded.ranker is not None and loaded.ranker.tasks == ("grasp",)
    dataset, _ = eval_dataset(loaded, [data], "train")
    chains = predict_batch(loaded, collate([dataset[0]]), [dataset.record(0).stage_manipulated],
                           SamplerConfig(num_candidates=4, steps=3, ranking="learned"))[0]  # fmt: skip
    scores = [c.score for c in chains]
    assert len(chains) == 4 and scores == sorted(scores, reverse=True)

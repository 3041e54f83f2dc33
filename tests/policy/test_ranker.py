"""The learned ranking head: its features, its fit, its files and how the sampler uses it."""

from __future__ import annotations

import copy
import dataclasses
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
    FORMAT,
    RANKER_CONFIG,
    RANKER_WEIGHTS,
    Head,
    LastStep,
    Ranker,
    RankerConfig,
    RankerError,
    RankingHead,
    candidate_features,
    feature_size,
    fit_head,
    load_ranker,
    read_level,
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


PLAIN = RankerConfig(hidden=8, moved=False)


def seeded() -> torch.Generator:
    return torch.Generator().manual_seed(7)


def test_features_of_the_full_layout_equal_those_of_the_compacted_slots() -> None:
    """The sampler hands the head its compacted real slots, the fit the whole layout: the same
    candidates with the same noise seed give the same features, whatever the padded slots hold."""
    model = tiny_model()
    x = random_inputs(2)
    gen = torch.Generator().manual_seed(1)
    with torch.no_grad():
        memory = model.encode(x)
        T = se3.random_se3(2, 5, memory.pose_valid.shape[1], translation_std=0.3, generator=gen)
        full = candidate_features(model, memory, T, PLAIN, generator=seeded())
        slots, compact = real_slots(memory)
        assert torch.allclose(
            candidate_features(model, compact, T[:, :, slots], PLAIN, generator=seeded()), full, atol=1e-5
        )
        junk = T.clone()
        junk[:, :, list(PADDED_SLOTS), :3, 3] += 3.0
        assert torch.allclose(candidate_features(model, memory, junk, PLAIN, generator=seeded()), full, atol=1e-5)
        other_noise = candidate_features(model, memory, T, PLAIN, generator=torch.Generator().manual_seed(8))
    assert full.shape == (2, 5, feature_size(model, False))
    D = model.cfg.width
    assert torch.equal(full[..., 4 * D :], torch.zeros(2, 5, 2 * D))  # stage 2 is padding
    assert not torch.equal(full[..., : 2 * D], full[..., 2 * D : 4 * D])
    assert not torch.allclose(other_noise, full)  # the features are read at re-noised candidates


def test_the_features_read_the_last_steps_states_at_the_heads_level() -> None:
    """Given the last step's states at the head's level, the features are made of them (no network
    call); at another level they are read again at the head's."""
    model = tiny_model()
    x = random_inputs(1)
    with torch.no_grad():
        memory = model.encode(x)
        T = se3.random_se3(1, 4, memory.pose_valid.shape[1], translation_std=0.3, generator=seeded())
        level = read_level(model, PLAIN.read_steps)
        h = torch.randn(1, 4, T.shape[2], model.cfg.width, generator=seeded())
        given = candidate_features(model, memory, T, PLAIN, LastStep(level, h))
        elsewhere = candidate_features(model, memory, T, PLAIN, LastStep(2 * level, h), seeded())
        read = candidate_features(model, memory, T, PLAIN, generator=seeded())
    D = model.cfg.width
    stage1 = torch.tensor([4, 5, 6, 7])  # the object stage's real slots
    assert torch.allclose(given[..., 2 * D : 3 * D], h[:, :, stage1].mean(2), atol=1e-6)
    assert torch.equal(elsewhere, read)
    assert level == pytest.approx(model.cfg.s_min ** (7 / 8))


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
        moved = RankerConfig(moved=True)
        full = candidate_features(model, memory, T, moved, generator=seeded())
        slots, compact = real_slots(memory)
        assert torch.allclose(
            candidate_features(model, compact, T[:, :, slots], moved, generator=seeded()), full, atol=1e-5
        )
        summary = moved_summary(model, memory, model.into_seen(memory, T), torch.arange(T.shape[2])).view(2, 4, 3, -1)
    assert full.shape == (2, 4, feature_size(model, True))
    assert torch.equal(summary[:, :, 0], torch.zeros_like(summary[:, :, 0]))  # gripper stage
    assert torch.equal(summary[:, :, 2], torch.zeros_like(summary[:, :, 2]))  # padded stage
    assert bool(torch.isfinite(summary).all()) and summary[:, :, 1].abs().sum() > 0
    with pytest.raises(InvalidInputError, match="moved=True"):
        candidate_features(model, plain, T, moved)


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


def two_heads(model: ComokPolicy) -> Ranker:
    torch.manual_seed(2)
    grasp = Head(RankingHead(feature_size(model, False), PLAIN).eval(), ("grasp", "stable_placement"), PLAIN, {"x": 1})
    mug = Head(RankingHead(feature_size(model, False), PLAIN).eval(), ("mug_on_rack",), PLAIN)
    return Ranker([grasp, mug], "")


def test_save_load_round_trip_and_the_weights_it_was_fit_on(tmp_path: Path) -> None:
    model = tiny_model()
    folder = fake_model_folder(tmp_path, model)
    assert load_ranker(folder, model) is None  # no head: the sampler ranks alone
    ranker = two_heads(model)
    ranker.weights_digest = weights_digest(folder)
    save_ranker(folder, ranker)
    loaded = load_ranker(folder, model)
    assert loaded is not None and loaded.tasks == ("grasp", "mug_on_rack", "stable_placement")
    assert [h.tasks for h in loaded.heads] == [h.tasks for h in ranker.heads]
    assert loaded.heads[0].figures == {"x": 1} and not loaded.moved
    f = torch.randn(3, feature_size(model, False))
    with torch.no_grad():
        for mine, theirs in zip(loaded.heads, ranker.heads, strict=True):
            assert torch.equal(mine.net(f), theirs.net(f))
        assert not torch.equal(loaded.heads[0].net(f), loaded.heads[1].net(f))

    doc = json.loads((folder / RANKER_CONFIG).read_text())
    doc["heads"][1]["tasks"] = ["grasp"]
    (folder / RANKER_CONFIG).write_text(json.dumps(doc))
    with pytest.raises(RankerError, match="two heads"):
        load_ranker(folder, model)
    (folder / RANKER_CONFIG).write_text(json.dumps({**doc, "format": "comok.ranker/1"}))
    with pytest.raises(RankerError, match=f"expected '{FORMAT}'.*comok ranker fit"):
        load_ranker(folder, model)
    save_ranker(folder, ranker)
    (folder / "model.safetensors").write_bytes(b"other weights")
    with pytest.raises(RankerError, match="other network weights"):
        load_ranker(folder, model)
    (folder / RANKER_WEIGHTS).write_bytes(b"not safetensors")
    with pytest.raises(RankerError, match="unreadable ranking head"):
        load_ranker(folder, model)
    (folder / RANKER_CONFIG).write_text("{")
    with pytest.raises(RankerError, match="comok ranker fit"):
        load_ranker(folder, model)


def test_a_head_fit_on_a_task_replaces_the_one_that_had_it() -> None:
    model = tiny_model()
    ranker = two_heads(model)
    new = Head(RankingHead(feature_size(model, False), PLAIN), ("grasp",), PLAIN)
    merged, replaced = ranker.with_head(new)
    assert replaced == [("grasp", "stable_placement")]
    assert [h.tasks for h in merged.heads] == [("mug_on_rack",), ("grasp",)]
    assert merged.tasks == ("grasp", "mug_on_rack")
    assert ranker.tasks == ("grasp", "mug_on_rack", "stable_placement")  # the ranker itself is unchanged


def test_the_sampler_ranks_by_the_heads_where_they_know_the_task() -> None:
    """``auto``: each head's logits for scenes of its tasks, read from the last step's states (no
    network call of its own), the renoise score for the other scenes, the candidates themselves
    unchanged; at another step count the states are read in one more call; ``learned`` asks for
    a head and names what is missing."""
    model = tiny_model()
    x = random_inputs(3)
    ranker = two_heads(model)
    steps = PLAIN.read_steps
    cfg = SamplerConfig(num_candidates=5, steps=steps)
    tasks = ["grasp", "pour", "mug_on_rack"]
    inputs: list[tuple[torch.Tensor, torch.Tensor]] = []
    estimate_states = model.estimate_states

    def recording(memory, T, s):  # type: ignore[no-untyped-def]
        inputs.append((T, s))
        return estimate_states(memory, T, s)

    model.estimate_states = recording  # type: ignore[method-assign]
    T_plain, renoise = sample_candidates(model, x, cfg, torch.Generator().manual_seed(4))
    inputs.clear()
    T, score = sample_candidates(model, x, cfg, torch.Generator().manual_seed(4), ranker, tasks)
    assert torch.equal(T, T_plain) and len(inputs) == steps
    assert torch.equal(score[1], renoise[1])
    with torch.no_grad():
        slots, compact = real_slots(model.encode(x))
        T_last, s_last = inputs[-1]
        h = model.pose_states(compact, model.into_seen(compact, T_last), s_last)
        last = LastStep(float(s_last[0, 0]), h)
        for row, head in ((0, ranker.heads[0]), (2, ranker.heads[1])):
            expected = head.net(candidate_features(model, compact, T[:, :, slots], PLAIN, last))
            assert torch.allclose(score[row], expected[row], atol=1e-5)
    assert not torch.allclose(score[0], renoise[0])

    calls = 0
    pose_pass = model.pose_pass  # every network pass goes through it

    def counting(*args):  # type: ignore[no-untyped-def]
        nonlocal calls
        calls += 1
        return pose_pass(*args)

    model.pose_pass = counting  # type: ignore[method-assign]
    at_its_steps = SamplerConfig(num_candidates=5, steps=steps, ranking="learned")
    sample_candidates(model, x.index(slice(0, 1)), at_its_steps, None, ranker, ["grasp"])
    assert calls == steps  # the reverse steps' calls alone: the head reads the last one's states
    calls = 0
    learned = SamplerConfig(num_candidates=5, steps=steps + 1, ranking="learned")
    _, other_steps = sample_candidates(model, x.index(slice(0, 1)), learned, None, ranker, ["grasp"])
    assert calls == steps + 2 and bool(torch.isfinite(other_steps).all())  # the head's states read once more
    with pytest.raises(InvalidInputError, match="does not know \\['pour'\\]"):
        sample_candidates(model, x, learned, None, ranker, tasks)
    with pytest.raises(InvalidInputError, match="comok ranker fit"):
        sample_candidates(model, x, learned)


@pytest.mark.slow
def test_label_fit_and_predict_with_the_shipped_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """End to end on two generated training grasp scenes: label the first, then the one after
    it, then both (which labels nothing more), fit, refit with the CLI beside another task's head,
    load with the model, and the sampler ranks by the head."""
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

    head = fit_ranker(policy, labels, RankerConfig(steps=5, val_share=0.5), progress=False)
    assert head.tasks == ("grasp",) and head.figures["val_scenes"] == 1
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
    pour_head = dataclasses.replace(head, net=copy.deepcopy(head.net), tasks=("pour",))
    save_ranker(folder, Ranker([head, pour_head], weights_digest(folder)))
    # `comok ranker fit` refits the grasp head and keeps the other task's
    assert main(["ranker", "fit", "--checkpoint", str(folder), "--labels", str(labels), "--steps", "5",
                 "--no-progress"]) == 0  # fmt: skip
    assert "replaced the head of grasp" in capsys.readouterr().out
    saved = json.loads((folder / RANKER_CONFIG).read_text())
    assert [h["tasks"] for h in saved["heads"]] == [["pour"], ["grasp"]]
    save_ranker(folder, Ranker([head], weights_digest(folder)))
    loaded = load_policy(folder)
    assert loaded.ranker is not None and loaded.ranker.tasks == ("grasp",)
    dataset, _ = eval_dataset(loaded, [data], "train")
    chains = predict_batch(loaded, collate([dataset[0]]), [dataset.record(0).stage_manipulated],
                           SamplerConfig(num_candidates=4, steps=3, ranking="learned"))[0]  # fmt: skip
    scores = [c.score for c in chains]
    assert len(chains) == 4 and scores == sorted(scores, reverse=True)

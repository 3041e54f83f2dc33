"""The trainer on a tiny generated dataset: metrics, checkpoints, exact resume, config errors, LR shape."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import torch

from comok.errors import InvalidInputError
from comok.policy import text as text_module
from comok.policy.checkpoint import RAW_WEIGHTS, STATE, WEIGHTS, load_policy, load_weights
from comok.policy.config import PolicyConfig
from comok.policy.model import ComokPolicy
from comok.policy.trainer import RunConfig, TrainConfig, load_run_config, lr_factor, train
from tests.policy.synthetic import TINY, FakeSentenceModel, make_dataset

CONFIG = RunConfig(
    policy=TINY,
    train=TrainConfig(steps=4, batch_size=4, draws=2, checkpoint_every=2, log_every=1, workers=0, warmup=2),
)
KEYS = {"step", "loss", "loss_t", "loss_r", "lr", "grad_norm", "samples_per_s"}
DETERMINISTIC = ("step", "loss", "loss_t", "loss_r", "lr", "grad_norm")


def metrics(run: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@dataclass
class Runs:
    data: Path
    whole: Path  # 4 steps in one call
    resumed: Path  # 2 steps, then resumed to 4
    half: list[dict[str, float]]  # metrics of the resumed run after its first call
    half_checkpoints: list[str]
    sentence_calls: list[list[str]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Runs]:
    """One dataset, one uninterrupted run and one interrupted-and-resumed run for the module.

    The sentence model is replaced by :class:`FakeSentenceModel` (the real one takes 10 s or more
    to load here); the trainer's text path is otherwise the real one (TextCache, checkpointed cache).
    """
    root = tmp_path_factory.mktemp("trainer")
    fake = FakeSentenceModel()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(text_module, "_MODEL", fake)
        data = make_dataset(root / "data", num=8, num_points=128)
        whole = train(data, root / "whole", CONFIG, progress=False)
        resumed = train(data, root / "resumed", CONFIG, progress=False, max_steps=2)
        half = metrics(resumed)
        half_checkpoints = sorted(p.name for p in (resumed / "checkpoints").iterdir())
        train(data, resumed, None, resume=True, progress=False)
        yield Runs(data, whole, resumed, half, half_checkpoints, fake.calls)


def test_metrics_and_run_folder(runs: Runs) -> None:
    records = metrics(runs.whole)
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    for r in records:
        assert set(r) == KEYS
        assert all(math.isfinite(r[k]) for k in KEYS)
        assert r["loss"] > 0 and r["grad_norm"] > 0 and r["samples_per_s"] > 0
        assert r["loss"] == pytest.approx((r["loss_t"] + r["loss_r"]) / 2, rel=1e-5)
    # warm-up over 2 steps (the logged LR is the next step's), then cosine down to the floor
    tc = CONFIG.train
    assert [r["lr"] for r in records] == pytest.approx([tc.lr * lr_factor(s, tc) for s in (1, 2, 3, 4)])
    assert sorted(p.name for p in (runs.whole / "checkpoints").iterdir()) == ["step_0000002", "step_0000004"]
    for name in (WEIGHTS, RAW_WEIGHTS, STATE):
        assert (runs.whole / "checkpoints" / "step_0000004" / name).is_file()
    saved = json.loads((runs.whole / "config.json").read_text())
    assert RunConfig.from_dict(saved) == CONFIG
    assert saved["data"] == [str(runs.data)]
    # the run's model folder loads, with every text of the dataset cached
    loaded = load_policy(runs.whole / "model")
    assert loaded.config["step"] == 4 and loaded.model.cfg == TINY
    assert loaded.texts.missing(["hang the mug on the rack", "grasp the mug", "stage 1 of the mug"]) == []
    # three texts, embedded in one batch per train() call, and never again on resume
    assert runs.sentence_calls == [["grasp the mug", "hang the mug on the rack", "stage 1 of the mug"]] * 2


def test_load_policy_accepts_a_run_folder(runs: Runs) -> None:
    assert load_policy(runs.whole).path == runs.whole / "model"


def test_resume_is_exact(runs: Runs) -> None:
    assert [r["step"] for r in runs.half] == [1, 2] and runs.half_checkpoints == ["step_0000002"]
    whole, resumed = metrics(runs.whole), metrics(runs.resumed)
    assert [r["step"] for r in resumed] == [1, 2, 3, 4]
    for a, b in zip(whole, resumed, strict=True):
        assert {k: a[k] for k in DETERMINISTIC} == {k: b[k] for k in DETERMINISTIC}
    for rel in ("model/" + WEIGHTS, "checkpoints/step_0000004/" + WEIGHTS, "checkpoints/step_0000004/" + RAW_WEIGHTS):
        assert (runs.whole / rel).read_bytes() == (runs.resumed / rel).read_bytes(), rel
    # the weights did train: the checkpoints of steps 2 and 4 differ
    step2 = (runs.whole / "checkpoints/step_0000002" / RAW_WEIGHTS).read_bytes()
    assert step2 != (runs.whole / "checkpoints/step_0000004" / RAW_WEIGHTS).read_bytes()


def test_checkpointed_folder_needs_resume_and_resume_needs_checkpoints(runs: Runs, tmp_path: Path) -> None:
    before = (runs.whole / "metrics.jsonl").read_bytes()
    with pytest.raises(InvalidInputError, match="already holds checkpoints"):
        train(runs.data, runs.whole, CONFIG, progress=False)
    assert (runs.whole / "metrics.jsonl").read_bytes() == before  # nothing was touched
    with pytest.raises(InvalidInputError, match="nothing to resume"):
        train(runs.data, tmp_path / "fresh", CONFIG, resume=True, progress=False)
    assert not (tmp_path / "fresh").exists()


def test_resume_can_move_the_end_of_the_run(runs: Runs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(text_module, "_MODEL", FakeSentenceModel())
    run = tmp_path / "longer"
    shutil.copytree(runs.whole, run)
    with pytest.raises(InvalidInputError, match="not after"):
        train(runs.data, run, None, resume=True, progress=False, horizon=3)
    with pytest.raises(InvalidInputError, match="only a resumed run"):
        train(runs.data, tmp_path / "new", CONFIG, progress=False, horizon=6)
    train(runs.data, run, None, resume=True, progress=False, horizon=6)
    steps = [m["step"] for m in metrics(run)]
    assert steps == [1, 2, 3, 4, 5, 6]
    saved = json.loads((run / "model" / "config.json").read_text())
    assert saved["train"]["steps"] == 6 and saved["horizon_changed_at"] == [4] and saved["step"] == 6


def test_init_starts_a_new_run_from_a_model(runs: Runs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(text_module, "_MODEL", FakeSentenceModel())
    source = load_policy(runs.whole)
    # the source model's own sizes win; extensions (pose_fourier, relative_attention, region_shape, canonical_yaw)
    # may be added, the schedule's rotation power changed
    on = {"pose_fourier": True, "relative_attention": True, "region_shape": True, "canonical_yaw": True,
          "rotation_power": 0.5}  # fmt: skip
    other_policy = dataclasses.replace(TINY, width=2 * TINY.width, **on)
    # one step at a vanishing learning rate: the weights stay the source's EMA weights
    still = dataclasses.replace(CONFIG.train, steps=1, lr=1e-12, warmup=1)
    config = RunConfig(policy=other_policy, train=still)
    run = train(runs.data, tmp_path / "tuned", config, progress=False, init=runs.whole)
    extended = dataclasses.replace(TINY, **on)  # the schedule may change too
    raw = ComokPolicy(extended)
    load_weights(raw, run / "checkpoints" / "step_0000001" / RAW_WEIGHTS)
    weights = raw.state_dict()
    for name, a in source.model.state_dict().items():
        assert torch.allclose(a, weights[name], atol=1e-9), name
    # the added projection starts (and, at this learning rate, stays) at zero: the same function
    extra = {n: t for n, t in weights.items() if n not in source.model.state_dict()}
    relative = {f"decoder.{i}.cross_attn.rel_{kv}.weight" for i in range(TINY.decoder_layers) for kv in "kv"}
    heads = {f"{name}.{p}" for name in ("pose_position", "out_body", "region_in") for p in ("weight", "bias")}
    assert set(extra) == heads | relative
    assert all(float(t.abs().max()) < 1e-9 for t in extra.values())
    saved = json.loads((run / "config.json").read_text())
    assert saved["init_from"] == str(source.path) and saved["init_step"] == 4
    assert PolicyConfig.from_dict(saved["policy"]) == extended
    # a schedule of its own, and resuming keeps the record
    tuned = train(runs.data, tmp_path / "tuned2", CONFIG, progress=False, max_steps=2, init=runs.whole)
    train(runs.data, tuned, None, resume=True, progress=False)
    assert [r["step"] for r in metrics(tuned)] == [1, 2, 3, 4]
    assert json.loads((tuned / "model" / "config.json").read_text())["init_from"] == str(source.path)
    with pytest.raises(InvalidInputError, match="drop --init"):
        train(runs.data, tuned, None, resume=True, progress=False, init=runs.whole)
    with pytest.raises(InvalidInputError, match="keep its extensions on"):  # cannot switch one off again
        train(runs.data, tmp_path / "off", CONFIG, progress=False, init=run)


def test_run_config_from_dict_rejects_unknown_keys() -> None:
    with pytest.raises(InvalidInputError, match=r"config\.train: unknown keys \['stepz'\]") as info:
        RunConfig.from_dict({"train": {"stepz": 3}})
    assert "valid keys" in str(info.value) and "'steps'" in str(info.value) and "'warmup'" in str(info.value)
    with pytest.raises(InvalidInputError, match=r"valid keys.*'width'"):
        RunConfig.from_dict({"policy": {"widht": 3}})
    with pytest.raises(InvalidInputError, match=r"valid keys.*'dropout'"):
        RunConfig.from_dict({"augment": {"drop": 0.1}})
    with pytest.raises(InvalidInputError, match=r"unknown sections \['optimiser'\]"):
        RunConfig.from_dict({"optimiser": {}})
    assert RunConfig.from_dict(CONFIG.to_dict()) == CONFIG
    assert RunConfig.from_dict({"train": {"steps": 9}}).train.steps == 9
    with pytest.raises(InvalidInputError, match=r"train\.batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(InvalidInputError, match=r"train\.affordance_weight"):
        TrainConfig(affordance_weight=0.0)
    assert RunConfig.from_dict({"train": {"affordance_weight": 3}}).train.affordance_weight == 3
    with pytest.raises(InvalidInputError, match=r"train\.object_weights\['box'\]"):
        TrainConfig(object_weights={"box": -1.0})
    assert RunConfig.from_dict({"train": {"object_weights": {"box": 3}}}).train.object_weights == {"box": 3}


def test_lr_factor_warms_up_linearly_then_follows_a_cosine() -> None:
    tc = TrainConfig(steps=110, warmup=10, min_lr_ratio=0.1)
    warm = [lr_factor(s, tc) for s in range(10)]
    assert warm == pytest.approx([(s + 1) / 10 for s in range(10)])
    assert lr_factor(10, tc) == pytest.approx(1.0)
    assert lr_factor(60, tc) == pytest.approx(0.1 + 0.9 * 0.5)  # half-way: the cosine's midpoint
    assert lr_factor(35, tc) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert lr_factor(110, tc) == pytest.approx(0.1) and lr_factor(500, tc) == pytest.approx(0.1)
    decay = [lr_factor(s, tc) for s in range(10, 111)]
    assert all(b < a for a, b in itertools.pairwise(decay))
    assert lr_factor(0, TrainConfig(steps=5, warmup=0)) == pytest.approx(1.0)  # no warm-up


CONFIGS = sorted(p.name for p in (Path(__file__).parents[2] / "configs").glob("*.json"))


@pytest.mark.parametrize("name", CONFIGS)
def test_configs_in_the_repository_load(name: str) -> None:
    cfg = load_run_config(Path(__file__).parents[2] / "configs" / name)  # validates every section
    # what docs/policy.md says of them
    assert cfg.policy.pose_fourier == name.startswith("finetune")
    grasp = (
        "finetune_patch_grasp.json",
        "finetune_patch_grasp_long.json",
        "finetune_patch_objects.json",
        "finetune_more_data.json",
        "finetune_faces.json",
        "finetune_moved.json",
    )
    patched = ("finetune_patch.json", "finetune_patch_pointnet.json", *grasp)
    canonical = ("finetune_canonical.json", "finetune_grasp.json", *patched)
    later = ("finetune_keypoint.json", "finetune_rotation.json", "finetune_relative.json", *canonical)
    assert (cfg.train.affordance_weight > 1) == (name in later)
    assert {"finetune_rotation.json": 0.5, "finetune_relative.json": 0.25}.get(name, 1.0) == cfg.policy.rotation_power
    assert cfg.policy.relative_attention == (name == "finetune_relative.json")
    assert cfg.policy.canonical_yaw == (name in canonical)
    assert cfg.policy.pose_patch == (name in patched)
    assert cfg.policy.patch_encoder == ("pointnet" if name == "finetune_patch_pointnet.json" else "moments")
    faces = ("finetune_faces.json", "finetune_moved.json")
    assert cfg.policy.canonical_frame == ("faces" if name in faces else "axis")
    assert cfg.policy.pose_body == cfg.policy.moved_object == (name == "finetune_moved.json")


def test_denoising_report_of_a_run(
    runs: Runs, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from comok.cli.main import main
    from comok.data.loader import ComokDataset, LoaderConfig
    from comok.policy.denoising_report import COMPONENTS, IDEAL, denoising_errors, slot_names

    monkeypatch.setattr(text_module, "_MODEL", FakeSentenceModel())
    policy = load_policy(runs.whole)
    dataset = ComokDataset(runs.data, LoaderConfig(splits=("train",), augment=None, s_max=TINY.s_max))
    # a network that outputs the zero vector scores 1 per component at small levels: the target is the noise
    monkeypatch.setattr(policy.model, "denoise", lambda memory, T, s: torch.zeros(*T.shape[:3], 6))
    errors, ideal, real = denoising_errors(policy, dataset, list(range(8)), levels=(0.01,), draws=64, seed=3)
    assert errors.shape == (1, TINY.num_pose_tokens, 7)  # the six components, then t_blind
    assert ideal.shape == (1, TINY.num_pose_tokens, 6)
    assert real.tolist() == [False, True, True, False, True, True, True, True, False, False, False, False]
    assert bool((abs(errors[0, real] - 1.0) < 0.25).all()), errors[0, real]
    # at so small a level the noisy chain names its label: the ideal denoiser is near exact
    assert bool((ideal[0, real] < 0.05).all()), ideal[0, real]
    assert bool(np.isnan(errors[0, ~real]).all()) and bool(np.isnan(ideal[0, ~real]).all())
    monkeypatch.undo()
    monkeypatch.setattr(text_module, "_MODEL", FakeSentenceModel())
    # the command: a table per task with the real slots, the JSON and the plot
    out = tmp_path / "denoising"
    code = main(
        [
            "eval",
            "denoising",
            "--checkpoint",
            str(runs.whole),
            "--data",
            str(runs.data),
            "--split",
            "train",
            "--scenes",
            "4",
            "--levels",
            "0.05",
            "0.5",
            "--draws",
            "2",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    report = json.loads((out / "denoising.json").read_text())
    entry = report["tasks"]["mug_on_rack"]
    names = slot_names(TINY.s_max, TINY.k_max)
    assert entry["scenes"] == 4 and entry["slots"] == [names[i] for i in (1, 2, 4, 5, 6, 7)]
    cells = [comp for by_level in entry["errors"].values() for comp in by_level.values()]
    figures = [comp[c] for comp in cells for c in COMPONENTS] + [comp["ideal"][c] for comp in cells for c in IDEAL]
    assert len(figures) == 6 * 2 * (len(COMPONENTS) + len(IDEAL)) and all(math.isfinite(v) and v >= 0 for v in figures)
    assert "| s1 frame 2 | 0.5 |" in (out / "denoising.md").read_text() and (out / "denoising.png").stat().st_size > 0
    # bad input: a clear message, not a trace
    base = ["eval", "denoising", "--checkpoint", str(runs.whole), "--data", str(runs.data), "--split", "train"]
    capsys.readouterr()
    assert main([*base, "--levels", "0", "--out", str(out)]) != 0
    assert "levels: must be in (0, 1]" in capsys.readouterr().err
    assert main([*base, "--tasks", "pour", "--out", str(out)]) != 0
    assert "tasks present: ['mug_on_rack']" in capsys.readouterr().err
    assert main([*base, "--objects", "box", "--out", str(out)]) != 0
    assert "no mug_on_rack scene is about ['box']" in capsys.readouterr().err
    # the scenes about one object: every mug-on-rack scene is about its mug
    one = tmp_path / "mugs"
    assert main([*base, "--objects", "mug", "--scenes", "2", "--levels", "0.1", "--draws", "1", "--out", str(one)]) == 0
    mugs = json.loads((one / "denoising.json").read_text())
    assert mugs["objects"] == ["mug"] and mugs["tasks"]["mug_on_rack"]["scenes"] == 2
    assert "scenes about mug only" in (one / "denoising.md").read_text()

"""``comok train`` and ``comok eval actions`` end to end on a tiny synthetic dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from comok.cli.main import main
from comok.policy import text as text_module
from tests.policy.synthetic import TINY, FakeSentenceModel, make_dataset


@pytest.fixture
def fake_sentences(monkeypatch: pytest.MonkeyPatch) -> FakeSentenceModel:
    fake = FakeSentenceModel()
    monkeypatch.setattr(text_module, "_MODEL", fake)
    return fake


def test_train_then_eval_actions(
    tmp_path: Path, fake_sentences: FakeSentenceModel, capsys: pytest.CaptureFixture[str]
) -> None:
    data = make_dataset(tmp_path / "data", num=6, num_points=128)
    config = tmp_path / "tiny.json"
    config.write_text(
        json.dumps(
            {
                "policy": TINY.to_dict(),
                "train": {"batch_size": 2, "draws": 2, "warmup": 1, "workers": 0, "log_every": 1},
            }
        )
    )
    run = tmp_path / "run"
    assert (
        main(
            ["train", "--data", str(data), "--out", str(run), "--config", str(config), "--steps", "3", "--no-progress"]
        )
        == 0
    )
    assert (run / "model" / "model.safetensors").is_file()
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 3
    assert json.loads((run / "config.json").read_text())["train"]["steps"] == 3

    out = tmp_path / "eval"
    args = ["eval", "actions", "--checkpoint", str(run), "--data", str(data), "--split", "train", "--scenes", "2"]
    args += ["--candidates", "4", "--steps", "2", "--no-execute", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    report = json.loads((out / "actions.json").read_text())
    task = report["tasks"]["mug_on_rack"]
    assert task["scenes"] == 2 and len(task["raw"]["t_mm"]) == 2 * 4
    assert task["t_mm"]["median"] >= 0 and 0 <= task["r_deg"]["median"] <= 180
    assert report["split"] == "train" and report["step"] == 3
    for name in ("actions.md", "errors.png", "candidates_mug_on_rack.png"):
        assert (out / name).stat().st_size > 0
    assert "| mug_on_rack | 2 |" in capsys.readouterr().out


def test_bad_arguments_are_reported_not_traced(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run")]) == 2
    assert "comok train: error" in capsys.readouterr().err
    assert main(["eval", "actions", "--checkpoint", str(tmp_path / "nope"), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "comok eval: error" in err and "config.json" in err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"train": {"stepz": 3}}))
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--config", str(bad)]) == 2
    assert "valid keys" in capsys.readouterr().err

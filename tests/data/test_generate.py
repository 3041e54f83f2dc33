"""Generation: seeds, resume after a failure or a kill, workers and machine shards, the CLI."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from comok.cli import data as data_cli
from comok.cli.data import parse_shard
from comok.data.generate import (
    GenerateConfig,
    GenerationError,
    build_record,
    generate,
)
from comok.data.schema import resample_indices
from comok.data.store import STAGING, DatasetStore, merge
from comok.errors import InvalidInputError
from tests.data import FAIL_AT_ENV, SYNTHETIC, synthetic_producer

ROOT = Path(__file__).resolve().parents[2]


def run(out: Path, **kwargs: object) -> object:
    settings: dict[str, object] = dict(task="mug_on_rack", split="train", num=7, out=out, seed=100, num_points=128,
                                       shard_size=3, producer=SYNTHETIC, progress=False)  # fmt: skip
    settings.update(kwargs)
    return generate(**settings)


def checksums(root: Path) -> dict[str, str]:
    return {name: info.sha256 for name, info in DatasetStore(root).manifest.shards.items()}


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reference") / "ds"
    run(out)
    return out


def test_samples_follow_the_seed_derivation(reference: Path) -> None:
    store = DatasetStore(reference)
    store.verify()
    assert len(store) == 7 and sorted(store.manifest.shards) == [f"mug_on_rack-train-{s:08d}" for s in (0, 3, 6)]
    for i in (0, 4, 6):
        record = store.record(i)
        assert (record.index, record.seed) == (i, 100 + i)
        direct = build_record(synthetic_producer("mug_on_rack", "train", 100 + i), "mug_on_rack", "train", 100, i,
                              128, "focus")  # fmt: skip
        assert np.array_equal(record.points, direct.points) and len(record.chains) == len(direct.chains)
    assert not list((reference / STAGING).rglob("*.npz"))  # staged samples are removed once written


def test_resume_after_a_failure_mid_shard_gives_the_same_dataset(
    tmp_path: Path, reference: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "ds"
    monkeypatch.setenv(FAIL_AT_ENV, str(100 + 4))  # sample 4: the second of shard 3..5
    with pytest.raises(GenerationError, match="sample 4"):
        run(out)
    assert sorted(checksums(out)) == ["mug_on_rack-train-00000000"]
    assert len(list((out / STAGING).rglob("*.npz"))) == 1  # sample 3 waits for its shard
    monkeypatch.delenv(FAIL_AT_ENV)
    summary = run(out)
    assert summary.samples_computed == 3  # 4, 5, 6: nothing done twice
    assert checksums(out) == checksums(reference)


def test_resume_after_sigkill_gives_the_same_dataset(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "ds"
    code = "from tests.data.test_generate import run; from pathlib import Path; import sys; run(Path(sys.argv[1]))"
    env = {**os.environ, FAIL_AT_ENV: f"kill:{100 + 5}"}
    proc = subprocess.run([sys.executable, "-c", code, str(out)], cwd=ROOT, env=env, capture_output=True)
    assert proc.returncode == -9, proc.stderr.decode()[-2000:]
    assert sorted(checksums(out)) == ["mug_on_rack-train-00000000"]
    assert run(out).samples_computed == 2
    assert checksums(out) == checksums(reference)


def test_two_workers_and_machine_shards_equal_one_run(tmp_path: Path, reference: Path) -> None:
    run(tmp_path / "w2", workers=2)
    assert checksums(tmp_path / "w2") == checksums(reference)
    run(tmp_path / "p0", shard=(0, 2))
    run(tmp_path / "p1", shard=(1, 2))
    assert sorted(checksums(tmp_path / "p0")) == ["mug_on_rack-train-00000000", "mug_on_rack-train-00000006"]
    merge([tmp_path / "p0", tmp_path / "p1"], tmp_path / "merged")
    assert checksums(tmp_path / "merged") == checksums(reference)


def test_growing_num_extends_the_stream(tmp_path: Path, reference: Path) -> None:
    run(tmp_path / "ds", num=4)
    assert DatasetStore(tmp_path / "ds").missing() == {}
    run(tmp_path / "ds")
    assert checksums(tmp_path / "ds") == checksums(reference)
    assert run(tmp_path / "ds", num=5).samples_computed == 0  # asking for fewer keeps what is there
    assert checksums(tmp_path / "ds") == checksums(reference)


def test_config_is_validated(tmp_path: Path, reference: Path) -> None:
    for bad, field in ((dict(split="val"), "split"), (dict(num=0), "num"), (dict(shard=(2, 2)), "shard"),
                       (dict(sampling="grid"), "sampling"), (dict(task="stack"), "stack")):  # fmt: skip
        with pytest.raises((InvalidInputError, KeyError), match=field):
            GenerateConfig(**{"task": "mug_on_rack", "split": "train", "num": 2, "out": tmp_path, **bad})
    with pytest.raises(InvalidInputError, match="seed"):
        run(reference, seed=5)  # the folder holds that stream with seed 100
    with pytest.raises(InvalidInputError, match="out"):
        generate("mug_on_rack", "train", 2)
    import fcntl

    with open(reference / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)  # as a running job would
        with pytest.raises(InvalidInputError, match="another job"):
            run(reference)
    assert parse_shard("1/4") == (1, 4)
    with pytest.raises(InvalidInputError, match="--shard"):
        parse_shard("4/4")


def test_resampling_is_fixed_size_and_seeded() -> None:
    pts = np.random.default_rng(0).normal(size=(500, 3)).astype(np.float32)
    for method in ("fps", "random"):
        a = resample_indices(500, 64, np.random.default_rng(1), method, pts)
        b = resample_indices(500, 64, np.random.default_rng(1), method, pts)
        assert np.array_equal(a, b) and len(set(a.tolist())) == 64
    few = resample_indices(10, 64, np.random.default_rng(1), "fps", pts[:10])
    assert len(few) == 64 and set(few.tolist()) == set(range(10))


def test_focus_sampling_caps_the_support_and_keeps_small_objects() -> None:
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-0.5, 0.5, (9000, 2)), np.zeros(9000)].astype(np.float32)
    mug = (rng.normal(size=(300, 3)) * 0.03 + (0.1, 0.0, 0.05)).astype(np.float32)
    pts = np.concatenate([table, mug])
    support = np.arange(len(pts)) < len(table)
    idx = resample_indices(len(pts), 1024, np.random.default_rng(1), "focus", pts, support)
    assert len(idx) == 1024 and len(set(idx.tolist())) == 1024
    assert int((~support[idx]).sum()) == 300  # every object point kept, the table fills up
    many = np.concatenate([table[:2000], np.tile(mug, (10, 1)) + rng.normal(size=(3000, 3)).astype(np.float32) * 1e-3])
    sup2 = np.arange(len(many)) < 2000
    idx2 = resample_indices(len(many), 1024, np.random.default_rng(1), "focus", many, sup2)
    assert int(sup2[idx2].sum()) == 256  # the table gets exactly its 25% share
    again = resample_indices(len(many), 1024, np.random.default_rng(1), "focus", many, sup2)
    assert np.array_equal(idx2, again)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="comok")
    data_cli.register(p.add_subparsers(dest="command", required=True))
    return p


def cli(*argv: str) -> int:
    args = parser().parse_args(list(argv))
    return int(args.run(args))


def test_data_info_show_and_verify(reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli("data", "info", str(reference)) == 0
    out = capsys.readouterr().out
    assert "7 samples in 3 shards" in out
    assert "mug_on_rack" in out and " 7 " in out
    assert cli("data", "verify", str(reference)) == 0
    assert cli("data", "show", str(reference), "--index", "2", "--out", str(tmp_path / "s.png")) == 0
    assert (tmp_path / "s.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli("data", "merge", str(reference), "--out", str(tmp_path / "m")) == 0
    assert checksums(tmp_path / "m") == checksums(reference)


def test_generate_command_on_mug_on_rack(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from comok.worlds.tasks import ground_truth, sample_scene

    out = tmp_path / "ds"
    # heldout seeds 0 and 1 draw the same mug, so its grasp set is checked once
    assert cli("generate", "--task", "mug_on_rack", "--split", "heldout", "--num", "2", "--out", str(out),
               "--workers", "1", "--points", "1024", "--no-progress") == 0  # fmt: skip
    assert "now holds 2 samples" in capsys.readouterr().out
    store = DatasetStore(out)
    store.verify()
    record = store.record(1)
    scene = sample_scene("mug_on_rack", 1, "heldout")
    assert record.points.shape == (1024, 3) and record.rgb is not None
    assert record.objects["mug"] == scene.world.objects["mug"].name
    assert (record.task_text, record.stage_texts, record.stage_env) == (scene.task_text, scene.stage_texts, scene.env)
    assert len(record.chains) == len(ground_truth(scene)) > 0
    assert "gripper/base" not in {record.names[i] for i in np.unique(record.instance) if i >= 0}
    mug = record.instance == record.names.index("mug")
    assert mug.sum() > 10
    hole = record.chains[0].stages[1].T_affordance[:3, 3]
    assert np.linalg.norm(record.points[mug] - hole, axis=1).min() < 0.03  # the keypoint sits on the mug

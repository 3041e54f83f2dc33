"""Two-process DDP training on CPU (gloo) through ``torchrun``: the same run folder as one process."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from comok.policy import text as text_module
from comok.policy.trainer import RunConfig, TrainConfig, train
from tests.policy.synthetic import TINY, FakeSentenceModel, make_dataset

ROOT = Path(__file__).resolve().parents[2]
CONFIG = RunConfig(policy=TINY, train=TrainConfig(steps=2, batch_size=4, draws=2, log_every=1, workers=0, warmup=1))

SCRIPT = """
import sys
from pathlib import Path

import torch

torch.set_num_threads(1)

from comok.policy import text
from comok.policy.trainer import RunConfig, train
from tests.policy.synthetic import FakeSentenceModel

text._MODEL = FakeSentenceModel()  # the real one loads for 10 s or more, in each process
config = RunConfig.from_dict({config})
train(Path(sys.argv[1]), Path(sys.argv[2]), config, progress=False)
"""


def records(run: Path) -> list[dict[str, float]]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_torchrun_two_processes_train_like_one(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = make_dataset(tmp_path / "data", num=8, num_points=128)
    monkeypatch.setattr(text_module, "_MODEL", FakeSentenceModel())
    single = train(data, tmp_path / "single", CONFIG, progress=False)

    script = tmp_path / "ddp_train.py"
    script.write_text(textwrap.dedent(SCRIPT).format(config=repr(CONFIG.to_dict())))
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))),
        "OMP_NUM_THREADS": "1",
    }
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--standalone"]
    proc = subprocess.run(
        [*command, str(script), str(data), str(tmp_path / "ddp")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ddp = tmp_path / "ddp"
    got, want = records(ddp), records(single)
    assert [r["step"] for r in got] == [r["step"] for r in want] == [1, 2]
    assert [set(r) for r in got] == [set(r) for r in want]
    assert all(r["loss"] > 0 and r["grad_norm"] > 0 for r in got)
    assert sorted(p.name for p in (ddp / "checkpoints").iterdir()) == ["step_0000002"]
    assert (ddp / "model" / "model.safetensors").is_file()

"""The comok command: help, validate (OK and every refusal, never a traceback), demo."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from comok.cli.main import main
from tests.action.test_serialize import BAD_DOCS, good_doc


def test_help_lists_subcommands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in ("validate", "demo"):
        assert name in out


def test_console_script_help() -> None:
    exe = Path(sys.executable).parent / "comok"
    result = subprocess.run([str(exe), "--help"], capture_output=True, text=True, check=False)
    assert result.returncode == 0 and "validate" in result.stdout


def test_validate_ok(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "good.json"
    path.write_text(json.dumps(good_doc()))
    assert main(["validate", str(path)]) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(f"OK {path}: 2 candidate(s), gripper(K=2) -> mug(K=3)")
    assert len(out.splitlines()) == 1


@pytest.mark.parametrize("name", sorted(BAD_DOCS))
def test_validate_refuses_each_bad_input(tmp_path: Path, name: str, capsys: pytest.CaptureFixture[str]) -> None:
    doc, pattern = BAD_DOCS[name]
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    assert main(["validate", str(path)]) == 1
    out = capsys.readouterr().out
    assert out.startswith(f"INVALID {path}")
    assert re.search(pattern, out)


def test_validate_in_a_subprocess_prints_no_traceback(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(BAD_DOCS["not a rotation"][0]))
    result = subprocess.run(
        [sys.executable, "-m", "comok.cli.main", "validate", str(path)], capture_output=True, text=True, check=False
    )
    assert result.returncode == 1 and "not orthonormal" in result.stdout
    assert "Traceback" not in result.stdout + result.stderr


@pytest.mark.parametrize("content", ["{not json", "", "\xff"])
def test_validate_refuses_unreadable_files(tmp_path: Path, content: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "broken.json"
    path.write_bytes(content.encode("latin-1"))
    assert main(["validate", str(path)]) == 1
    assert "INVALID" in capsys.readouterr().out


def test_validate_lists_every_problem_and_continues(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    doc = good_doc()
    doc["candidates"][0]["score"] = "x"
    doc["candidates"][1]["stages"][1]["T_action_seq"] = []
    bad.write_text(json.dumps(doc))
    good = tmp_path / "good.json"
    good.write_text(json.dumps(good_doc()))
    assert main(["validate", str(bad), str(tmp_path / "missing.json"), str(good)]) == 1
    out = capsys.readouterr().out
    assert "INVALID" in out and "2 problem(s)" in out and "does not exist" in out and f"OK {good}" in out


def test_demo_writes_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    expert = tmp_path / "expert"
    assert main(["demo", "--out", str(expert), "--tasks", "mug_on_rack", "--no-video", "--source", "expert"]) == 0
    report = (expert / "report.md").read_text()
    assert "| mug_on_rack | yes |" in report and "execution" in report
    assert main(["validate", str(expert / "mug_on_rack_chains.json")]) == 0
    assert (expert / "mug_on_rack_cloud.png").exists()
    assert "1/1 tasks succeeded" in capsys.readouterr().out


def test_demo_with_the_shipped_policy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from comok.execution.episode import OUTCOMES

    assert main(["demo", "--out", str(tmp_path), "--tasks", "grasp", "--no-video"]) == 0
    row = next(line for line in (tmp_path / "report.md").read_text().splitlines() if line.startswith("| grasp |"))
    assert row.split(" | ")[3] in OUTCOMES
    assert main(["validate", str(tmp_path / "grasp_chains.json")]) == 0
    assert "tasks succeeded" in capsys.readouterr().out

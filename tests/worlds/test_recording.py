"""Execution videos: frames are kept while the world steps and written as GIF or MP4."""

from __future__ import annotations

from pathlib import Path

import pytest

from comok.worlds.recording import Recorder, check_video_path
from comok.worlds.tasks import sample_scene

pytest.importorskip("mujoco")


@pytest.mark.parametrize("suffix", [".gif", ".mp4"])
def test_recorder_writes_gif_and_mp4(tmp_path: Path, suffix: str) -> None:
    if suffix == ".mp4":
        pytest.importorskip("av")
    scene = sample_scene("grasp", 0, gripper=False)
    with Recorder(scene.world, every=0.05) as rec:
        scene.world.step(100)
    if not rec.frames:
        pytest.skip("no off-screen OpenGL context on this machine")
    assert len(rec.frames) == 5
    out = rec.save(tmp_path / f"clip{suffix}")
    assert out is not None and out.stat().st_size > 100
    head = out.read_bytes()[:12]
    assert head.startswith(b"GIF8") if suffix == ".gif" else head[4:8] == b"ftyp"


def test_unknown_video_format_is_refused() -> None:
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        check_video_path("episode.avi")

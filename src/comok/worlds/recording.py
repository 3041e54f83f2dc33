"""Record an episode as a GIF: frames rendered off-screen while the world steps."""

from __future__ import annotations

import io
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.errors import InvalidInputError, MissingExtraError
from comok.fileio import atomic_write_bytes
from comok.worlds.mj import require_mujoco
from comok.worlds.world import World

DEFAULT_VIEW = {"lookat": (0.52, 0.0, 0.15), "distance": 1.05, "azimuth": 205.0, "elevation": -25.0}


class Recorder:
    """Context manager that wraps ``world.step`` and keeps a frame every ``every`` [s] of sim time.

    Where no off-screen OpenGL context can be made, it records nothing (``frames`` stays empty)
    and the episode runs as usual.
    """

    def __init__(self, world: World, every: float = 0.25, width: int = 256, height: int = 192) -> None:
        self.world = world
        self.every_steps = max(1, round(every / world.model.opt.timestep))
        self.frames: list[NDArray[np.uint8]] = []
        self._size = (height, width)
        self._renderer: Any = None
        self._original_step: Any = None
        self._count = 0

    def __enter__(self) -> Recorder:
        mujoco = require_mujoco()
        try:
            self._renderer = mujoco.Renderer(self.world.model, *self._size)
        except Exception:  # headless machine without EGL/OSMesa: no video
            self._renderer = None
            return self
        self._cam = mujoco.MjvCamera()
        self._cam.lookat[:] = DEFAULT_VIEW["lookat"]
        self._cam.distance = DEFAULT_VIEW["distance"]
        self._cam.azimuth = DEFAULT_VIEW["azimuth"]
        self._cam.elevation = DEFAULT_VIEW["elevation"]
        self._original_step = self.world.step
        self.world.step = self._step  # type: ignore[method-assign]
        self._grab()
        return self

    def _grab(self) -> None:
        self._renderer.update_scene(self.world.data, camera=self._cam)
        self.frames.append(self._renderer.render().copy())

    def _step(self, n: int = 1) -> None:
        for _ in range(n):
            self._original_step(1)
            self._count += 1
            if self._count % self.every_steps == 0:
                self._grab()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._original_step is not None:
            self.world.step = self._original_step  # type: ignore[method-assign]
        if self._renderer is not None:
            self._renderer.close()

    def save_gif(self, path: str | Path, fps: float = 10.0) -> Path | None:
        """Write the frames as an animated GIF atomically; None if nothing was recorded."""
        if not self.frames:
            return None
        from PIL import Image

        images = [Image.fromarray(f).convert("P", palette=Image.Palette.ADAPTIVE, colors=128) for f in self.frames]
        buf = io.BytesIO()
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return atomic_write_bytes(path, buf.getvalue())

    def save_mp4(self, path: str | Path, fps: float = 10.0) -> Path | None:
        """Write the frames as an H.264 MP4 atomically (needs the ``video`` extra); None if nothing was recorded."""
        if not self.frames:
            return None
        try:
            import av
        except ImportError:
            raise MissingExtraError("MP4 rendering", "video") from None
        buf = io.BytesIO()
        container = av.open(buf, mode="w", format="mp4")
        stream = container.add_stream("libx264" if "libx264" in av.codecs_available else "mpeg4", rate=round(fps))
        height, width = self.frames[0].shape[:2]
        stream.width, stream.height, stream.pix_fmt = width - width % 2, height - height % 2, "yuv420p"
        for frame in self.frames:
            image = av.VideoFrame.from_ndarray(frame[: stream.height, : stream.width], format="rgb24")
            for packet in stream.encode(image):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
        container.close()
        return atomic_write_bytes(path, buf.getvalue())

    def save(self, path: str | Path, fps: float = 10.0) -> Path | None:
        """Write the frames as a ``.gif`` or ``.mp4``, by the suffix of ``path``."""
        check_video_path(path)
        if Path(path).suffix.lower() == ".mp4":
            return self.save_mp4(path, fps)
        return self.save_gif(path, fps)


VIDEO_SUFFIXES = (".gif", ".mp4")


def check_video_path(path: str | Path) -> Path:
    """``path`` if it names a ``.gif`` or ``.mp4``; raises otherwise (before any work is done)."""
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise InvalidInputError("render", f"cannot write a video as {p.name!r}", "give a path ending in .gif or .mp4")
    return p

"""What every task world provides: a scene, its ground-truth CoMOK label set, and a success check."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from comok.action import ActionChain
from comok.errors import InvalidInputError
from comok.worlds.floating import add_floating_gripper
from comok.worlds.gripper import GripperHandles
from comok.worlds.world import World, WorldBuilder

Pose = NDArray[np.float64]


@dataclass(frozen=True)
class CheckResult:
    """Outcome of a success check: ``success``, a one-line ``reason`` and the measured figures."""

    success: bool
    reason: str
    figures: dict[str, float] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.success


@dataclass
class TaskScene:
    """One sampled scene of a task.

    Attributes:
        task: Task name (one of :data:`comok.tasks.TASK_NAMES`).
        seed: The scene seed; with ``split`` it reproduces the scene exactly.
        split: ``"train"`` or ``"heldout"`` (which object instances were drawn).
        world: The compiled world (with the floating gripper or the arm, ``world.robot``, if requested).
        gripper: The handles of the floating gripper or of the arm's gripper, or None.
        task_text: The global task sentence.
        stage_texts: One sub-task sentence per stage.
        manipulated: Instance name moved in each stage (``"gripper"`` for gripper stages).
        env: Instance name each stage acts on (``o_env``), or None.
        info: Task-specific ground-truth data (poses of keypoints at scene time, parameters).
    """

    task: str
    seed: int
    split: str
    world: World
    gripper: GripperHandles | None
    task_text: str
    stage_texts: tuple[str, ...]
    manipulated: tuple[str, ...]
    env: tuple[str | None, ...]
    info: dict[str, Any] = field(default_factory=dict)

    def require_gripper(self) -> GripperHandles:
        """The floating gripper (ground truth and the expert need it to teleport the hand)."""
        if self.world.robot is not None:
            raise InvalidInputError(
                "scene", "this scene holds the arm, not the floating gripper", "sample it with arm=False"
            )
        if self.gripper is None:
            raise InvalidInputError("scene", "this scene was built without the floating gripper", "pass gripper=True")
        return self.gripper


def add_hand(builder: WorldBuilder, gripper: bool, arm: bool) -> GripperHandles | None:
    """The hand of a scene: the arm with its gripper (``arm``; its gripper's handles are returned),
    else the floating gripper (``gripper``), else none."""
    if arm:
        return builder.add_robot()
    return add_floating_gripper(builder) if gripper else None


def check_twice(scene: TaskScene, state: Callable[[TaskScene], CheckResult], first_wait: float) -> CheckResult:
    """Step ``first_wait`` [s], check ``state``; if it holds, step 1 s more and check again. A task
    state that holds at both moments is stable (a swinging mug still hangs, a toppling one does not)."""
    w = scene.world
    result = CheckResult(False, "not checked")
    for wait in (first_wait, 1.0):
        w.step(int(wait / w.model.opt.timestep))
        result = state(scene)
        if not result:
            return result
    return result


def check_seed(seed: Any) -> int:
    """A scene seed must be a non-negative int."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InvalidInputError("seed", f"must be a non-negative integer, got {seed!r}")
    return int(seed)


def chains_summary(chains: list[ActionChain]) -> str:
    """e.g. ``"48 chains, gripper(K=2) -> mug(K=3)"``."""
    shapes = sorted({c.describe() for c in chains})
    return f"{len(chains)} chains, " + (shapes[0] if len(shapes) == 1 else f"{len(shapes)} structures")

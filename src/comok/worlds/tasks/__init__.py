"""The task worlds, one module per task of DESIGN §4, behind one interface.

Each task module defines::

    TASK: str                                    # one of comok.tasks.TASK_NAMES
    def sample(seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene
    def ground_truth(scene: TaskScene) -> list[ActionChain]     # the full valid set
    def check_success(scene: TaskScene, executor: FloatingExecutor) -> CheckResult
    def perturb(chain: ActionChain, rng: np.random.Generator) -> ActionChain  # a wrong chain

:func:`run_expert` executes a chain in a scene with the floating gripper and checks it; a scene
may put an ``"on_grip"`` callback in ``TaskScene.info`` (see :class:`FloatingExecutor`).
"""

from __future__ import annotations

import importlib
from types import ModuleType

from comok.action import ActionChain
from comok.tasks import TASK_NAMES, check_task_name
from comok.worlds.floating import FloatingExecutor
from comok.worlds.tasks.base import CheckResult, TaskScene

TASK_MODULES: dict[str, str] = {name: name for name in TASK_NAMES}


def task_module(task: str) -> ModuleType:
    """The module implementing ``task``; raises listing the task names."""
    check_task_name(task)
    return importlib.import_module(f"comok.worlds.tasks.{TASK_MODULES[task]}")


def sample_scene(task: str, seed: int, split: str = "heldout", gripper: bool = True, arm: bool = False) -> TaskScene:
    """Scene ``seed`` of ``task`` on ``split`` instances; with ``arm`` the arm (parked) instead of
    the floating gripper: the same objects at the same poses."""
    scene: TaskScene = task_module(task).sample(seed, split, gripper, arm)
    return scene


def ground_truth(scene: TaskScene) -> list[ActionChain]:
    """The full ground-truth label set of ``scene``."""
    chains: list[ActionChain] = task_module(scene.task).ground_truth(scene)
    return chains


def run_expert(scene: TaskScene, chain: ActionChain) -> CheckResult:
    """Execute ``chain`` with the floating gripper, then the task's success check."""
    executor = FloatingExecutor(scene.world, scene.require_gripper(), on_grip=scene.info.get("on_grip"))
    executor.execute(chain)
    result: CheckResult = task_module(scene.task).check_success(scene, executor)
    return result

"""Task planner: a global task sentence (+ what the robot holds) -> the list of stages.

A :class:`TaskLibrary` describes each known task: example sentences (with an ``{object}`` slot
where the task takes any object of a set) and stage templates (sub-task text, the o_manipulated
role and the optional o_env role). :class:`SentencePlanner` embeds the user's sentence with the
frozen sentence model (:mod:`comok.policy.text`, cached) and picks the task whose examples are
nearest in cosine similarity; a sentence near none of them is refused with an error that lists the
known tasks. The object slot is filled from the sentence's words (synonyms such as "cup" for
"mug"), else from the only candidate object the observation holds.

Stages already satisfied by the robot's state are skipped: with the object in hand the grasp
stage goes. Anything with a ``plan(sentence, objects, held)`` method returning
:class:`PlannedStage` s can replace the planner (a VLM-based one, for instance): see
:class:`Planner`.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import torch

from comok.action import GRIPPER
from comok.errors import ComokError, InvalidInputError
from comok.policy.text import TextCache

OBJECT_SLOT = "{object}"


class PlanningError(ComokError):
    """The sentence matches no known task, or the scene / robot state does not allow its stages."""


@dataclass(frozen=True)
class PlannedStage:
    """One stage to predict: sub-task text, o_manipulated (``"gripper"`` or an object name), o_env,
    the number of frames (K of its ``T_action_seq``) and whether it moves a deformable object.

    The task library's templates are the same record with roles in place of names (``"object"``
    for the task's bound object) and ``{object}`` in the text."""

    text: str
    manipulated: str
    env: str | None
    frames: int = 2
    deformable: bool = False


StageTemplate = PlannedStage
"""A stage of a :class:`TaskSpec`, with roles instead of object names."""


@dataclass(frozen=True)
class TaskSpec:
    """A known task: its name, example sentences, stage templates, and the objects ``{object}`` may be."""

    name: str
    examples: tuple[str, ...]
    stages: tuple[StageTemplate, ...]
    objects: tuple[str, ...] = ()


@dataclass(frozen=True)
class Plan:
    """The planner's answer: the matched task, the bound object, the stages, and the match score."""

    task: str
    stages: tuple[PlannedStage, ...]
    similarity: float
    object: str | None = None
    skipped: tuple[PlannedStage, ...] = ()
    task_text: str = ""  # the task's canonical sentence (its first example), object bound


class Planner(Protocol):
    def plan(self, sentence: str, objects: Sequence[str], held: str | None = None) -> Plan: ...


SYNONYMS: dict[str, tuple[str, ...]] = {
    "mug": ("mug", "cup", "mugs", "cups"),
    "bottle": ("bottle", "bottles", "flask"),
    "box": ("box", "boxes", "carton", "package", "block"),
    "tripod": ("tripod", "tripods"),
    "rope": ("cable", "rope", "wire", "cord"),
    "rack": ("rack", "hook", "peg", "stick"),
    "container": ("container", "bowl", "basin", "pot"),
    "clamp": ("clamp", "slot", "holder", "clip"),
}

_GRASPABLE = ("bottle", "box", "tripod", "mug")
DEFAULT_LIBRARY: tuple[TaskSpec, ...] = (
    TaskSpec(
        "grasp",
        ("pick up the {object}", "grasp the {object}", "grab the {object}", "lift the {object}"),
        (StageTemplate("grasp the {object}", GRIPPER, "object"),),
        _GRASPABLE,
    ),
    TaskSpec(
        "stable_placement",
        (
            "place the {object} stably on the table",
            "stand the {object} upright on the table",
            "put the {object} down on a free spot of the table",
            "set the {object} on the table",
        ),
        (
            StageTemplate("grasp the {object}", GRIPPER, "object"),
            StageTemplate("stand the {object} on a free spot of the table", "object", "table"),
        ),
        ("bottle", "box", "tripod"),
    ),
    TaskSpec(
        "mug_on_rack",
        ("hang the mug on the rack", "put the cup on the hook", "hang the cup on the peg", "place the mug on the rack"),
        (
            StageTemplate("grasp the mug", GRIPPER, "mug"),
            StageTemplate("hang the mug on the rack", "mug", "rack", frames=3),
        ),
    ),
    TaskSpec(
        "pour",
        ("pour water into the container", "pour the mug into the bowl", "empty the cup into the container"),
        (
            StageTemplate("grasp the mug", GRIPPER, "mug"),
            StageTemplate("pour the mug into the container", "mug", "container"),
            StageTemplate("place the mug on the table", "mug", "table"),
        ),
    ),
    TaskSpec(
        "cable_insertion",
        ("insert the cable into the clamp", "put the rope into the slot", "plug the wire into the clip"),
        (
            StageTemplate("grasp the cable", GRIPPER, "rope"),
            StageTemplate("insert the cable into the clamp slot", "rope", "clamp", deformable=True),
        ),
    ),
)


def mentioned_objects(sentence: str) -> list[str]:
    """Canonical object names whose synonyms appear as words in ``sentence``, in order."""
    words = re.findall(r"[a-z]+", sentence.lower())
    found = []
    for w in words:
        for canonical, names in SYNONYMS.items():
            if w in names and canonical not in found:
                found.append(canonical)
    return found


@dataclass
class SentencePlanner:
    """Nearest known task by sentence embedding (see the module docstring).

    Attributes:
        texts: The embedding cache (a trained policy's cache holds the library's sentences).
        library: Known tasks; threshold: least cosine similarity to accept a match.
    """

    texts: TextCache = field(default_factory=TextCache)
    library: tuple[TaskSpec, ...] = DEFAULT_LIBRARY
    threshold: float = 0.5

    def known(self) -> list[str]:
        return [
            f"{t.name} (e.g. {t.examples[0].replace(OBJECT_SLOT, (t.objects or ('object',))[0])!r})"
            for t in self.library
        ]

    def match(self, sentence: str) -> tuple[TaskSpec, float]:
        """The nearest task and its cosine similarity, or :class:`PlanningError` listing known tasks."""
        if not isinstance(sentence, str) or not sentence.strip():
            raise InvalidInputError(
                "task sentence", f"{sentence!r} is empty", "describe the task, e.g. 'hang the mug on the rack'"
            )
        examples, owners = [], []
        for spec in self.library:
            for example in spec.examples:
                for obj in spec.objects or (None,):
                    examples.append(example if obj is None else example.replace(OBJECT_SLOT, obj))
                    owners.append(spec)
        query = self.texts.embed([sentence.strip().lower()])[0]
        sims = self.texts.embed(examples) @ query
        best = int(torch.argmax(sims))
        similarity = float(sims[best])
        if similarity < self.threshold:
            raise PlanningError(
                f"no known task matches {sentence!r} (nearest: {owners[best].name}, similarity {similarity:.2f} "
                f"< {self.threshold}); known tasks: {'; '.join(self.known())}"
            )
        return owners[best], similarity

    def plan(self, sentence: str, objects: Sequence[str] = (), held: str | None = None) -> Plan:
        """Stages for ``sentence``; ``objects`` are the scene's object names (to bind ``{object}``),
        ``held`` the object in the gripper, if any."""
        spec, similarity = self.match(sentence)
        obj = self.bind_object(spec, sentence, objects, held)
        stages = [
            PlannedStage(
                t.text.replace(OBJECT_SLOT, obj or ""),
                t.manipulated if t.manipulated == GRIPPER else self.role(t.manipulated, obj),
                None if t.env is None else self.role(t.env, obj),
                t.frames,
                t.deformable,
            )
            for t in spec.stages
        ]
        skipped: list[PlannedStage] = []
        if held is not None:
            first = stages[0]
            if first.manipulated == GRIPPER and first.env == held:
                skipped.append(stages.pop(0))  # already grasped
            elif all(s.manipulated != held for s in stages):
                raise PlanningError(
                    f"the gripper holds {held!r}, but {spec.name} moves {stages[0].env!r}; put it down first"
                )
        canonical = spec.examples[0].replace(OBJECT_SLOT, obj or "")
        return Plan(spec.name, tuple(stages), similarity, obj, tuple(skipped), canonical)

    @staticmethod
    def role(role: str, obj: str | None) -> str:
        if role == "object":
            if obj is None:
                raise PlanningError("the task needs an object but none was bound")
            return obj
        return role

    def bind_object(self, spec: TaskSpec, sentence: str, objects: Sequence[str], held: str | None) -> str | None:
        if not spec.objects:
            return None
        said = [o for o in mentioned_objects(sentence) if o in spec.objects]
        if said:
            return said[0]
        if held in spec.objects:
            return held
        present = [o for o in spec.objects if o in objects]
        if len(present) == 1:
            return present[0]
        raise PlanningError(
            f"which object? {spec.name} takes one of {', '.join(spec.objects)}; the sentence names none and the "
            f"scene holds {present or 'none of them'}"
        )

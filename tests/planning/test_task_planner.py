"""Task planner: paraphrases, refusal, object binding, stage skipping (real sentence model)."""

from __future__ import annotations

import pytest

from comok.action import GRIPPER
from comok.errors import InvalidInputError
from comok.planning.task_planner import DEFAULT_LIBRARY, PlanningError, SentencePlanner, mentioned_objects
from comok.tasks import TASK_NAMES


@pytest.fixture(scope="module")
def planner() -> SentencePlanner:
    return SentencePlanner()


@pytest.mark.parametrize(
    ("sentence", "task"),
    [
        ("hang my coffee cup on that stick", "mug_on_rack"),
        ("pour the tea into the bowl", "pour"),
        ("push the wire into the slot", "cable_insertion"),
        ("stand the bottle upright", "stable_placement"),
        ("grab the box", "grasp"),
    ],
)
def test_paraphrases_match_their_task(planner: SentencePlanner, sentence: str, task: str) -> None:
    plan = planner.plan(sentence, objects=("bottle", "box", "table"))
    assert plan.task == task and plan.similarity >= planner.threshold


def test_unrelated_sentences_are_refused_with_the_known_tasks(planner: SentencePlanner) -> None:
    for sentence in ("make me a sandwich", "what is the weather"):
        with pytest.raises(PlanningError, match="no known task") as info:
            planner.plan(sentence)
        assert all(t in str(info.value) for t in TASK_NAMES)
    with pytest.raises(InvalidInputError, match="empty"):
        planner.plan("  ")


def test_stages_follow_the_library_and_bind_the_object(planner: SentencePlanner) -> None:
    plan = planner.plan("stand the bottle upright", objects=("bottle", "table"))
    assert plan.object == "bottle"
    assert [(s.manipulated, s.env) for s in plan.stages] == [(GRIPPER, "bottle"), ("bottle", "table")]
    assert plan.stages[1].text == "stand the bottle on a free spot of the table"
    pour = planner.plan("pour water into the container")
    assert [s.manipulated for s in pour.stages] == [GRIPPER, "mug", "mug"] and pour.stages[1].env == "container"
    # no object word: the only candidate in the scene
    assert planner.plan("lift it up", objects=("tripod", "table")).object == "tripod"
    with pytest.raises(PlanningError, match="which object"):
        planner.plan("lift it up", objects=("tripod", "box"))
    assert mentioned_objects("Put the CUP on the hook") == ["mug", "rack"]
    assert {spec.name for spec in DEFAULT_LIBRARY} == set(TASK_NAMES)


def test_a_held_object_skips_its_grasp(planner: SentencePlanner) -> None:
    plan = planner.plan("hang the mug on the rack", held="mug")
    assert [s.text for s in plan.stages] == ["hang the mug on the rack"]
    assert [s.text for s in plan.skipped] == ["grasp the mug"]
    assert len(planner.plan("hang the mug on the rack").stages) == 2
    with pytest.raises(PlanningError, match="holds 'bottle'"):
        planner.plan("hang the mug on the rack", held="bottle")

"""The comok exception hierarchy.

Every error a user can cause derives from :class:`ComokError`, so callers can catch one type.
Messages name the offending field and say how to fix it; where a value must come from a fixed
set, the message lists the valid choices.

    ComokError
    ├── InvalidInputError (also a ValueError)   bad argument, shape, value or transform
    ├── UnknownNameError (also a KeyError)      a name that is not one of the valid choices
    ├── ChainFileError                          a chain file that cannot be read or is invalid
    ├── MissingExtraError (also an ImportError) an optional dependency group is not installed
    └── MotionError                             the arm cannot carry out a target (``kind`` says why)
        ├── UnreachableError                    no joint configuration reaches the pose
        ├── InCollisionError                    every configuration that reaches it collides
        └── NoPathError                         no collision-free path within the time budget
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass


class ComokError(Exception):
    """Base class of every error raised on purpose by comok."""


@dataclass(frozen=True)
class Problem:
    """One thing wrong in a document: where (a JSON path) and what."""

    where: str
    message: str

    def __str__(self) -> str:
        return f"{self.where}: {self.message}"


class InvalidInputError(ComokError, ValueError):
    """A value failed validation.

    Attributes:
        field: Dotted path of the offending value, e.g. ``"stages[1].T_action_seq[0]"``.
        problem: What is wrong with it.
        fix: How to make it right.
    """

    def __init__(self, field: str, problem: str, fix: str = "") -> None:
        self.field = field
        self.problem = problem
        self.fix = fix
        message = f"{field}: {problem}"
        if fix:
            message += f"; {fix}"
        super().__init__(message)

    @classmethod
    def from_problems(cls, problems: Sequence[Problem], fix: str = "") -> InvalidInputError:
        """One error that lists every problem; ``field`` is the first problem's location."""
        first, rest = problems[0], problems[1:]
        text = "; ".join([first.message, *(str(p) for p in rest)])
        return cls(first.where, text, fix)


class UnknownNameError(ComokError, KeyError):
    """A name (task, object family, robot, ...) that is not among the known choices."""

    def __init__(self, kind: str, name: str, choices: Iterable[str]) -> None:
        self.kind = kind
        self.name = name
        self.choices = tuple(choices)
        super().__init__(f"unknown {kind} {name!r}; valid choices: {', '.join(self.choices)}")

    def __str__(self) -> str:  # KeyError would otherwise quote the whole message
        return str(self.args[0])


class ChainFileError(ComokError):
    """A chain file could not be loaded. ``problems`` lists every issue found, not just the first."""

    def __init__(self, path: str, problems: Sequence[Problem]) -> None:
        self.path = path
        self.problems = tuple(problems)
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{path}: {len(self.problems)} problem(s)\n{lines}")


class MissingExtraError(ComokError, ImportError):
    """A feature needs an optional dependency group that is not installed."""

    def __init__(self, feature: str, extra: str) -> None:
        super().__init__(
            f"{feature} needs the optional dependencies of comok[{extra}]; "
            f"install them with: pip install 'comok[{extra}]'"
        )


class MotionError(ComokError):
    """The arm cannot carry out a motion. ``kind`` is one of :data:`MOTION_FAILURES` (the failure
    taxonomy of the execution benchmark); ``what`` names the target (e.g. ``"stage 2 frame 1"``)."""

    kind = "motion"

    def __init__(self, what: str, detail: str) -> None:
        self.what, self.detail = what, detail
        super().__init__(f"{what}: {self.kind.replace('_', ' ')} ({detail})")


class UnreachableError(MotionError):
    """No configuration within the joint limits puts the TCP at the target pose."""

    kind = "unreachable"


class InCollisionError(MotionError):
    """The configurations that reach the target collide with the scene (or the held object does)."""

    kind = "in_collision"


class NoPathError(MotionError):
    """Start and goal are valid but no collision-free path was found within the time budget."""

    kind = "no_path"


MOTION_FAILURES = (UnreachableError.kind, InCollisionError.kind, NoPathError.kind)
"""The kinds of :class:`MotionError`, in the order reports list them."""

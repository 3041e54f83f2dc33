"""Entry point of the ``comok`` command. Errors of comok's own types are printed, never traced."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from comok import __version__
from comok.cli import data, demo, grounding, predict, ranker, run, scene, train, validate
from comok.errors import ComokError

SUBCOMMANDS = (scene, data, train, ranker, grounding, predict, run, validate, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="comok",
        description="Robot manipulation as a Chain of Moving Oriented Keypoints (CoMOK).",
    )
    parser.add_argument("--version", action="version", version=f"comok {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in SUBCOMMANDS:
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except ComokError as err:
        print(f"comok {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"comok {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

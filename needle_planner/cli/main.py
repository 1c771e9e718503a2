"""Entry point of the ``needle-planner`` command.

Each sub-command lives in its own module of this package and exposes two functions:

``add_parser(subparsers) -> argparse.ArgumentParser``
    registers the sub-command and its arguments;
``run(args: argparse.Namespace) -> int``
    executes it and returns the process exit code.

Caller mistakes (bad scene files, bad arguments) are reported on stderr as ONE line with exit
code 2 (argparse's own usage errors included); nothing here prints a traceback for a documented
error.
"""

from __future__ import annotations

import argparse
import logging
import sys
from types import ModuleType
from typing import Sequence

from needle_planner.cli import (
    convergence_cmd,
    mesh_cmd,
    plan_cmd,
    robustness_cmd,
    simulate_cmd,
    tradeoff_cmd,
)
from needle_planner.core.errors import NeedlePlannerError

#: sub-command name -> module implementing it
COMMANDS: dict[str, ModuleType] = {
    "mesh": mesh_cmd,
    "simulate": simulate_cmd,
    "plan": plan_cmd,
    "tradeoff": tradeoff_cmd,
    "convergence": convergence_cmd,
    "robustness": robustness_cmd,
}


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line (``prog: error: message``)."""

    def error(self, message: str) -> None:  # noqa: D102 - argparse's documented hook
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (newlines included) collapsed to one space."""
    return " ".join(str(text).split())


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every available sub-command registered."""
    parser = OneLineParser(
        prog="needle-planner",
        description="Simulate and plan steerable bevel-tip needle insertion in 2D soft tissue.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=OneLineParser)
    for module in COMMANDS.values():
        command_parser = module.add_parser(sub)
        command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 success, 1 failure, 2 bad input)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # usage error (already printed) or --help
        return int(exc.code or 0)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args._run(args))
    except (NeedlePlannerError, OSError) as exc:
        print(f"needle-planner {args.command}: error: {one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""Entry point of the ``needle-planner`` command.

Each sub-command lives in its own module of this package and exposes two functions:

``add_parser(subparsers) -> argparse.ArgumentParser``
    registers the sub-command and its arguments;
``run(args: argparse.Namespace) -> int``
    executes it and returns the process exit code.

Caller mistakes (bad scene files, bad arguments) are reported on stderr with exit code 2;
nothing here prints a traceback for a documented error.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Sequence

from needle_planner.core.errors import NeedlePlannerError

#: sub-command name -> module (relative to this package) implementing it
COMMANDS: dict[str, str] = {
    "mesh": "mesh_cmd",
    "simulate": "simulate_cmd",
    "plan": "plan_cmd",
    "tradeoff": "tradeoff_cmd",
}


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every available sub-command registered."""
    parser = argparse.ArgumentParser(
        prog="needle-planner",
        description="Simulate and plan steerable bevel-tip needle insertion in 2D soft tissue.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in COMMANDS.values():
        try:
            module = importlib.import_module(f"{__package__}.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__package__}.{module_name}":
                raise
            continue
        command_parser = module.add_parser(sub)
        command_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code (0 success, 1 failure, 2 bad input)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args._run(args))
    except NeedlePlannerError as exc:
        print(f"needle-planner {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"needle-planner {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

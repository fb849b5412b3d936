"""The ``study`` command. Each concept module registers its own subcommands.

A module in ``COMMAND_MODULES`` defines ``register_cli(subparsers)`` which adds its
subparser(s) and sets ``func`` on them; ``func(args) -> int`` runs the command.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMAND_MODULES = (
    "study.robots",
    "study.motion",
    "study.align",
    "study.peft",
    "study.train",
    "study.sweep",
    "study.evaluate",
    "study.plots",
    "study.bench",
)


def build_parser(modules=COMMAND_MODULES) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="study", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in modules:
        mod = importlib.import_module(name)
        mod.register_cli(sub)
    return parser


def main(argv: list[str] | None = None, modules=COMMAND_MODULES) -> int:
    """Run a ``study`` command; ``modules`` limits the parser to some modules' commands (faster start)."""
    parser = build_parser(modules)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())

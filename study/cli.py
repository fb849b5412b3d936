"""The ``study`` command. Each concept module registers its own subcommands.

A module in ``COMMAND_MODULES`` defines ``register_cli(subparsers)`` which adds its
subparser(s) and sets ``func`` on them; ``func(args) -> int`` runs the command.

Expected errors (``EXPECTED_ERRORS``: a bad robot config, a missing asset, an unreadable motion
or checkpoint, an invalid sweep, no offscreen OpenGL for a render, a missing file, and the
``ValueError`` a config or argument check raises) end a command with one line
``error: <message>`` on stderr and exit code 2; ``study --debug COMMAND ...`` prints their
traceback instead, with the same exit code. Commands raise them rather than print them, so
that both hold everywhere. Other exceptions keep their traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

COMMAND_MODULES = (
    "study.robots.cli",
    "study.motions.cli",
    "study.align",
    "study.policy.peft",
    "study.rl.cli",
    "study.rl.policy_file",
    "study.sweep",
    "study.evaluation.cli",
    "study.report.plots",
    "study.bench",
    "study.export.onnx",
)


# (module, class) of the project's expected errors; all but AssetError (a FileNotFoundError) and
# RenderError (a RuntimeError) are ValueErrors, and ValueError itself is what the config
# dataclasses and the commands' argument checks raise on a bad value.
EXPECTED_ERRORS = (
    ("study.robots.config", "ConfigError"),
    ("study.paths", "AssetError"),
    ("study.motions.errors", "MotionFormatError"),
    ("study.motions.preview", "RenderError"),
    ("study.rl.checkpoint", "CheckpointError"),
    ("study.sweep", "SweepError"),
)
EXIT_ERROR = 2


def expected_errors() -> tuple[type[BaseException], ...]:
    """The exception classes reported as one line (those of modules imported so far: an error
    can only come from a module that is loaded, and nothing is imported just to catch it), plus
    ``ValueError`` and ``FileNotFoundError`` (a file named on the command line that is not there)."""
    out = [getattr(sys.modules[m], n) for m, n in EXPECTED_ERRORS if m in sys.modules]
    return tuple(c for c in out if isinstance(c, type)) + (ValueError, FileNotFoundError)


def one_line(e: BaseException) -> str:
    """An error's message on one line (a multi-line message's lines joined with '; ')."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return "; ".join(lines) or type(e).__name__


def build_parser(modules=COMMAND_MODULES) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="study", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of an expected error (bad config, file, sweep) instead of one line")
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
    try:
        return int(args.func(args) or 0)
    except expected_errors() as e:  # evaluated when something is raised, after the command's imports
        if args.debug:
            traceback.print_exc()
        else:
            print(f"error: {one_line(e)}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())

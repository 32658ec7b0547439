"""The ``bevgs`` command line: one sub-command per thing a user does."""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__

#: Sub-command modules under ``bevgs.commands``, in the order ``--help`` lists them.
COMMANDS = ("demo", "reconstruct", "export", "synth", "inspect", "preprocess", "train", "eval", "compare", "refine",
            "ablate")


class CLIError(Exception):
    """An error the user can fix; printed without a traceback."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bevgs", description="Road surface reconstruction from one camera image (BEV-GS)."
    )
    parser.add_argument("--version", action="version", version=f"bevgs {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMANDS:
        importlib.import_module(f"bevgs.commands.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CLIError, FileNotFoundError, ValueError) as e:
        print(f"bevgs {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

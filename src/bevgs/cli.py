"""The ``bevgs`` command line: one sub-command per thing a user does.

Errors are messages, never tracebacks (unless ``--debug``): bad input (a file, a
value, an option, an output folder that cannot be written) exits with status 2,
anything else (a bug) with status 1.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import traceback

from . import __version__

#: Sub-command modules under ``bevgs.commands``, in the order ``--help`` lists them.
COMMANDS = ("demo", "reconstruct", "map", "view", "export", "synth", "inspect", "preprocess", "train", "eval",
            "calibrate", "average", "compare", "refine", "ablate")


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
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    _add_debug(sub)
    return parser


def _add_debug(sub) -> None:
    """``--debug`` after any (sub-)sub-command too: ``bevgs eval ... --debug``."""
    for p in sub.choices.values():
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                       help="show the traceback of an error")
        for action in p._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_debug(action)


#: OSError numbers that mean the user's input or environment, not a bug (exit status 2).
USER_ERRNOS = {errno.ENOENT, errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.ENOTDIR,
               errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG}


def error_status(e: BaseException) -> int:
    """2 for bad input, 1 for an internal error."""
    if isinstance(e, (CLIError, ValueError, FileNotFoundError)):
        return 2
    if isinstance(e, OSError) and e.errno in USER_ERRNOS:
        return 2
    return 1


def error_message(e: BaseException) -> str:
    if isinstance(e, MemoryError):
        return "out of memory"
    if isinstance(e, OSError) and e.strerror and e.filename:
        return f"{e.filename}: {e.strerror.lower()}"
    text = str(e) or type(e).__name__
    if len(text) > 2000:  # a message is never a data dump
        text = text[:2000] + " ..."
    return text if error_status(e) == 2 else f"internal error ({type(e).__name__}: {text})"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print(f"bevgs {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # every error is a message; the traceback only with --debug
        status = error_status(e)
        if debug:
            traceback.print_exc()
        print(f"bevgs {args.command}: error: {error_message(e)}", file=sys.stderr)
        if status == 1 and not debug:
            print(f"bevgs {args.command}: this is a bug in bevgs; run again with --debug for the traceback",
                  file=sys.stderr)
        return status


if __name__ == "__main__":
    sys.exit(main())

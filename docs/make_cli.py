"""Write the option lists of docs/cli.md from the ``bevgs`` parser itself (``bevgs COMMAND --help``).

    python docs/make_cli.py           # rewrite the generated blocks of docs/cli.md
    python docs/make_cli.py --check   # exit 1 if one is out of date

docs/cli.md holds one block per command,

    <!-- help:train geometry -->
    ```text
    (the output of bevgs train geometry --help)
    ```
    <!-- /help -->

and this script rewrites the text between the markers; the prose around them is kept. A
block written ``<!-- help:ablate grid = ablate full -->`` stands for a command whose options
are those of another block: it gets the command's usage line alone. Help is formatted 100
columns wide. ``tests/test_docs.py`` checks that every command has a block and that every
option of a command is in its block.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "cli.md"
WIDTH = "100"
BLOCK = re.compile(r"<!-- help:(?P<name>[a-z -]+?)(?: = (?P<same>[a-z -]+?))? -->\n(?P<body>.*?)<!-- /help -->",
                   re.S)


def commands() -> dict[str, argparse.ArgumentParser]:
    """``{"bevgs": the top level, "demo": ..., "train geometry": ..., ...}``: every (sub-)command's parser."""
    from bevgs.cli import build_parser

    out = {}

    def walk(parser: argparse.ArgumentParser, name: str) -> None:
        out[name] = parser
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                for sub, p in action.choices.items():
                    walk(p, sub if name == "bevgs" else f"{name} {sub}")

    walk(build_parser(), "bevgs")
    return out


def options(parser: argparse.ArgumentParser) -> set[str]:
    """The option strings of a command (``--out``, ``-h``, ...), without its sub-commands'."""
    return {s for a in parser._actions for s in a.option_strings}


def help_text(parser: argparse.ArgumentParser) -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        return parser.format_help()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def usage_text(parser: argparse.ArgumentParser) -> str:
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = WIDTH
    try:
        return parser.format_usage()
    finally:
        if old is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = old


def render(page: str, parsers: dict[str, argparse.ArgumentParser] | None = None) -> str:
    """``page`` with every help block rewritten from the parser."""
    parsers = commands() if parsers is None else parsers

    def block(m: re.Match) -> str:
        name, same = m["name"], m["same"]
        if name not in parsers:
            raise ValueError(f"docs/cli.md has a block for 'bevgs {name}', which is no command")
        text = usage_text(parsers[name]) if same else help_text(parsers[name])
        head = f"<!-- help:{name}" + (f" = {same}" if same else "") + " -->"
        return f"{head}\n```text\n{text.rstrip()}\n```\n<!-- /help -->"

    return BLOCK.sub(block, page)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that docs/cli.md is up to date")
    args = ap.parse_args(argv)
    old = PAGE.read_text()
    new = render(old)
    if args.check:
        if new != old:
            print("docs/cli.md is out of date: run python docs/make_cli.py", file=sys.stderr)
            return 1
        return 0
    if new != old:
        PAGE.write_text(new)
        print(f"wrote {PAGE.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

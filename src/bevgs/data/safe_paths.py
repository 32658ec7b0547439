"""The one check for every path bevgs builds from data.

Index records (``time``, ``path``), sequence names, output manifests and file headers come
from outside; a value used as part of a path could otherwise lead a read or a write out of
the folder it belongs in (``20231215101500.000/../../victim``, ``dense/../../x``, an
absolute path, a symbolic link that points elsewhere). Each such value goes through:

- ``safe_name(value, what, source)``: one path component, refused when it is empty, holds
  ``/``, ``\\``, NUL or another control character, is ``.`` or ``..`` or starts with ``.``,
  is absolute, too long, or cannot be encoded as a file name;
- ``inside(root, path, what)``: ``path`` with every symbolic link resolved must lie in
  ``root`` (also resolved); returns ``path``;
- ``rsrd_time`` (``YYYYMMDDhhmmss.f`` to ``.fff``, a real date and time) and
  ``rsrd_sequence`` (``dense/<safe name>``), the two path-bearing fields of an RSRD record.

A refusal is an ``UnsafePathError`` (an ``InputError``) unless the caller names another
``InputError`` subclass as ``error``; the message names the source, the field and the value.
"""

from __future__ import annotations

import os
import re
from datetime import datetime
from pathlib import Path

from ..validate import InputError, describe

#: An RSRD frame time: 14 digits (YYYYMMDDhhmmss), a point, 1 to 3 digits.
TIME_PATTERN = re.compile(r"[0-9]{14}\.[0-9]{1,3}")  # ASCII digits only: \d would match any script's digits
#: The prefix of an RSRD record's ``path``.
SEQUENCE_PREFIX = "dense"
#: Longest path component (bytes, as most file systems allow).
MAX_NAME_BYTES = 255


class UnsafePathError(InputError):
    """A value from a file would make bevgs read or write outside the folder it belongs in."""


def _where(source) -> str:
    return f"{source}: " if source else ""


def safe_name(value, what: str, source="", error=InputError) -> str:
    """``value`` when it is one plain path component (see the module docstring), else
    ``error`` (``UnsafePathError`` for the default) naming ``source`` and ``what``."""
    error = UnsafePathError if error is InputError else error
    problem = None
    if not isinstance(value, str):
        problem = "is not a string"
    elif value == "":
        problem = "is empty"
    elif "\x00" in value:
        problem = "holds a NUL character"
    elif any(ord(c) < 32 or ord(c) == 127 for c in value):
        problem = "holds a control character"
    elif "/" in value or "\\" in value:
        problem = "holds a path separator ('/' or '\\')"
    elif value in (".", ".."):
        problem = "is a reference to a folder ('.' or '..')"
    elif value.startswith("."):
        problem = "starts with '.'"
    elif os.path.isabs(value):
        problem = "is an absolute path"
    else:
        try:
            encoded = os.fsencode(value)
        except UnicodeError:
            problem = "cannot be encoded as a file name"
        else:
            if len(encoded) > MAX_NAME_BYTES:
                problem = f"is longer than {MAX_NAME_BYTES} bytes"
    if problem:
        raise error(f"{_where(source)}{what} {describe(value)} {problem}: expected a plain file or folder name "
                    "(no '/', '\\', '..', leading '.', NUL or control characters)")
    return value


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(path))


def inside(root, path, what: str = "path", source="", error=InputError) -> Path:
    """``path`` (returned as given) when it lies in ``root`` once every symbolic link and
    ``..`` of both is resolved; else ``error`` naming where it leads."""
    error = UnsafePathError if error is InputError else error
    path = Path(path)
    try:
        real_root, real = _resolved(Path(root)), _resolved(path)
    except (OSError, ValueError) as e:
        raise error(f"{_where(source)}{what} {path}: cannot be resolved ({e})") from None
    if real != real_root and real_root not in real.parents:
        raise error(f"{_where(source)}{what} {path} leads to {real} (symbolic links and '..' resolved), outside "
                    f"{root}: bevgs reads and writes only inside {root}")
    return path


def rsrd_time(value, source="", error=InputError) -> str:
    """An RSRD frame time (``YYYYMMDDhhmmss.fff``, 1 to 3 decimals, a real date), the name of
    the frame's image, point cloud and GT file."""
    error = UnsafePathError if error is InputError else error
    if not isinstance(value, str) or not TIME_PATTERN.fullmatch(value):
        problem = "does not start with a YYYYMMDD date" if not (isinstance(value, str) and value[:8].isascii()
                                                               and value[:8].isdigit() and len(value) >= 8) \
            else "is not an RSRD frame time"
        raise error(f"{_where(source)}time {describe(value)} {problem}: expected YYYYMMDDhhmmss.fff (14 digits, a "
                    "point and 1 to 3 digits, e.g. '20230408023213.400'), the name of the frame's files")
    try:
        datetime.strptime(value[:14], "%Y%m%d%H%M%S")
    except ValueError:
        raise error(f"{_where(source)}time {describe(value)} is not a real date and time (YYYYMMDDhhmmss)") from None
    return value


def rsrd_sequence(value, source="", error=InputError) -> str:
    """The sequence of an RSRD record's ``path`` (``dense/<sequence>``), a safe folder name."""
    error = UnsafePathError if error is InputError else error
    if not isinstance(value, str) or value.count("/") != 1 or value.split("/", 1)[0] != SEQUENCE_PREFIX:
        raise error(f"{_where(source)}path {describe(value)} is not of the form '{SEQUENCE_PREFIX}/<sequence>'")
    return safe_name(value.split("/", 1)[1], "sequence of path", source, error)

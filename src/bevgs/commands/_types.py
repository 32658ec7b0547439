"""The argparse ``type``s of the sub-commands' numeric options: each parses one value and
refuses, as an argument error before any work, one outside its range (``arg_int``,
``arg_float``; ``arg_limit`` for a physical range of ``validate.LIMITS``, ``arg_field`` for
a config field's ``config.FIELD_LIMITS``)."""

from __future__ import annotations

import math

from ..config import FIELD_LIMITS, field_type
from ..validate import LIMITS, Range


def arg_int(lo: int, hi: int | None = None):
    """An argparse ``type``: a whole number in [lo, hi]."""
    def parse(text: str) -> int:
        import argparse

        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{v} is outside [{lo}, {hi if hi is not None else 'inf'}]")
        return v
    parse.__name__ = "int"
    return parse


def arg_float(lo: float, hi: float, open_lo: bool = False):
    """An argparse ``type``: a finite number in [lo, hi] ((lo, hi] with ``open_lo``)."""
    rng = Range(lo, hi, open_lo=open_lo)

    def parse(text: str) -> float:
        import argparse

        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(v) or not rng.contains(v):
            raise argparse.ArgumentTypeError(f"{text} is not {rng.text()}")
        return v
    parse.__name__ = "float"
    return parse


def arg_limit(name: str):
    """An argparse ``type``: a finite number within ``LIMITS[name]``."""
    rng = LIMITS[name]
    return arg_float(rng.lo, rng.hi, rng.open_lo)


def arg_field(section: str, name: str):
    """An argparse ``type`` for the option that overrides ``section.name``: its ``FIELD_LIMITS``
    range, so that a bad value is an argument error before any work."""
    rng = FIELD_LIMITS[(section, name)]
    if field_type(section, name) == "int":
        return arg_int(int(rng.lo), int(rng.hi))
    return arg_float(rng.lo, rng.hi, rng.open_lo)

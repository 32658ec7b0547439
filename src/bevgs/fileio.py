"""Atomic output and safe input (named ``fileio`` so it never shadows the standard ``io``).

Every file bevgs writes goes through ``atomic_write*``: it is written to a temporary
file in the same directory and renamed into place, so a crash never leaves a
half-written output. Tables are written by ``atomic_write_csv``, the one CSV writer.
Pickles come from outside (RSRD) and are read with ``safe_pickle_load``, which only
builds plain containers, numbers, strings and NumPy arrays.
"""

from __future__ import annotations

import csv
import io
import math
import os
import pickle
import tempfile
from contextlib import contextmanager
from pathlib import Path

import numpy as np


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb"):
    """Open a temporary file beside ``path``; rename it onto ``path`` on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_save_npy(path: str | Path, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_image(path: str | Path, image: np.ndarray, quality: int = 95) -> None:
    """Save an [H, W, 3] uint8 (or float in [0, 1]) image as PNG/JPEG by extension."""
    from PIL import Image

    if image.dtype != np.uint8:
        image = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    path = Path(path)
    fmt = {".jpg": "JPEG", ".jpeg": "JPEG", ".png": "PNG"}[path.suffix.lower()]
    buf = io.BytesIO()
    kwargs = {"quality": quality, "subsampling": 0} if fmt == "JPEG" else {}
    Image.fromarray(image).save(buf, format=fmt, **kwargs)
    atomic_write_bytes(path, buf.getvalue())


def atomic_save_pickle(path: str | Path, obj) -> None:
    atomic_write_bytes(path, pickle.dumps(obj, protocol=4))


def atomic_save_figure(path: str | Path, fig) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", dpi=fig.dpi, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def csv_text(header: list[str], rows, float_format: str = ".6f", formats: dict | None = None) -> str:
    """A CSV table: ``rows`` are sequences in ``header``'s order. Floats are written with
    ``formats[column]`` (a format spec) or ``float_format``; None and non-finite floats
    are written as empty cells (a missing value, not a number)."""
    formats = formats or {}
    specs = [formats.get(name, float_format) for name in header]

    def cell(v, spec):
        if v is None or (isinstance(v, float) and not math.isfinite(v)):
            return ""
        return format(v, spec) if isinstance(v, float) else v

    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    for r in rows:
        w.writerow([cell(v, spec) for v, spec in zip(r, specs)])
    return buf.getvalue()


def atomic_write_csv(path: str | Path, header: list[str], rows, float_format: str = ".6f",
                     formats: dict | None = None) -> None:
    """Write ``csv_text(header, rows, ...)`` atomically to ``path``."""
    atomic_write_text(path, csv_text(header, rows, float_format, formats))


# ------------------------------------------------------------ restricted pickle

#: (module, name) pairs a pickle may ask for: what NumPy needs to rebuild arrays
#: and scalars, and nothing that can run code.
_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
    ("builtins", "bytearray"),
    ("builtins", "complex"),
    ("builtins", "set"),
    ("builtins", "frozenset"),
    ("builtins", "slice"),
    ("collections", "OrderedDict"),
    ("_codecs", "encode"),
}


class UnsafePickleError(ValueError):
    """A pickle asked to build something other than plain data."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source

    def find_class(self, module, name):
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(
            f"{self._source}: refusing to load '{module}.{name}'; RSRD pickles may only hold "
            "plain containers, numbers, strings and numpy arrays"
        )


def safe_pickle_load(path: str | Path):
    """Load a pickle that may only hold containers, numbers, strings and NumPy arrays."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    try:
        return _RestrictedUnpickler(io.BytesIO(data), str(path)).load()
    except UnsafePickleError:
        raise
    except Exception as e:  # truncated or not a pickle at all
        raise ValueError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None

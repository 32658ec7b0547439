"""Atomic output and safe input (named ``fileio`` so it never shadows the standard ``io``).

Every file bevgs writes goes through ``atomic_write*``: it is written to a temporary
file in the same directory and renamed into place, so a crash never leaves a
half-written output; the file gets the permissions the umask gives (as ``open``
would), and a failed write raises ``OutputError`` saying why (disk full, permission,
a path that is not a folder) with the temporary file removed. Tables are written by
``atomic_write_csv``, the one CSV writer. Pickles come from outside (RSRD) and are
read with ``safe_pickle_load``, which only builds plain containers, numbers, strings
and NumPy arrays, within fixed bounds on size and nesting (``PICKLE_LIMITS``).
"""

from __future__ import annotations

import csv
import errno
import io
import json
import math
import os
import pickle
import pickletools
import tempfile
import warnings
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from .validate import InputError, describe


class OutputError(ValueError):
    """A file could not be written; the message names it and says why."""


#: errno -> what it means for the user who chose the output path.
_WRITE_REASONS = {
    errno.ENOSPC: "the disk is full", errno.EDQUOT: "the disk quota is exceeded",
    errno.EACCES: "permission denied", errno.EPERM: "permission denied", errno.EROFS: "read-only file system",
    errno.ENOTDIR: "a part of the path is not a folder",
    errno.EEXIST: "a part of the path exists and is not a folder", errno.EISDIR: "it is a folder",
    errno.ENAMETOOLONG: "the name is too long",
}


def write_error(path, e: OSError) -> OutputError:
    """The OutputError for an OSError ``e`` raised while writing ``path``."""
    reason = _WRITE_REASONS.get(e.errno, e.strerror or type(e).__name__)
    return OutputError(f"{path}: cannot write: {reason}")


def current_umask() -> int:
    """The process umask, read without changing it where the system allows."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb"):
    """Open a temporary file beside ``path``; rename it onto ``path`` on success.

    The file gets mode 0666 less the umask, as a plain ``open`` gives it. Any OSError
    becomes an ``OutputError`` naming ``path`` and the reason; the temporary file is
    removed on every failure."""
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a directory", str(path))
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as e:
        _remove(tmp)
        raise write_error(path, e) from None
    except BaseException:
        _remove(tmp)
        raise


def _remove(tmp) -> None:
    if tmp is not None and os.path.exists(tmp):
        try:
            os.unlink(tmp)
        except OSError:
            pass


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


def finite_json(obj):
    """``obj`` with every float that is not finite (NaN, inf) replaced by None (JSON's
    ``null``: a value that is missing) and NumPy scalars and arrays made plain, for
    ``json_text``."""
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def json_text(obj, indent: int | None = 2) -> str:
    """Strict JSON (``allow_nan=False``: no ``NaN`` or ``Infinity``, which strict parsers
    refuse), missing values as ``null`` (``finite_json``), with a final newline."""
    return json.dumps(finite_json(obj), indent=indent, allow_nan=False) + "\n"


def atomic_write_json(path: str | Path, obj, indent: int | None = 2) -> None:
    """Write ``json_text(obj)`` atomically to ``path``."""
    atomic_write_text(path, json_text(obj, indent))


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

#: Bounds on what one pickle may make bevgs build. RSRD's pickles are tiny (an index
#: chunk of frame records, a [164, 64] map, a 3x3 calibration), so these leave a
#: wide margin while keeping a hostile file far below a machine's memory.
PICKLE_LIMITS = {
    "file_bytes": 64 << 20,  # the pickle file itself
    "built_bytes": 256 << 20,  # all arrays, bytes and strings its callables build, together
    "array_elements": 1 << 24,  # elements of any one array (a [164, 64] map has 10496)
    "depth": 32,  # nesting of containers (an index is list -> dict -> value: 3)
    "items": 10_000_000,  # container items, counting a shared container each time it is used
}

#: (module, name) pairs a pickle may ask for: what NumPy needs to rebuild arrays
#: and scalars, and nothing that can run code. Each is handed out wrapped
#: (``_RestrictedUnpickler``), checking sizes before anything is allocated.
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


class UnsafePickleError(InputError):
    """A pickle asked to build something other than plain data, or more of it than allowed."""


class _NDArrayToken:
    """Stands for ``numpy.ndarray`` inside a pickle: it may be handed to ``_reconstruct``
    (which is how NumPy pickles arrays) but never called to allocate an array."""


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, source: str):
        super().__init__(file)
        self._source = source
        self._built = 0  # bytes built by the wrapped callables so far
        self._wrapped = {
            "ndarray": _NDArrayToken, "dtype": self._dtype, "_reconstruct": self._reconstruct,
            "scalar": self._scalar, "_frombuffer": self._frombuffer, "bytearray": self._bytearray,
            "encode": self._encode, "complex": complex, "set": set, "frozenset": frozenset, "slice": slice,
        }

    def find_class(self, module, name):
        module = "builtins" if module == "__builtin__" else module  # protocol 0-2 pickles' name
        if (module, name) not in _ALLOWED_GLOBALS:
            raise UnsafePickleError(
                f"{self._source}: refusing to load '{module}.{name}'; RSRD pickles may only hold "
                "plain containers, numbers, strings and numpy arrays")
        return self._wrapped.get(name) or super().find_class(module, name)

    # -- bounds
    def _refuse(self, what: str) -> UnsafePickleError:
        return UnsafePickleError(f"{self._source}: refusing to build {what}; the limits are "
                                 f"{PICKLE_LIMITS['built_bytes'] >> 20} MiB in all and "
                                 f"{PICKLE_LIMITS['array_elements']} elements per array")

    def _charge(self, nbytes: int, what: str) -> None:
        if nbytes > PICKLE_LIMITS["built_bytes"] - self._built:
            raise self._refuse(what)
        self._built += nbytes

    def _shape_elements(self, shape) -> int:
        if isinstance(shape, (int, np.integer)) and not isinstance(shape, bool):
            shape = (int(shape),)
        if not isinstance(shape, tuple) or len(shape) > 32 or \
                not all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) and 0 <= n for n in shape):
            raise UnsafePickleError(f"{self._source}: an array shape is {describe(shape)}, expected a tuple of "
                                    "non-negative whole numbers")
        count = 1
        for n in shape:
            count *= int(n)
            if count > PICKLE_LIMITS["array_elements"]:
                raise self._refuse(f"an array of shape {tuple(int(n) for n in shape)[:8]}")
        return count

    # -- the wrapped callables
    def _dtype(self, spec, *args):
        if not isinstance(spec, str) or len(spec) > 64:
            raise UnsafePickleError(f"{self._source}: a numpy dtype of {describe(spec)}, expected a type name")
        dt = np.dtype(spec, *args[:2])
        if dt.hasobject:
            raise UnsafePickleError(f"{self._source}: refusing numpy object arrays (dtype {spec!r}); "
                                    "RSRD pickles hold plain numeric arrays")
        if dt.itemsize > 1 << 16:
            raise self._refuse(f"a dtype of {dt.itemsize} bytes per element")
        return dt

    def _reconstruct(self, subtype, shape, dtype):
        if subtype is not _NDArrayToken:
            raise UnsafePickleError(f"{self._source}: _reconstruct of {describe(subtype)}, expected numpy.ndarray")
        n = self._shape_elements(shape)
        self._charge(n, f"an array of {n} elements")
        from numpy._core.multiarray import _reconstruct

        return _reconstruct(np.ndarray, shape, dtype)

    def _frombuffer(self, buf, dtype, shape, order):
        if not isinstance(buf, (bytes, bytearray)) or not isinstance(dtype, np.dtype):
            raise UnsafePickleError(f"{self._source}: _frombuffer of {describe(buf)}, expected bytes and a dtype")
        self._shape_elements(shape)
        from numpy._core.numeric import _frombuffer

        return _frombuffer(buf, dtype, shape, order)

    def _scalar(self, dtype, *state):
        if not isinstance(dtype, np.dtype) or len(state) > 1 or \
                (state and not isinstance(state[0], (bytes, int, float, complex))):
            raise UnsafePickleError(f"{self._source}: a numpy scalar of {describe(dtype)}, expected a dtype "
                                    "and its bytes")
        from numpy._core.multiarray import scalar

        return scalar(dtype, *state)

    def _bytearray(self, *args):
        if not args:
            return bytearray()
        src = args[0]
        if isinstance(src, (bytes, bytearray)) and len(args) == 1:
            self._charge(len(src), f"a bytearray of {len(src)} bytes")
            return bytearray(src)
        if isinstance(src, str) and len(args) == 2 and args[1] in ("latin1", "latin-1"):
            self._charge(len(src), f"a bytearray of {len(src)} bytes")
            return bytearray(src, "latin-1")
        raise UnsafePickleError(f"{self._source}: refusing bytearray({', '.join(describe(a) for a in args[:3])}); "
                                "only bytearray(bytes) or bytearray(str, 'latin-1') is plain data")

    def _encode(self, obj, encoding="utf-8", *rest):
        if not isinstance(obj, str) or encoding not in ("latin1", "latin-1") or rest:
            raise UnsafePickleError(f"{self._source}: refusing _codecs.encode({describe(obj)}, "
                                    f"{describe(encoding)}); only latin-1 text is plain data")
        self._charge(len(obj), f"bytes of {len(obj)}")
        return obj.encode("latin-1")


def _children(obj) -> list:
    if isinstance(obj, dict):
        return [*obj.keys(), *obj.values()]
    if isinstance(obj, (list, tuple, set, frozenset)):
        return list(obj)
    if isinstance(obj, slice):
        return [obj.start, obj.stop, obj.step]
    return []


def check_structure(obj, source) -> None:
    """Refuse ``obj`` (an unpickled value) when it nests deeper than ``PICKLE_LIMITS['depth']``,
    holds more than ``PICKLE_LIMITS['items']`` items counting shared containers each time
    they are used (so that nothing that walks it explodes), refers to itself, or holds an
    array larger than ``PICKLE_LIMITS['array_elements']``. Iterative: no recursion limit."""
    height: dict[int, int] = {}
    items: dict[int, int] = {}
    on_path: set[int] = set()
    stack = [(obj, False)]
    while stack:
        o, expanded = stack.pop()
        i = id(o)
        if expanded:
            ch = _children(o)
            height[i] = 1 + max((height[id(c)] for c in ch), default=0)
            items[i] = 1 + sum(items[id(c)] for c in ch)
            on_path.discard(i)
            if height[i] > PICKLE_LIMITS["depth"]:
                raise UnsafePickleError(f"{source}: containers nested more than {PICKLE_LIMITS['depth']} deep "
                                        "(RSRD pickles nest 3 deep)")
            if items[i] > PICKLE_LIMITS["items"]:
                raise UnsafePickleError(f"{source}: more than {PICKLE_LIMITS['items']} items (counting each use "
                                        "of a shared container)")
            continue
        if i in height:
            continue
        if i in on_path:
            raise UnsafePickleError(f"{source}: a container that holds itself; RSRD pickles are plain trees")
        if isinstance(o, np.ndarray):
            if o.dtype.hasobject:
                raise UnsafePickleError(f"{source}: refusing a numpy object array; RSRD pickles hold numeric arrays")
            if o.size > PICKLE_LIMITS["array_elements"]:
                raise UnsafePickleError(f"{source}: an {describe(o)}, more than "
                                        f"{PICKLE_LIMITS['array_elements']} elements")
        ch = _children(o)
        if not ch:
            height[i], items[i] = 1, 1
            continue
        on_path.add(i)
        stack.append((o, True))
        stack.extend((c, False) for c in ch if id(c) not in height)


def safe_pickle_load(path: str | Path):
    """Load a pickle that may only hold containers, numbers, strings and NumPy arrays,
    within ``PICKLE_LIMITS``. Raises FileNotFoundError, UnsafePickleError (code, or too
    much) or InputError (not a readable pickle)."""
    path = Path(path)
    try:
        size = path.stat().st_size
        if size > PICKLE_LIMITS["file_bytes"]:
            raise UnsafePickleError(f"{path}: the pickle is {size} bytes, more than the "
                                    f"{PICKLE_LIMITS['file_bytes'] >> 20} MiB an RSRD pickle can be")
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, expected a pickle file") from None
    except PermissionError:
        raise InputError(f"{path}: cannot read the pickle: permission denied") from None
    try:
        # Walk the opcodes first (nothing is built): every length a pickle announces must
        # fit in the file, since the unpickler allocates a bytes object of that length
        # before it reads it.
        with warnings.catch_warnings():  # pickletools warns about odd escapes in protocol-0 strings
            warnings.simplefilter("ignore")
            for _ in pickletools.genops(data):
                pass
        obj = _RestrictedUnpickler(io.BytesIO(data), str(path)).load()
    except UnsafePickleError:
        raise
    except MemoryError:
        raise UnsafePickleError(f"{path}: the pickle asks for more memory than there is") from None
    except Exception as e:  # truncated or not a pickle at all
        msg = str(e)
        msg = msg if len(msg) <= 200 else msg[:200] + "..."
        raise InputError(f"{path}: not a readable pickle ({type(e).__name__}: {msg})") from None
    check_structure(obj, path)
    return obj
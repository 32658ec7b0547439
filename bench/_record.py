"""One home for a benchmark's or a study's result: ``results/<name>.json`` at the repository root.

    from _record import record          # bench/ scripts; studies/ put bench/ on sys.path first
    record("render", result, command)   # -> results/render.json

The file holds the figures beside what they depend on: the commit (and whether the tree
had uncommitted changes), the date, the package versions (torch, numpy, bevgs, python),
the CPU model, its core count and the cores this process may use, the load average when
the result was written, the environment variables that change timings on a shared machine
(``OMP_WAIT_POLICY``, thread counts, glibc's malloc settings) and the command. It is written
atomically (``bevgs.fileio``), so an interrupted run never leaves half a file. ``docs/make_results.py`` builds
the generated tables of ``docs/results.md`` from these files; commit them with the change
they measure. A later run of the same benchmark replaces the file; git keeps the earlier ones.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bevgs.fileio import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
#: Where the results live (committed).
RESULTS = ROOT / "results"
#: Environment variables recorded when set: they change timings.
TIMING_ENV = ("OMP_WAIT_POLICY", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
              "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "CUDA_VISIBLE_DEVICES")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def median_seconds(fn, repeats: int) -> float:
    """The median wall time (s) of ``repeats`` calls of ``fn`` after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def this_command() -> str:
    """The command line of this process, as a shell would read it (``python bench/render.py ...``)."""
    return shlex.join(["python", *sys.argv])


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(module: str) -> str | None:
    try:
        return getattr(__import__(module), "__version__", None)
    except ImportError:
        return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def conditions() -> dict:
    """Commit, date, versions, CPU and load of this process, now."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    return {
        "commit": _git("rev-parse", "HEAD"),
        "uncommitted_changes": None if status is None else bool(status),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "versions": {"python": platform.python_version(), "torch": _version("torch"),
                     "numpy": _version("numpy"), "bevgs": _version("bevgs")},
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "cores_usable": usable,
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "environment": {k: os.environ[k] for k in TIMING_ENV if k in os.environ},
    }


def _plain(o):
    """NumPy and torch scalars and arrays as JSON values; anything else is an error."""
    if hasattr(o, "tolist"):
        return o.tolist()
    if isinstance(o, (tuple, set)):
        return list(o)
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"a result figure must be a JSON value, got {type(o).__name__}")


def record(name: str, figures: dict, command: str | None = None) -> Path:
    """Write ``results/<name>.json``: ``figures`` with the conditions they were measured in.

    ``name`` is the benchmark's (letters, digits, ``_.-``); ``command`` is the command that
    made the figures, by default this process's own command line. Returns the file's path.
    """
    if not _NAME.match(name):
        raise ValueError(f"a result name is letters, digits and _.- only, got {name!r}")
    if not isinstance(figures, dict):
        raise TypeError(f"figures must be a dict, got {type(figures).__name__}")
    doc = {"name": name, "command": command or this_command(), **conditions(), "figures": figures}
    text = json.dumps(doc, indent=2, default=_plain) + "\n"
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    atomic_write_text(path, text)
    print(f"recorded {path}")
    return path

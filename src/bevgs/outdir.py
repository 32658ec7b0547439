"""Output folders of ``bevgs reconstruct`` and ``bevgs eval``: never mixed with an earlier result.

A command that writes a result folder opens it with ``result_folder``::

    with result_folder(args.out, "reconstruct", args.overwrite) as out:
        ...write into out...

Before anything runs it checks that the folder can be written (a clear ``OutputError``
for an empty ``--out``, a path through a file, a folder without write permission).
When the folder holds an earlier result (its manifest, or files the command is known
to write), it is refused unless ``overwrite``; then the files bevgs wrote there are
removed first, so no stale render or PLY is left beside the new maps. Files bevgs did
not write are left alone, and the command says so. On exit, even a failed one, the
folder's manifest (``MANIFEST``) lists what this run wrote.
"""

from __future__ import annotations

import json
import os
from contextlib import contextmanager
from pathlib import Path

from . import __version__
from .fileio import OutputError, atomic_write_text, write_error

MANIFEST = ".bevgs-outputs.json"

#: Files each command writes (glob patterns relative to the folder): how an earlier
#: result without a manifest is recognised and what ``--overwrite`` removes from it.
KNOWN_OUTPUTS = {
    "reconstruct": ("summary.json", "elevation.npy", "elevation.png", "uncertainty.npy", "uncertainty.png",
                    "surface.png", "gaussians.ply", "render_*.png", "fly_forward.mp4", "fly_forward.gif"),
    "eval": ("metrics.json", "per_sample.csv", "novel_view.csv", "segment_aae.png", "config.json",
             "examples/*.png"),
}


def _files(folder: Path) -> dict[str, tuple[int, int]]:
    """Relative path -> (inode, mtime ns) of every file under ``folder`` (links not followed)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(folder):
        for name in filenames:
            p = Path(dirpath) / name
            try:
                st = p.lstat()
            except OSError:
                continue
            out[p.relative_to(folder).as_posix()] = (st.st_ino, st.st_mtime_ns)
    return out


def check_writable(folder: Path) -> None:
    """Raise OutputError unless ``folder`` is, or can be made, a writable folder."""
    if folder.exists():
        if not folder.is_dir():
            raise OutputError(f"{folder}: exists and is not a folder")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OutputError(f"{folder}: cannot write: permission denied")
        return
    parent = folder.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{folder}: cannot write: {parent} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputError(f"{folder}: cannot write: permission denied in {parent}")


def _earlier_result(folder: Path, command: str) -> tuple[dict | None, list[str]]:
    """(manifest or None, the files of an earlier result there: listed, else known names)."""
    path = folder / MANIFEST
    if path.is_file():
        try:
            manifest = json.loads(path.read_text())
            files = [f for f in manifest.get("files", []) if isinstance(f, str)]
        except (ValueError, OSError, AttributeError):
            manifest, files = {"command": "?"}, []
        return manifest, files
    known = sorted({p.relative_to(folder).as_posix() for pattern in KNOWN_OUTPUTS.get(command, ())
                    for p in folder.glob(pattern) if p.is_file() or p.is_symlink()})
    return None, known


def _inside(folder: Path, rel: str) -> Path | None:
    """``folder / rel`` when it stays inside ``folder`` (a manifest is input too)."""
    p = folder / rel
    try:
        p.parent.resolve().relative_to(folder.resolve())
    except (ValueError, OSError):
        return None
    return p if ".." not in Path(rel).parts else None


@contextmanager
def result_folder(out, command: str, overwrite: bool = False, log=print):
    """Check and prepare the result folder ``out`` of ``command`` (see the module
    docstring); yields its Path and writes its manifest on exit."""
    if str(out).strip() == "":  # Path("") would be the current folder
        raise OutputError("--out is empty; give the folder to write into")
    folder = Path(out)
    check_writable(folder)
    if folder.is_dir():
        manifest, earlier = _earlier_result(folder, command)
        if manifest is not None or earlier:
            what = f"an earlier '{manifest.get('command', '?')}' result" if manifest is not None else \
                f"an earlier {command} result ({', '.join(earlier[:3])}{', ...' if len(earlier) > 3 else ''})"
            if not overwrite:
                raise OutputError(f"{folder}: holds {what}; pass --overwrite to replace it (the files bevgs "
                                  "wrote there are removed first), or choose another --out")
            removed = 0
            for rel in [*earlier, MANIFEST]:
                p = _inside(folder, rel)
                if p is not None and (p.is_file() or p.is_symlink()):
                    try:
                        p.unlink()
                    except OSError as e:
                        raise write_error(p, e) from None
                    removed += rel != MANIFEST
            for d in sorted({(folder / rel).parent for rel in earlier}, key=lambda d: -len(d.parts)):
                if d != folder and d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
            log(f"--overwrite: removed {removed} file(s) of {what} in {folder}")
        unknown = sorted(_files(folder))
        if unknown:
            log(f"note: {folder} holds {len(unknown)} file(s) bevgs did not write; left alone: "
                f"{', '.join(unknown[:5])}{', ...' if len(unknown) > 5 else ''}")
    created = not folder.exists()
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(folder, e) from None
    before = _files(folder)
    try:
        yield folder
    finally:
        after = _files(folder)
        written = sorted(rel for rel, st in after.items() if before.get(rel) != st and rel != MANIFEST)
        if created and not written and not any(folder.iterdir()):
            folder.rmdir()  # a run that failed before writing anything leaves no empty folder
        elif written:
            try:
                atomic_write_text(folder / MANIFEST, json.dumps(
                    {"command": command, "bevgs_version": __version__, "files": written}, indent=1) + "\n")
            except OutputError:
                pass  # e.g. the disk filled up: the error that did it is the one to report


"""Output folders of ``bevgs reconstruct``, ``bevgs map`` and ``bevgs eval``: never mixed with an
earlier result, never a file removed that bevgs did not write.

A command that writes a result folder opens it with ``result_folder``::

    with result_folder(args.out, "map", args.overwrite, swap=True) as out:
        ...write into out...

- Before anything runs it checks that the folder can be written (a clear ``OutputError``
  for an empty ``--out``, a path through a file, a folder without write permission).
- It holds an exclusive lock (``<parent>/.<name>.lock``, ``fcntl.flock``, holding the pid)
  for the whole run: a second run into the same folder is refused at once, naming the pid.
- A folder with an earlier result (its manifest, ``MANIFEST``) is refused unless
  ``overwrite``; a folder that holds files but no manifest is refused even then: bevgs
  cannot tell which files it wrote, so it deletes none and mixes none with a new result.
- With ``overwrite`` only the files the manifest lists are removed, and only regular files
  inside the folder (never a symbolic link, nor anything the link points to). Files bevgs
  did not write are left alone, and the command says so.
- ``swap=True``: the run writes into a new sibling folder ``<name>.tmp-<pid>``; only when it
  succeeds is that folder moved into place (the old one renamed aside to ``<name>.old-<pid>``,
  the new one renamed in, then the old result's files removed and any other files of the old
  folder carried over). A failed run (an error, a full disk, Ctrl-C) leaves the old result
  as it was and removes the new folder; no file of an older result survives beside a new one.
  Without ``swap`` (``eval``) the earlier result's files are removed before the run.

On exit the folder's manifest lists what this run wrote (even a failed in-place run).
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import shutil
import stat
from contextlib import contextmanager
from pathlib import Path

from . import __version__
from .fileio import OutputError, atomic_write_text, write_error

MANIFEST = ".bevgs-outputs.json"
#: Largest manifest read (a manifest lists a few hundred names at most).
MAX_MANIFEST_BYTES = 16 << 20

#: Files each command writes (glob patterns relative to the folder). They only describe a
#: folder without a manifest in the refusal; what ``--overwrite`` removes is the manifest's list.
KNOWN_OUTPUTS = {
    "reconstruct": ("summary.json", "elevation.npy", "elevation.png", "uncertainty.npy", "uncertainty.png",
                    "surface.png", "gaussians.ply", "render_*.png", "fly_forward.mp4", "fly_forward.gif"),
    "eval": ("metrics.json", "per_sample.csv", "novel_view.csv", "segment_aae.png", "config.json",
             "examples/*.png"),
    "map": ("summary.json", "map.npy", "height.npy", "uncertainty.npy", "spread.npy", "count.npy", "gt_map.npy",
            "gt_count.npy", "error.npy", "map.tif", "orthophoto.png", "orthophoto.tif", "map.ply", "overview.png",
            "poses.json", "frames.csv"),
}


class FolderBusyError(OutputError):
    """Another bevgs run holds the lock of the output folder."""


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


def _is_regular(p: Path) -> bool:
    try:
        return stat.S_ISREG(p.lstat().st_mode)
    except OSError:
        return False


def _inside(folder: Path, rel) -> Path | None:
    """``folder / rel`` when ``rel`` (a manifest entry: input too) is a relative path of plain
    names that stays inside ``folder`` with every link resolved, else None."""
    from .data.safe_paths import inside, safe_name
    from .validate import InputError

    try:
        if not isinstance(rel, str) or rel.startswith("/"):
            return None
        for part in rel.split("/"):
            safe_name(part, "manifest entry", folder)
        return inside(folder, folder / rel, "manifest entry")
    except InputError:
        return None


def read_manifest(folder: Path) -> dict | None:
    """The folder's manifest ({"command", "files": [relative paths]}), None when it has none;
    OutputError when it has one bevgs cannot use (not a regular file, not JSON)."""
    path = folder / MANIFEST
    if not os.path.lexists(path):
        return None
    if not _is_regular(path):
        raise OutputError(f"{folder}: its output manifest {MANIFEST} is not a regular file (a link or a folder), "
                          "so bevgs cannot tell which files it wrote there; choose an empty or new folder for --out")
    try:
        if path.stat().st_size > MAX_MANIFEST_BYTES:
            raise ValueError(f"{path.stat().st_size} bytes, more than a manifest of bevgs holds")
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict) or not isinstance(manifest.get("files", []), list):
            raise ValueError("not an object with a 'files' list")
    except (ValueError, OSError) as e:
        raise OutputError(f"{path}: unreadable output manifest ({str(e)[:120]}), so bevgs cannot tell which files it "
                          "wrote there; choose an empty or new folder for --out") from None
    return manifest


def _refuse_foreign(folder: Path, command: str, files: list[str], shown: Path) -> OutputError:
    known = sorted({p.relative_to(folder).as_posix() for pattern in KNOWN_OUTPUTS.get(command, ())
                    for p in folder.glob(pattern) if p.is_file() or p.is_symlink()})
    looks = (f"; they look like an earlier {command} result ({', '.join(known[:3])}"
             f"{', ...' if len(known) > 3 else ''}), but") if known else "; "
    listed = f"{', '.join(files[:3])}{', ...' if len(files) > 3 else ''}"
    return OutputError(f"{shown}: holds {len(files)} file(s) ({listed}) "
                       f"and no bevgs output manifest ({MANIFEST}){looks} bevgs cannot tell which of them it wrote, "
                       "so it neither deletes nor mixes with them: choose an empty or new folder for --out")


def _earlier_result(folder: Path, command: str, shown: Path | None = None) -> dict | None:
    """The folder's manifest (an earlier result of bevgs), None for an empty folder; refuses a
    folder that holds files without a manifest (``shown``: the folder as the user named it)."""
    if not folder.is_dir():
        return None
    try:
        manifest = read_manifest(folder)
    except OutputError as e:
        raise OutputError(str(e).replace(str(folder), str(shown or folder), 1)) from None
    if manifest is None:
        files = sorted(_files(folder))
        if files:
            raise _refuse_foreign(folder, command, files, shown or folder)
    return manifest


def _listed(manifest: dict) -> list[str]:
    return [f for f in manifest.get("files", []) if isinstance(f, str)]


def _remove_listed(folder: Path, manifest: dict, log) -> tuple[int, list[str]]:
    """Remove the manifest's files that are regular files inside ``folder`` (and the manifest);
    returns (files removed, entries left alone: links, folders, paths outside)."""
    removed, kept = 0, []
    listed = _listed(manifest)
    for rel in listed:
        p = _inside(folder, rel)
        if p is None or not _is_regular(p):
            if p is None or os.path.lexists(p):  # outside the folder, a link, a folder: not bevgs's to remove
                kept.append(rel)
            continue
        try:
            p.unlink()
        except OSError as e:
            raise write_error(p, e) from None
        removed += 1
    if _is_regular(folder / MANIFEST):
        (folder / MANIFEST).unlink()
    for d in sorted({(folder / rel).parent for rel in listed if _inside(folder, rel) is not None},
                    key=lambda d: -len(d.parts)):
        if d != folder and d.is_dir() and not d.is_symlink() and not any(d.iterdir()):
            d.rmdir()
    return removed, kept


# --------------------------------------------------------------------- the lock


@contextmanager
def folder_lock(folder: Path):
    """Hold ``<parent>/.<name>.lock`` (``fcntl.flock``, exclusive) while the block runs; a
    second holder is refused at once with a ``FolderBusyError`` naming the folder and the pid
    written in the lock. The lock file is removed on release."""
    lock = folder.parent / f".{folder.name}.lock"
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0),
                         0o644)
        except OSError as e:
            raise OutputError(f"{folder}: cannot take the lock {lock.name} beside it ({write_error(lock, e)}); bevgs "
                              f"needs to write in {folder.parent}") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            try:
                pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            except OSError:
                pid = "unknown"
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                raise FolderBusyError(f"{folder}: another bevgs run (pid {pid}) is writing into this folder (lock "
                                      f"{lock}); wait for it to finish or choose another --out") from None
            raise write_error(lock, e) from None
        try:  # the file may have been removed by the run that held it just before: lock the one in place
            same = os.fstat(fd).st_ino == os.stat(lock, follow_symlinks=False).st_ino
        except OSError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield lock
    finally:
        try:
            os.unlink(lock)
        except OSError:
            pass
        os.close(fd)


# --------------------------------------------------------------- the result folder


def _new_sibling(final: Path, kind: str) -> Path:
    """A new folder ``<name>.<kind>-<pid>`` (a counter added when that exists) beside ``final``."""
    base = final.parent / f"{final.name}.{kind}-{os.getpid()}"
    for k in range(1000):
        p = base if k == 0 else base.with_name(f"{base.name}-{k}")
        try:
            p.mkdir()
            return p
        except FileExistsError:
            continue
        except OSError as e:
            raise write_error(p, e) from None
    raise OutputError(f"{base}: cannot make a temporary folder beside {final}")


def _free_sibling(final: Path, kind: str) -> Path:
    base = final.parent / f"{final.name}.{kind}-{os.getpid()}"
    k = 0
    p = base
    while os.path.lexists(p):
        k += 1
        p = base.with_name(f"{base.name}-{k}")
    return p


def _write_manifest(folder: Path, command: str, written: list[str]) -> None:
    atomic_write_text(folder / MANIFEST, json.dumps(
        {"command": command, "bevgs_version": __version__, "files": written}, indent=1) + "\n")


def _carry_over(old: Path, new: Path, manifest: dict | None) -> list[str]:
    """Move every file of ``old`` that is not one of its manifest's regular files into
    ``new`` (the user's own files stay with the result folder); returns those that could
    not be moved (a file of the new result has the name)."""
    listed = set()
    if manifest is not None:
        listed = {rel for rel in _listed(manifest) if _inside(old, rel) is not None and _is_regular(old / rel)}
    left = []
    for dirpath, dirnames, filenames in os.walk(old):
        d = Path(dirpath)
        for name in filenames + [n for n in dirnames if (d / n).is_symlink()]:
            src = d / name
            rel = src.relative_to(old).as_posix()
            if rel == MANIFEST or rel in listed:
                continue
            dst = new / rel
            if os.path.lexists(dst) or (dst.parent.exists() and not dst.parent.is_dir()):
                left.append(rel)
                continue
            try:
                dst.parent.mkdir(parents=True, exist_ok=True)
                os.rename(src, dst)
            except OSError:
                left.append(rel)
    return left


def _remove_tree_of(old: Path, manifest: dict | None) -> bool:
    """Remove the old result (its listed regular files, then empty folders); True when the
    old folder is gone."""
    if manifest is not None:
        for rel in _listed(manifest):
            p = _inside(old, rel)
            if p is not None and _is_regular(p):
                p.unlink()
    if _is_regular(old / MANIFEST):
        (old / MANIFEST).unlink()
    for dirpath, dirnames, filenames in os.walk(old, topdown=False):
        d = Path(dirpath)
        if not d.is_symlink() and not any(d.iterdir()):
            d.rmdir()
    return not old.exists()


def _swap_into_place(tmp: Path, final: Path, manifest: dict | None, log) -> None:
    """Move the finished ``tmp`` into ``final``: the old folder aside, the new one in, the old
    result's files removed and the rest of the old folder carried over."""
    old = None
    if final.exists():
        old = _free_sibling(final, "old")
        try:
            mode = stat.S_IMODE(final.stat().st_mode)
            os.chmod(tmp, mode)
            os.rename(final, old)
        except OSError as e:
            raise write_error(final, e) from None
    try:
        os.rename(tmp, final)
    except OSError as e:
        if old is not None:
            os.rename(old, final)  # put the old result back
        raise write_error(final, e) from None
    if old is None:
        return
    left = _carry_over(old, final, manifest)
    try:
        gone = _remove_tree_of(old, manifest)
    except OSError:
        gone = False
    if not gone:
        log(f"note: {old} holds {len(left)} file(s) of the folder that the new result's files would replace "
            f"({', '.join(left[:3])}{', ...' if len(left) > 3 else ''}); they were left there")


@contextmanager
def result_folder(out, command: str, overwrite: bool = False, log=print, swap: bool = False):
    """Check and prepare the result folder ``out`` of ``command`` (see the module
    docstring); yields the folder to write into (with ``swap``, the new sibling folder that
    becomes ``out`` on success) and writes its manifest on exit."""
    if str(out).strip() == "":  # Path("") would be the current folder
        raise OutputError("--out is empty; give the folder to write into")
    folder = Path(out)
    if folder.is_symlink() and not folder.exists():
        raise OutputError(f"{folder}: is a symbolic link to a folder that does not exist; give the folder itself")
    check_writable(folder)
    # A folder reached through a symbolic link is written where it is (the link stays).
    final = Path(os.path.realpath(folder))
    missing = []
    p = final.parent
    while not p.exists():
        missing.append(p)
        p = p.parent
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(final.parent, e) from None
    try:
        with folder_lock(final):
            if swap:
                yield from _swapped(folder, final, command, overwrite, log)
            else:
                yield from _in_place(folder, final, command, overwrite, log)
    finally:
        if not final.exists():
            for d in missing:  # a failed run leaves no empty parent folders behind
                try:
                    d.rmdir()
                except OSError:
                    break


def _check_earlier(folder: Path, final: Path, command: str, overwrite: bool) -> tuple[dict | None, str]:
    manifest = _earlier_result(final, command, folder)
    what = ""
    if manifest is not None:
        what = f"an earlier '{manifest.get('command', '?')}' result"
        if not overwrite:
            raise OutputError(f"{folder}: holds {what}; pass --overwrite to replace it (only the files bevgs "
                              f"wrote there, listed in its {MANIFEST}, are removed), or choose another --out")
    return manifest, what


def _in_place(folder: Path, final: Path, command: str, overwrite: bool, log):
    manifest, what = _check_earlier(folder, final, command, overwrite)
    if manifest is not None:
        removed, kept = _remove_listed(final, manifest, log)
        log(f"--overwrite: removed {removed} file(s) of {what} in {folder}")
        if kept:
            log(f"note: {len(kept)} entr(y/ies) of the manifest are not regular files inside {folder} and were left "
                f"alone: {', '.join(kept[:5])}")
    if final.is_dir():
        unknown = sorted(_files(final))
        if unknown:
            log(f"note: {folder} holds {len(unknown)} file(s) bevgs did not write; left alone: "
                f"{', '.join(unknown[:5])}{', ...' if len(unknown) > 5 else ''}")
    created = not final.exists()
    try:
        final.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(final, e) from None
    before = _files(final)
    try:
        yield final
    finally:
        after = _files(final)
        written = sorted(rel for rel, st in after.items() if before.get(rel) != st and rel != MANIFEST)
        if created and not written and not any(final.iterdir()):
            final.rmdir()  # a run that failed before writing anything leaves no empty folder
        elif written:
            try:
                _write_manifest(final, command, written)
            except OutputError:
                pass  # e.g. the disk filled up: the error that did it is the one to report


def _swapped(folder: Path, final: Path, command: str, overwrite: bool, log):
    manifest, what = _check_earlier(folder, final, command, overwrite)
    if final.is_dir():
        unknown = sorted(set(_files(final)) - {MANIFEST} - set(_listed(manifest or {})))
        if unknown:
            log(f"note: {folder} holds {len(unknown)} file(s) bevgs did not write; they stay in the folder: "
                f"{', '.join(unknown[:5])}{', ...' if len(unknown) > 5 else ''}")
    tmp = _new_sibling(final, "tmp")
    try:
        yield tmp
        written = sorted(rel for rel in _files(tmp) if rel != MANIFEST)
        if not written:  # nothing to put in place: the folder stays as it was
            shutil.rmtree(tmp)
            return
        _write_manifest(tmp, command, written)
        _swap_into_place(tmp, final, manifest, log)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if tmp.exists():
            log(f"note: the unfinished result {tmp} could not be removed; delete it")
        raise
    if manifest is not None:
        log(f"--overwrite: replaced {what} in {folder}")
    log(f"{folder}: complete (written as {tmp.name} beside it, then moved into place)")

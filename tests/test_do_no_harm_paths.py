"""Do no harm: nothing read, written or deleted outside what was asked, no damaged result, and
implausible drives and INS records refused by name (issue classes 1-5, 10 and 11).

Hostile datasets are copies of a tiny synthetic one (1 sequence x 3 frames) with one field
edited; each class is tried with several inputs and, where several commands read the same
file, through each of them.
"""

import builtins
import errno
import fcntl
import hashlib
import io
import json
import math
import os
import pickle
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from bevgs.cli import main
from bevgs.data import safe_paths as SP
from bevgs.data.rsrd import DatasetError, RSRDDataset, RSRDLayout
from bevgs.fileio import OutputError, atomic_write_text, json_text
from bevgs.data.drive import DriveError, check_drive, check_timing
from bevgs.data.ins import read_ins_file
from bevgs.infer import drive as infer_drive
from bevgs.infer.drive import drive_from_dataset, drive_from_images
from bevgs.mapping.fusion import MapAccumulator
from bevgs.mapping.grid import plan_grid
from bevgs.outdir import MANIFEST, result_folder
from bevgs.validate import InputError

SEQ = "2023-03-17-seq0000"


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """One sequence of 3 frames, 0.2 s apart, with point clouds and GT (read-only: copy it)."""
    from bevgs.data.synth import SynthConfig, write_dataset

    root = tmp_path_factory.mktemp("tiny") / "ds"
    write_dataset(root, SynthConfig(sequences=1, frames=3, chunk=3, test_fraction=0.0, seed=3))
    return root


@pytest.fixture
def root(tiny, tmp_path):
    r = tmp_path / "ds"
    shutil.copytree(tiny, r)
    return r


def _index(root) -> Path:
    return sorted((root / "filenames" / "train").glob("*.pkl"))[0]


def _records(root) -> list[dict]:
    return pickle.loads(_index(root).read_bytes())


def _edit_record(root, k: int = 0, **fields) -> Path:
    records = _records(root)
    records[k].update(fields)
    _index(root).write_bytes(pickle.dumps(records))
    return _index(root)


def _tree(folder: Path) -> dict[str, str]:
    """Relative path -> sha1 of every file under ``folder`` (links not followed)."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[p.relative_to(folder).as_posix()] = hashlib.sha1(p.read_bytes()).hexdigest()
    return out


def _outside(tmp_path: Path, root: Path) -> dict[str, str]:
    """The files under tmp_path that are not in the dataset root."""
    return {k: v for k, v in _tree(tmp_path).items() if not k.startswith(root.name + "/")}


# ------------------------------------------------------------------ 1. writes outside the root


HOSTILE_TIMES = [
    "20231215101500.000/../../../../victim",
    "20230317065855.634/../../../victim",
    "../../../victim",
    "/tmp/bevgs-victim",
    "20230317065855.634\x00",
    "20230317065855.634/x",
    "20230317065855.6340",
    "\u0662\u0660\u0662\u0663\u0660\u0663\u0661\u0667\u0660\u0666\u0665\u0668\u0665\u0665.\u0666\u0663\u0664",
    "20231315101500.000",  # month 13
]


@pytest.mark.slow
@pytest.mark.parametrize("time", HOSTILE_TIMES)
def test_class1_writes_outside_the_root_are_refused(root, tmp_path, time, capsys):
    from bevgs.data.preprocess import preprocess_dataset

    index = _edit_record(root, 0, time=time)
    before_out, before_gt = _outside(tmp_path, root), _tree(root / "preprocessed")
    with pytest.raises(DatasetError, match=rf"{index.name}: record 0: time .* (expected YYYYMMDDhhmmss|real date)"):
        preprocess_dataset(root)
    assert main(["preprocess", str(root)]) == 2  # the command says the same, as an input error
    err = capsys.readouterr().err
    assert index.name in err and "record 0" in err and "internal error" not in err
    assert _outside(tmp_path, root) == before_out and _tree(root / "preprocessed") == before_gt
    assert not Path("/tmp/bevgs-victim").exists() and not (tmp_path / "victim").exists()


@pytest.mark.parametrize("where", ["preprocessed/train", "preprocessed"])
def test_class1_a_symlinked_output_folder_inside_the_dataset_is_not_written_through(root, tmp_path, where):
    from bevgs.data.preprocess import preprocess_dataset

    elsewhere = tmp_path / "elsewhere"
    shutil.move(root / where, elsewhere)
    (root / where).symlink_to(elsewhere, target_is_directory=True)
    before = _tree(elsewhere)
    with pytest.raises(DatasetError, match=r"ground-truth file .* leads to .*elsewhere.* outside"):
        preprocess_dataset(root)
    assert _tree(elsewhere) == before


@pytest.mark.parametrize("call, message", [
    (lambda L: L.gt_path("train", "20230317065855.634/../../x"), "time"),
    (lambda L: L.gt_path("../..", "20230317065855.634"), "unknown split"),
    (lambda L: L.image_path("train", "../../etc", "20230317065855.634"), "sequence '../../etc' holds a path"),
    (lambda L: L.image_path("train", SEQ, "20230317065855.634", side="../x"), "unknown image side"),
    (lambda L: L.pcd_path("train", "/abs", "20230317065855.634"), "sequence '/abs' holds a path separator"),
    (lambda L: L.calib_path("2023/../"), "not YYYYMMDD"),
    (lambda L: L.sequence_dir("train", ".."), "is a reference to a folder"),
])
def test_class1_every_layout_path_is_checked(root, call, message):
    with pytest.raises(DatasetError, match=message):
        call(RSRDLayout(root))


@pytest.mark.parametrize("value, problem", [
    ("a/b", "path separator"), ("a\\b", "path separator"), ("..", "reference to a folder"), (".", "reference"),
    (".hidden", "starts with '.'"), ("", "is empty"), ("a\x00b", "NUL"), ("a\nb", "control character"),
    ("\ud800", "cannot be encoded"), ("x" * 300, "longer than 255 bytes"), (7, "not a string"),
])
def test_class1_safe_name_refuses_every_non_plain_component(value, problem):
    with pytest.raises(SP.UnsafePathError, match=problem):
        SP.safe_name(value, "sequence", "index.pkl")
    assert SP.safe_name("2023-03-17-seq0000", "sequence") == "2023-03-17-seq0000"
    assert SP.safe_name("stra\u00dfe \u9053\u8def", "sequence") == "stra\u00dfe \u9053\u8def"  # unicode is a name


# ------------------------------------------------------------------ 2. reads outside the root


HOSTILE_PATHS = ["dense/../../../x", "dense/..", "/etc/passwd", "dense//etc", "dense/../" + SEQ, "dense/.hidden",
                 "dense/a/b", "dense\\..\\..\\x", "other/" + SEQ, "dense/" + SEQ + "\x00"]


def _reads(root, tmp_path, command: str) -> tuple[int, str]:
    out = tmp_path / f"out-{command}"
    argv = {"map": ["map", "--data", str(root), "--out", str(out)],
            "preprocess": ["preprocess", str(root)],
            "inspect": ["inspect", str(root), "--out", str(out)],
            "eval": ["eval", "--data", str(root), "--out", str(out), "--no-examples"],
            "train": ["train", "geometry", "--data", str(root), "--out", str(out), "--epochs", "1",
                      "--max-steps-per-epoch", "1", "--no-pretrained", "--threads", "1"]}[command]
    return main(argv), out


def _hostile_both_splits(root, path) -> Path:
    """Record 1 of the index gets ``path``; the index is the test split's too (eval reads that)."""
    index = _edit_record(root, 1, path=path)
    (root / "filenames" / "test").mkdir(exist_ok=True)
    shutil.copy(index, root / "filenames" / "test" / index.name)
    return index


@pytest.mark.parametrize("path", HOSTILE_PATHS)
def test_class2_reads_outside_the_root_are_refused_by_every_reader(root, tmp_path, path, capsys):
    index = _hostile_both_splits(root, path)
    readers = (lambda: RSRDDataset(root, "train"), lambda: RSRDDataset(root, "test"),
               lambda: drive_from_dataset(root))
    for reader in readers:
        with pytest.raises(DatasetError, match=rf"{index.name}: record 1: (path|sequence)"):
            reader()
    for command in ("map", "preprocess", "inspect"):
        code, out = _reads(root, tmp_path, command)
        err = capsys.readouterr().err
        assert code == 2, (command, err)
        assert index.name in err and "record 1" in err and "internal error" not in err, (command, err)
        assert not out.exists()


@pytest.mark.parametrize("path", ["dense/../../../x", "/etc/passwd"])
def test_class2_eval_and_train_read_the_same_index_and_refuse_it(root, tmp_path, path, capsys):
    index = _hostile_both_splits(root, path)
    for command in ("eval", "train"):
        code, out = _reads(root, tmp_path, command)
        err = capsys.readouterr().err
        assert code == 2 and index.name in err and "record 1" in err and "internal error" not in err, (command, err)
        assert not (out / "checkpoints").exists()


@pytest.mark.parametrize("what", ["image folder", "index file", "sequence folder"])
def test_class2_symlinks_out_of_the_root_are_not_followed(root, tmp_path, what, capsys):
    elsewhere = tmp_path / "elsewhere"
    if what == "image folder":
        src = root / "train" / SEQ / "left_half"
    elif what == "sequence folder":
        src = root / "train" / SEQ
    else:
        src = _index(root)
    shutil.move(src, elsewhere)
    src.symlink_to(elsewhere, target_is_directory=elsewhere.is_dir())
    if what == "index file":
        with pytest.raises(DatasetError, match="index file .* outside"):
            RSRDDataset(root, "train")
    else:
        ds = RSRDDataset(root, "train")
        with pytest.raises(DatasetError, match=r"(image|sequence folder) .* leads to .*elsewhere.* outside"):
            ds[0]
    assert main(["map", "--data", str(root), "--out", str(tmp_path / "m")]) == 2
    assert "outside" in capsys.readouterr().err and not (tmp_path / "m").exists()


# ------------------------------------------------------------------ 3. --overwrite deletes only bevgs's files


OUTPUT_NAMES = {"reconstruct": ["summary.json", "elevation.png", "render_left.png"],
                "eval": ["metrics.json", "config.json", "examples/best_x.png"],
                "map": ["summary.json", "map.npy", "frames.csv"]}


@pytest.mark.parametrize("command", sorted(OUTPUT_NAMES))
@pytest.mark.parametrize("through_link", [False, True])
def test_class3_overwrite_never_deletes_files_bevgs_did_not_record(tmp_path, command, through_link):
    mine = tmp_path / "my_folder"
    for name in OUTPUT_NAMES[command] + ["notes.txt"]:
        (mine / name).parent.mkdir(parents=True, exist_ok=True)
        (mine / name).write_text("mine")
    out = mine
    if through_link:
        out = tmp_path / "link"
        out.symlink_to(mine, target_is_directory=True)
    before = _tree(mine)
    for overwrite in (False, True):
        with pytest.raises(OutputError) as e:
            with result_folder(out, command, overwrite, log=lambda m: None, swap=command != "eval"):
                pytest.fail("the run must not start")
        msg = str(e.value)
        assert str(out) in msg and "empty or new folder" in msg and "--overwrite" not in msg
    assert _tree(mine) == before


@pytest.mark.parametrize("entry", ["../outside.txt", "/OUTSIDE", "link_out", "sub/../../outside.txt", "linkdir/x.txt"])
def test_class3_a_manifest_entry_that_is_not_a_regular_file_inside_is_left_alone(tmp_path, entry):
    outside = tmp_path / "outside.txt"
    outside.write_text("keep")
    (tmp_path / "outdir").mkdir()
    (tmp_path / "outdir" / "x.txt").write_text("keep too")
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "summary.json").write_text("old")
    (rec / "link_out").symlink_to(outside)
    (rec / "linkdir").symlink_to(tmp_path / "outdir", target_is_directory=True)
    entry = str(outside) if entry == "/OUTSIDE" else entry
    (rec / MANIFEST).write_text(json.dumps({"command": "reconstruct", "files": ["summary.json", entry]}))
    for swap in (False, True):
        with result_folder(rec, "reconstruct", overwrite=True, log=lambda m: None, swap=swap) as out:
            atomic_write_text(out / "summary.json", "new")
        assert (rec / "summary.json").read_text() == "new"
    assert outside.read_text() == "keep" and (tmp_path / "outdir" / "x.txt").read_text() == "keep too"
    assert (rec / "link_out").is_symlink() and (rec / "linkdir").is_symlink()  # links are the user's: kept


@pytest.mark.parametrize("manifest", ["link", "folder", "not json", "files not a list"])
def test_class3_a_manifest_bevgs_cannot_use_is_refused_even_with_overwrite(tmp_path, manifest):
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "summary.json").write_text("kept")
    elsewhere = tmp_path / "m.json"
    elsewhere.write_text(json.dumps({"command": "reconstruct", "files": ["summary.json"]}))
    if manifest == "link":
        (rec / MANIFEST).symlink_to(elsewhere)
    elif manifest == "folder":
        (rec / MANIFEST).mkdir()
    else:
        (rec / MANIFEST).write_text("{" if manifest == "not json" else json.dumps({"files": "summary.json"}))
    for swap in (False, True):
        with pytest.raises(OutputError, match=rf"{rec}.*cannot tell which files it wrote.*empty or new folder"):
            with result_folder(rec, "reconstruct", overwrite=True, log=lambda m: None, swap=swap):
                pytest.fail("the run must not start")
    assert (rec / "summary.json").read_text() == "kept" and elsewhere.is_file()


def test_class3_the_map_command_refuses_a_foreign_folder_even_with_overwrite(root, tmp_path, capsys):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "summary.json").write_text("{}")
    (mine / "overview.png").write_text("mine")
    for extra in ([], ["--overwrite"]):
        assert main(["map", "--data", str(root), "--out", str(mine), *extra]) == 2
        err = capsys.readouterr().err
        assert str(mine) in err and "empty or new folder" in err and "pass --overwrite" not in err
    assert sorted(p.name for p in mine.iterdir()) == ["overview.png", "summary.json"]


# ------------------------------------------------------------------ 4. a failed re-run leaves the result


def _own_drive(root, tmp_path, name="own", times=None, edit=None) -> tuple[Path, Path, Path]:
    """The dataset's frames as a user's drive: images named by their time and an INS JSON."""
    d = tmp_path / name
    (d / "images").mkdir(parents=True)
    records = []
    for k, rec in enumerate(_records(root)):
        t = times[k] if times else rec["time"]
        if t is None:
            continue
        shutil.copy(root / "train" / SEQ / "left_half" / f"{rec['time']}.jpg", d / "images" / f"{t}.jpg")
        records.append({"time": t, **{key: rec[key] for key in ("lon", "lat", "alt", "yaw", "pitch", "roll")}})
    if edit:
        edit(records)
    (d / "ins.json").write_text(json.dumps(records))
    return d / "images", d / "ins.json", root / "calib" / "calib_20230317_half.pkl"


def _map_argv(source, out, *extra):
    if isinstance(source, tuple):
        images, ins, calib = source
        return ["map", "--images", str(images), "--ins", str(ins), "--calib", str(calib), "--out", str(out), *extra]
    return ["map", "--data", str(source), "--out", str(out), *extra]


def _siblings(out: Path) -> list[str]:
    return sorted(p.name for p in out.parent.iterdir() if p.name != out.name and p.name.startswith(out.name))


@pytest.mark.slow
def test_class4_a_failed_or_gt_less_rerun_never_damages_or_mixes_with_the_result(root, tmp_path, monkeypatch):
    out = tmp_path / "m"
    assert main(_map_argv(root, out, "--end", "2")) == 0
    first = _tree(out)
    assert {"gt_map.npy", "gt_count.npy", "error.npy", "frames.csv", MANIFEST} <= set(first)
    s = out / "summary.json"
    json.loads(s.read_text(), parse_constant=lambda c: pytest.fail(f"summary.json holds {c}"))  # strict JSON

    real = infer_drive.frame_maps
    calls = []

    def fails_on_frame_2(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise DatasetError("frame 2: unreadable image (injected)")
        return real(*a, **k)

    monkeypatch.setattr(infer_drive, "frame_maps", fails_on_frame_2)
    assert main(_map_argv(root, out, "--overwrite", "--end", "2")) == 2
    assert _tree(out) == first and _siblings(out) == []  # not even frames.csv was touched
    monkeypatch.setattr(infer_drive, "frame_maps", real)

    from bevgs.mapping import outputs as map_outputs

    def disk_full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(map_outputs, "write_geotiff", disk_full)
    assert main(_map_argv(root, out, "--overwrite", "--end", "2")) == 2
    assert _tree(out) == first and _siblings(out) == []
    monkeypatch.undo()

    # a successful re-run on a drive without GT: no GT file of the older map survives
    (out / "my_notes.txt").write_text("mine")
    assert main(_map_argv(_own_drive(root, tmp_path), out, "--overwrite", "--end", "2")) == 0
    now = _tree(out)
    assert not {"gt_map.npy", "gt_count.npy", "error.npy"} & set(now)
    assert (out / "my_notes.txt").read_text() == "mine" and _siblings(out) == []
    listed = json.loads((out / MANIFEST).read_text())["files"]
    assert "my_notes.txt" not in listed and "map.npy" in listed and "gt_map.npy" not in listed
    assert json.loads((out / "summary.json").read_text())["accuracy"] is None


@pytest.mark.parametrize("failure", [ValueError("bad frame"), KeyboardInterrupt(),
                                     OutputError("x: cannot write: the disk is full")])
def test_class4_a_failed_run_leaves_the_old_folder_as_it_was(tmp_path, failure):
    out = tmp_path / "rec"
    with result_folder(out, "reconstruct", swap=True, log=lambda m: None) as d:
        for name in ("summary.json", "elevation.npy", "gaussians.ply"):
            atomic_write_text(d / name, "old")
    before = _tree(out)
    with pytest.raises(type(failure)):
        with result_folder(out, "reconstruct", overwrite=True, swap=True, log=lambda m: None) as d:
            assert d != out and d.parent == out.parent and d.name == f"rec.tmp-{os.getpid()}"
            atomic_write_text(d / "summary.json", "partial")
            raise failure
    assert _tree(out) == before and _siblings(out) == []


# ------------------------------------------------------------------ 5. two runs into one --out


def test_class5_a_second_run_into_the_same_folder_is_refused_naming_the_pid(root, tmp_path, capsys):
    out = tmp_path / "new"
    img = root / "train" / SEQ / "left_half" / f"{_records(root)[0]['time']}.jpg"
    argvs = [_map_argv(root, out), ["reconstruct", str(img), "--camera", "none.yaml", "--out", str(out)],
             ["eval", "--data", str(root), "--out", str(out)]]
    with result_folder(out, "map", swap=True, log=lambda m: None):  # this process is the first run
        for argv in argvs:
            assert main(argv) == 2
            err = capsys.readouterr().err
            assert f"{out}: another bevgs run (pid {os.getpid()})" in err, err
    assert not out.exists() and not list(tmp_path.glob(".new.lock"))  # the lock goes with its run

    # another process holding the lock (flock, its pid in the file)
    lock = tmp_path / ".new.lock"
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, sys, time\n"
        f"fd = os.open({str(lock)!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "os.write(fd, str(os.getpid()).encode())\n"
        "print('locked', flush=True)\n"
        "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        for argv in argvs[:2]:
            assert main(argv) == 2
            assert f"another bevgs run (pid {holder.pid})" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    with result_folder(out, "map", swap=True, log=lambda m: None) as d:  # free again
        atomic_write_text(d / "summary.json", "{}")
    assert (out / "summary.json").is_file()


def test_class5_the_lock_is_exclusive_between_open_files(tmp_path):
    from bevgs.outdir import FolderBusyError, folder_lock

    with folder_lock(tmp_path / "a"):
        with pytest.raises(FolderBusyError, match=rf"{tmp_path / 'a'}: another bevgs run \(pid {os.getpid()}\)"):
            with folder_lock(tmp_path / "a"):
                pass
        with folder_lock(tmp_path / "b"):  # another folder is another lock
            pass
    fd = os.open(tmp_path / ".a.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # released
    finally:
        os.close(fd)


# ------------------------------------------------------------------ 10. drive plausibility


def _jump(key, amount):
    def edit(records):
        records[1][key] += amount
        records[2][key] += amount
    return edit


@pytest.mark.parametrize("key, amount", [("lat", 0.009), ("lon", 0.0105), ("alt", 1e6)])
def test_class10_a_gnss_jump_is_refused_naming_both_frames(root, tmp_path, key, amount, capsys, monkeypatch):
    images, ins, calib = _own_drive(root, tmp_path, edit=_jump(key, amount))
    monkeypatch.setattr(MapAccumulator, "__init__", lambda *a, **k: pytest.fail("a map was allocated"))
    assert main(_map_argv((images, ins, calib), tmp_path / "m")) == 2
    err = capsys.readouterr().err
    t = [r["time"] for r in _records(root)]
    assert f"{t[0]}.jpg" in err and f"{t[1]}.jpg" in err and "m/s" in err and "--max-speed" in err
    assert not (tmp_path / "m").exists()
    if key != "alt":  # a jump sideways also makes a map mostly empty: refused before it is allocated
        drive = drive_from_images(images, ins, calib=calib)
        check_drive(drive, max_speed=1e9)
        with pytest.raises(DriveError, match=rf"frames far apart.*longest step is .* {t[0]}.*{t[1]}"):
            plan_grid(drive)
        with pytest.raises(DriveError, match=rf"more than --max-cells 100000.*{t[0]}.*{t[1]}"):
            plan_grid(drive, max_cells=100_000)


@pytest.mark.parametrize("times", [
    ["20230317065855.634", "20230317065855.834", "20230317065905.834"],  # 3 frames, a 10 s gap
    ["20230317065855.634", None, "20230317065857.634"],  # 2 frames 2 s apart
    ["100.0", "100.2", "103.0"],  # plain seconds
])
def test_class10_a_gap_in_a_short_drive_is_refused(root, tmp_path, times, capsys):
    images, ins, calib = _own_drive(root, tmp_path, times=times)
    assert main(_map_argv((images, ins, calib), tmp_path / "m")) == 2
    err = capsys.readouterr().err
    assert "gap(s) in time" in err and str(ins) in err and "--max-gap" in err
    drive = drive_from_images(images, ins, calib=calib)
    assert check_timing(drive.frames, max_gap=20.0)["max_dt_s"] > 1.0  # accepted when asked for


@pytest.mark.parametrize("name", ["nan", "inf", "-inf", "1e999"])
def test_class10_a_frame_time_that_is_not_finite_is_refused_naming_the_file(root, tmp_path, name, capsys):
    images, ins, calib = _own_drive(root, tmp_path, times=[name, "0.2", "0.4"])
    assert main(_map_argv((images, ins, calib), tmp_path / "m")) == 2
    err = capsys.readouterr().err
    assert f"{name}.jpg" in err and ("not a finite number" in err or "neither" in err), err
    with pytest.raises(DriveError, match=f"{name}.jpg"):
        drive_from_images(images, ins, calib=calib)


def test_class10_json_outputs_are_strict_with_missing_values_as_null(tmp_path):
    text = json_text({"a": float("nan"), "b": [float("inf"), 1.5], "c": np.float32("nan"), "d": np.arange(2),
                      "e": {"f": -math.inf}})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(c)) == \
        {"a": None, "b": [None, 1.5], "c": None, "d": [0, 1], "e": {"f": None}}


# ------------------------------------------------------------------ 11. INS CSV/JSON records validated


@pytest.mark.parametrize("fmt", ["csv", "json"])
@pytest.mark.parametrize("field, value, problem", [
    ("lat", "nan", "is not finite"), ("alt", "inf", "is not finite"), ("lat", 999, "outside the plausible range"),
    ("pitch", 89, "outside the plausible range"), ("lon", "east", "expected a number"),
    ("yaw", "", "is missing"), ("roll", 45, "outside the plausible range"), ("lon", 200, "outside the plausible"),
])
def test_class11_ins_csv_and_json_records_go_through_the_ins_validator(root, tmp_path, fmt, field, value, problem,
                                                                       capsys, monkeypatch):
    images, ins_json, calib = _own_drive(root, tmp_path)
    records = json.loads(ins_json.read_text())
    records[1][field] = value if fmt == "csv" or not isinstance(value, str) or value in ("east", "") else float(value)
    ins = ins_json.with_suffix(f".{fmt}")
    if fmt == "csv":
        keys = list(records[0])
        ins.write_text(",".join(keys) + "\n" + "".join(",".join(str(r[k]) for k in keys) + "\n" for r in records))
        where = "row 2 (line 3)"
    else:
        ins.write_text(json.dumps(records))  # json.dumps writes NaN / Infinity, as many tools do
        where = "record 1"
    monkeypatch.setattr(infer_drive, "frame_maps", lambda *a, **k: pytest.fail("a frame ran"))
    assert main(_map_argv((images, ins, calib), tmp_path / "m")) == 2
    err = capsys.readouterr().err
    assert f"{ins}: {where}" in err and field in err and problem in err, err
    with pytest.raises(DriveError, match=re.escape(where)):
        read_ins_file(ins, DriveError)


def test_class11_a_valid_csv_with_a_byte_order_mark_and_alt_m_is_read(root, tmp_path):
    images, ins_json, calib = _own_drive(root, tmp_path)
    records = json.loads(ins_json.read_text())
    ins = tmp_path / "ins.csv"
    keys = ["time", "lon", "lat", "alt_m", "yaw", "pitch", "roll"]
    ins.write_text("\ufeff" + ",".join(keys) + "\n" + "".join(
        ",".join(repr(r["alt"] / 1000.0) if k == "alt_m" else str(r[k]) for k in keys) + "\n" for r in records))
    got = read_ins_file(ins, DriveError)
    assert [r["time"] for r in got] == [r["time"] for r in records]
    assert [r["alt"] for r in got] == pytest.approx([r["alt"] for r in records])
    ins.write_text(ins.read_text() + ins.read_text().splitlines()[1] + "\n")  # the first frame again
    with pytest.raises(DriveError, match=rf"{ins}: records 0 and 3 have the same time"):
        read_ins_file(ins, DriveError)


@pytest.mark.parametrize("field, value, problem", [("yaw", float("nan"), "is not finite"),
                                                   ("pitch", 45.0, "outside the plausible range")])
def test_class11_an_index_pickle_as_ins_file_is_refused_as_the_dataset_refuses_it(root, tmp_path, field, value,
                                                                                 problem, capsys, monkeypatch):
    """An RSRD index pickle given as ``--ins`` goes through the one INS reader: a bad record
    is refused naming the file, the record and the field, as ``load_index`` names it (it was
    wrapped as an 'unreadable INS file' and cut at 200 characters)."""
    from bevgs.data.rsrd import load_index

    images, _, calib = _own_drive(root, tmp_path)
    records = _records(root)
    records[1][field] = value
    ins = tmp_path / "ins.pkl"
    ins.write_bytes(pickle.dumps(records))
    monkeypatch.setattr(infer_drive, "frame_maps", lambda *a, **k: pytest.fail("a frame ran"))
    assert main(_map_argv((images, ins, calib), tmp_path / "m")) == 2
    err = capsys.readouterr().err
    assert f"{ins}: record 1: '{field}'" in err and problem in err and "unreadable" not in err, err
    with pytest.raises(DatasetError) as dataset:
        load_index(ins)
    with pytest.raises(DriveError) as drive:
        read_ins_file(ins, DriveError)
    assert str(drive.value) == str(dataset.value)


def test_class11_the_camera_attitude_of_every_frame_is_checked_before_any_runs(root, tmp_path, monkeypatch, capsys):
    def tilt_last(records):
        records[2]["pitch"] = -29.0  # a plausible INS pitch, but the camera then looks 64 deg down

    images, ins, _ = _own_drive(root, tmp_path, edit=tilt_last)
    cam = tmp_path / "cam.yaml"
    cam.write_text("width: 960\nheight: 540\nfx: 1004.8\ncx: 498.2\ncy: 259.5\ncamera_height: 1.1\npitch_deg: 35\n")
    monkeypatch.setattr(infer_drive, "frame_maps", lambda *a, **k: pytest.fail("a frame ran"))
    code = main(["map", "--images", str(images), "--ins", str(ins), "--camera", str(cam), "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert code == 2 and "camera pitch" in err and str(ins) in err and _records(root)[2]["time"] in err, err


# ------------------------------------------------------------------ property: paths stay inside


VALID_TIMES = ["20230317065855.634", "20230317065855.834", "20230317065856.034"]
TRAVERSALS = ["/../../../../victim", "/../../../victim", "/../../..", "/..", "\\..\\..\\..", "/x", "/../../" + SEQ]
TIMES = st.one_of(
    st.builds(lambda a, b: a + b, st.sampled_from(VALID_TIMES + ["", "..", "/", "20230408000000.000"]),
              st.sampled_from(TRAVERSALS + ["", "\x00", "\u00e9", ".pkl", "/" + "a" * 300, "\n"])),
    st.text(max_size=30),
    st.sampled_from(["/etc/passwd", "/tmp/bevgs-victim", "..", "20230317065855.9", "20230317065855.635",
                     "\u0662" * 14 + ".634"]),
    st.sampled_from(VALID_TIMES))
PATHS = st.one_of(
    st.builds(lambda a, b: a + b, st.sampled_from(["dense/", "dense/../", "", "/", "other/", "dense//"]),
              st.one_of(st.sampled_from([SEQ, "..", ".", "", "/etc", "a/b", "../../../..", "../../../../tmp",
                                         SEQ + "/../../../..", "../../" + SEQ, ".hidden", "x"]),
                        st.text(max_size=20))),
    st.just("dense/" + SEQ))


def _watch_opens(monkeypatch, opened: list):
    """Record every path opened (``open``, ``io.open`` under ``Path.open``, ``os.open``), looked
    at (``os.stat``, under ``Path.exists``/``is_file``) or listed (``os.scandir``, under ``glob``)."""
    def track(f):
        def wrapper(file, *a, **k):
            if isinstance(file, (str, bytes, os.PathLike)):
                opened.append(os.fsdecode(os.fspath(file)))
            return f(file, *a, **k)
        return wrapper

    for module, name in ((builtins, "open"), (io, "open"), (os, "open"), (os, "stat"), (os, "scandir"),
                         (os, "listdir")):
        monkeypatch.setattr(module, name, track(getattr(module, name)))


@pytest.mark.slow
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(time=TIMES, path=PATHS, k=st.integers(0, 2))
@example(time=VALID_TIMES[0] + "/../../../../victim", path="dense/" + SEQ, k=0)
@example(time=VALID_TIMES[1], path="dense/../../../../tmp", k=1)
@example(time="/tmp/bevgs-victim", path="dense/" + SEQ, k=2)
@example(time=VALID_TIMES[0], path="dense/" + SEQ + "/../../../..", k=0)
def test_property_every_opened_path_stays_inside_the_root_and_every_run_ends_named(root, tmp_path, monkeypatch,
                                                                                   time, path, k):
    from bevgs.data.preprocess import preprocess_dataset

    original = _index(root).read_bytes()
    index = _edit_record(root, k, time=time, path=path)
    allowed = [os.path.realpath(p) for p in (root, sys.prefix, sys.base_prefix, "/proc", "/dev", "/sys")]
    opened = []

    def run(step):
        try:
            step()
        except InputError as e:  # a named error: it names a file of the dataset
            assert str(root) in str(e) or index.name in str(e), str(e)

    with monkeypatch.context() as m:
        _watch_opens(m, opened)
        run(lambda: [RSRDDataset(root, "train")[i] for i in range(3)])
        run(lambda: preprocess_dataset(root, ("train",)))
        run(lambda: check_drive(drive_from_dataset(root)))
    outside = [p for p in opened if not any(os.path.realpath(p) == a or os.path.realpath(p).startswith(a + os.sep)
                                            for a in allowed)]
    assert outside == [], (time, path, outside)
    _index(root).write_bytes(original)


INS_VALUES = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 12, 10 ** 12),
                       st.text(max_size=12), st.none(), st.booleans(), st.lists(st.integers(), max_size=2),
                       st.sampled_from(["nan", "inf", "-inf", "1e999", " 12.5 ", "", "0x10"]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fmt=st.sampled_from(["csv", "json"]), field=st.sampled_from(["lon", "lat", "alt", "alt_m", "yaw", "pitch",
                                                                   "roll", "time"]),
       value=INS_VALUES, row=st.integers(0, 2))
def test_property_ins_records_are_valid_or_refused_naming_file_row_and_field(tmp_path, fmt, field, value, row):
    from bevgs.validate import LIMITS, RECORD_FIELDS

    records = [{"time": f"{10 + 0.2 * k:.1f}", "lon": 121.2, "lat": 31.0, "alt": 31000.0, "yaw": 200.0,
                "pitch": 0.1, "roll": 0.5} for k in range(3)]
    if field == "alt_m":
        del records[row]["alt"]
    records[row][field] = value
    path = tmp_path / f"ins-{fmt}-{field}.{fmt}"
    if fmt == "csv":
        keys = sorted({k for r in records for k in r})
        path.write_text(",".join(keys) + "\n" + "".join(
            ",".join(str(r.get(k, "")).replace(",", ";").replace("\n", " ").replace("\r", " ") for k in keys) + "\n"
            for r in records))
    else:
        path.write_text(json.dumps(records))
    try:
        out = read_ins_file(path, DriveError)
    except DriveError as e:
        msg = str(e)
        assert str(path) in msg, msg
        assert "unreadable" in msg or "same time" in msg or f"{'row' if fmt == 'csv' else 'record'} " in msg, msg
        return
    assert len(out) == 3
    for r in out:
        assert isinstance(r["time"], str)
        for k in ("lon", "lat", "alt", "yaw", "pitch", "roll"):
            assert math.isfinite(r[k]) and LIMITS[RECORD_FIELDS[k][1]].contains(r[k]), (k, r[k])

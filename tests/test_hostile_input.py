"""Hostile and broken input: every case is refused with a clear message, bounded in memory,
and nothing wrong is written (issue #14). Each test is named after what it checks."""

from __future__ import annotations

import errno
import json
import os
import pickle
import shutil
import stat
import sys
import tracemalloc

import numpy as np
import pytest
import torch
from PIL import Image

from bevgs.config import DataConfig
from bevgs.data import DatasetError, RSRDDataset
from bevgs.data.pcd import PCDError, read_pcd, write_pcd
from bevgs.fileio import OutputError, UnsafePickleError, atomic_save_pickle, atomic_write_text, safe_pickle_load
from bevgs.infer.camera_file import CameraFileError, load_camera_file, load_ins_record
from bevgs.validate import LIMITS, InputError

MiB = 1 << 20


@pytest.fixture
def root(synth_root, tmp_path):
    """A private, writable copy of the synthetic dataset (without point clouds)."""
    dst = tmp_path / "ds"
    shutil.copytree(synth_root, dst, ignore=shutil.ignore_patterns("*.pcd"))
    return dst


def _index(root, split="train"):
    return sorted((root / "filenames" / split).glob("*.pkl"))[0]


def _calib(root):
    return next((root / "calib").glob("*.pkl"))


def _peak_bytes(fn):
    """(result or exception, peak bytes Python and NumPy allocated while running ``fn``)."""
    tracemalloc.start()
    try:
        try:
            out = fn()
        except Exception as e:  # noqa: BLE001 - returned for the caller to check
            out = e
        return out, tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


class _Call:
    """A pickle that calls ``fn(*args)`` on load (what a hostile file can ask for)."""

    def __init__(self, fn, *args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return self.fn, self.args


# ------------------------------------------------------------------ 1. the unpickler is bounded


def test_bytearray_bomb_in_an_index_is_refused_before_allocating_and_described_by_size(root):
    path = _index(root)
    path.write_bytes(pickle.dumps([{"time": _Call(bytearray, 10 ** 9)}]))
    assert path.stat().st_size < 1000
    err, peak = _peak_bytes(lambda: RSRDDataset(root, "train"))
    assert isinstance(err, UnsafePickleError) and peak < 20 * MiB
    assert "bytearray(1000000000)" in str(err) and len(str(err)) < 400


def test_reconstruct_of_250m_floats_as_calibration_K_is_refused_before_allocating(root):
    from numpy._core.multiarray import _reconstruct

    d = safe_pickle_load(_calib(root))
    d["K"] = _Call(_reconstruct, np.ndarray, (250_000_000,), b"f")
    _calib(root).write_bytes(pickle.dumps(d))
    err, peak = _peak_bytes(lambda: RSRDDataset(root, "train"))
    assert isinstance(err, UnsafePickleError) and "shape (250000000,)" in str(err)
    assert peak < 20 * MiB


def test_calling_numpy_ndarray_directly_to_allocate_is_refused(tmp_path):
    p = tmp_path / "a.pkl"
    p.write_bytes(pickle.dumps(_Call(np.ndarray, (10 ** 9,))))
    with pytest.raises(InputError):
        safe_pickle_load(p)


def test_a_1000_deep_nested_record_field_is_refused_without_a_recursion_error(root):
    deep = []
    for _ in range(1000):
        deep = [deep]
    records = safe_pickle_load(_index(root))
    records[0]["yaw"] = deep
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(10_000)  # only to write the file
    try:
        data = pickle.dumps(records)
    finally:
        sys.setrecursionlimit(limit)
    _index(root).write_bytes(data)
    with pytest.raises(UnsafePickleError, match="nested more than 32 deep"):
        RSRDDataset(root, "train")


def test_shared_reference_expansion_is_refused_before_anything_walks_it(tmp_path):
    x = [0.0] * 10
    for _ in range(12):  # 10^13 elements when expanded, 300 bytes on disk
        x = [x] * 10
    p = tmp_path / "laughs.pkl"
    p.write_bytes(pickle.dumps({"K": x}))
    with pytest.raises(UnsafePickleError, match="more than 10000000 items"):
        safe_pickle_load(p)


def test_a_pickle_that_holds_itself_is_refused(tmp_path):
    a = []
    a.append(a)
    p = tmp_path / "loop.pkl"
    p.write_bytes(pickle.dumps(a))
    with pytest.raises(UnsafePickleError, match="holds itself"):
        safe_pickle_load(p)


def test_object_arrays_are_refused(tmp_path):
    p = tmp_path / "obj.pkl"
    p.write_bytes(pickle.dumps(np.array([1, "a"], dtype=object)))
    with pytest.raises(UnsafePickleError, match="object"):
        safe_pickle_load(p)


@pytest.mark.parametrize("protocol", [0, 2, 3, 4, 5])
def test_plain_data_of_every_pickle_protocol_still_loads(tmp_path, protocol):
    obj = [np.arange(12, dtype=np.float32).reshape(3, 4), np.ones((2, 2), bool), {"K": np.eye(3), "B": 118.9},
           np.float64(2.5), bytearray(b"ab"), {1, 2}, complex(1, 2), "text"]
    p = tmp_path / "ok.pkl"
    p.write_bytes(pickle.dumps(obj, protocol=protocol))
    got = safe_pickle_load(p)
    assert np.array_equal(got[0], obj[0]) and got[0].dtype == np.float32 and got[2]["B"] == 118.9
    assert got[3] == 2.5 and got[4] == bytearray(b"ab") and got[5] == {1, 2} and got[7] == "text"


def test_an_oversized_pickle_file_is_refused_by_its_size(tmp_path, monkeypatch):
    from bevgs import fileio

    monkeypatch.setitem(fileio.PICKLE_LIMITS, "file_bytes", 1000)
    p = tmp_path / "big.pkl"
    p.write_bytes(pickle.dumps(list(range(1000))))
    with pytest.raises(UnsafePickleError, match="more than"):
        safe_pickle_load(p)


# ------------------------------------------------------------------ 2. NaN, inf and impossible values


BASE_CAMERA = {"width": 960, "height": 540, "fx": 1000.0, "cx": 498.0, "cy": 260.0, "pitch_deg": 19.0}


@pytest.mark.parametrize("key", ["pitch_deg", "fx", "cx", "cy", "roll_deg", "baseline", "camera_height", "width"])
@pytest.mark.parametrize("value", [".nan", ".inf", "-.inf"])
def test_non_finite_camera_file_values_are_refused_naming_the_key(tmp_path, key, value):
    text = "".join(f"{k}: {v}\n" for k, v in {**BASE_CAMERA, key: value}.items())
    p = tmp_path / "cam.yaml"
    p.write_text(text)
    with pytest.raises(CameraFileError, match=rf"cam.yaml: '{key}' = -?(nan|inf) is not finite: expected"):
        load_camera_file(p)


@pytest.mark.parametrize("edit, message", [
    ({"width": 960.5}, "'width' = 960.5 is not a whole number"),
    ({"width": True}, "'width' must be a number"),
    ({"fx": 5.0}, r"'fx' = 5.0 is outside the plausible range: expected a finite number in \[50, 20000\] px"),
    ({"cx": 5000.0}, "'K cx' = 5000.0 is outside the plausible range"),
    ({"baseline": 0.0}, r"'baseline' = 0.0 is outside the plausible range: expected a finite number in \[0.01, 2\]"),
    ({"pitch_deg": 75.0}, r"'pitch_deg' = 75.0 is outside the plausible range: .*\(-10, 60\] deg"),
    ({"K": [[1000, 0, 498], [0, 1000, 260], [0, 0, ".nan"]]}, "'K' must be a 3x3 matrix of numbers"),
    ({"K": [[1000, 0, 498], [0, 1000, 260], [0, 0, float("nan")]]}, "'K' holds non-finite values"),
])
def test_implausible_camera_file_values_are_refused_with_the_range(tmp_path, edit, message):
    p = tmp_path / "cam.json"
    d = {**BASE_CAMERA, **edit}
    p.write_text(json.dumps(d))
    with pytest.raises(CameraFileError, match=message):
        load_camera_file(p)


def test_a_valid_camera_file_still_loads(tmp_path):
    p = tmp_path / "cam.json"
    p.write_text(json.dumps({**BASE_CAMERA, "baseline": 0.12, "camera_height": 1.3}))
    spec = load_camera_file(p)
    assert spec.width == 960 and isinstance(spec.width, int) and spec.baseline == 0.12


def _edit_first_record(root, **values):
    path = _index(root)
    records = safe_pickle_load(path)
    records[0].update(values)
    atomic_save_pickle(path, records)
    return records[0]["time"]


def test_nan_ins_pitch_in_an_index_record_is_refused_naming_file_record_and_key(root):
    _edit_first_record(root, pitch=float("nan"))
    with pytest.raises(DatasetError, match=r"record 0: 'pitch' = nan is not finite: expected .*\[-30, 30\] deg"):
        RSRDDataset(root, "train")


def test_ins_pitch_of_70_degrees_is_refused(root):
    _edit_first_record(root, pitch=70.0)
    with pytest.raises(DatasetError, match="'pitch' = 70.0 is outside the plausible range"):
        RSRDDataset(root, "train")


def test_a_frame_whose_camera_would_look_up_is_refused_naming_the_frame(root):
    """INS pitch within range, but calibration + INS give a camera pitch no road camera has."""
    d = safe_pickle_load(_calib(root))
    from bevgs.frames import rot_x

    d["R"] = rot_x(np.deg2rad(-60)) @ d["R"]  # the mount tilted 60 deg up
    atomic_save_pickle(_calib(root), d)
    with pytest.raises(DatasetError, match="camera pitch .* is outside the plausible range"):
        RSRDDataset(root, "train")


def test_a_reflection_as_calibration_R_is_refused(root):
    d = safe_pickle_load(_calib(root))
    d["R"] = d["R"] * np.array([1.0, 1.0, -1.0])  # a flipped axis: orthonormal, det -1
    atomic_save_pickle(_calib(root), d)
    with pytest.raises(DatasetError, match=r"'R' is a reflection \(det -1.0000\)"):
        RSRDDataset(root, "train")


@pytest.mark.parametrize("key, value, message", [
    ("B", float("nan"), "'B' holds non-finite values"),
    ("B", 0.1188, r"'B' = 0.1188 is outside the plausible range: .*\[10, 2000\] mm"),
    ("K", np.full((3, 3), np.inf), "'K' holds non-finite values"),
    ("T", np.array([0.0, 1e9, 0.0]), r"'T\[1\]' = 1000000000.0 is outside the plausible range"),
    ("Width", float("nan"), "'Width' = nan is not finite"),
])
def test_non_finite_or_implausible_calibration_values_are_refused(root, key, value, message):
    d = safe_pickle_load(_calib(root))
    d[key] = value
    atomic_save_pickle(_calib(root), d)
    with pytest.raises(DatasetError, match=message):
        RSRDDataset(root, "train")


def test_an_ins_yaw_of_north_is_a_message_naming_the_key(tmp_path, root):
    from bevgs.infer.camera_file import camera_from_rsrd

    p = tmp_path / "ins.json"
    p.write_text(json.dumps({"yaw": "north", "pitch": 0.0, "roll": 0.0}))
    with pytest.raises(CameraFileError, match="INS record key 'yaw' is str"):
        load_ins_record(p)
    with pytest.raises(CameraFileError, match="key 'yaw' is str"):
        camera_from_rsrd(_calib(root), {"yaw": "north", "pitch": 0.0, "roll": 0.0})


def test_ground_truth_with_nan_in_a_valid_cell_is_refused(root):
    from bevgs.data.rsrd import load_gt

    path = sorted((root / "preprocessed" / "train").glob("*.pkl"))[0]
    gt, mask = safe_pickle_load(path)
    gt[mask.nonzero()[0][0], mask.nonzero()[1][0]] = np.nan
    atomic_save_pickle(path, [gt, mask])
    with pytest.raises(DatasetError, match="masked cell"):
        load_gt(path)


def test_limits_are_generous_enough_for_every_synthetic_frame(synth_root):
    """The ranges hold the data they must hold: every frame of the synthetic set loads."""
    for split in ("train", "test"):
        ds = RSRDDataset(synth_root, split, DataConfig(skip_bad=True))
        assert len(ds.skipped) == 0 and len(ds) > 0
    assert LIMITS["camera_pitch_deg"].contains(24.0) and LIMITS["ins_pitch_deg"].contains(-5.0)


# ------------------------------------------------------------------ 3. point clouds


def _pcd(tmp_path, header: str, body: bytes = b"", name="a.pcd"):
    p = tmp_path / name
    p.write_bytes(header.encode() + body)
    return p


HEAD = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n"


def test_a_pcd_header_announcing_fewer_points_than_the_data_is_refused(tmp_path):
    pts = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    p = _pcd(tmp_path, HEAD.format(n=10), pts.tobytes())
    with pytest.raises(PCDError, match="longer than its header says: header says 10 points .* 1200 bytes"):
        read_pcd(p)


def test_a_pcd_whose_points_disagree_with_width_times_height_is_refused(tmp_path):
    p = _pcd(tmp_path, HEAD.format(n=10).replace("WIDTH 10", "WIDTH 5"), np.zeros((10, 3), np.float32).tobytes())
    with pytest.raises(PCDError, match="POINTS 10 but WIDTH x HEIGHT = 5 x 1"):
        read_pcd(p)


@pytest.mark.parametrize("points, message", [
    (np.zeros((0, 3)), "the point cloud has no points"),
    (np.full((50, 3), np.nan), "none of the cloud's 50 points is finite"),
    (np.full((50, 3), 1e30), "none of the cloud's 50 points is finite and within"),
])
def test_empty_all_nan_and_far_clouds_are_refused(tmp_path, points, message):
    write_pcd(tmp_path / "c.pcd", points)
    with pytest.raises(PCDError, match=message):
        read_pcd(tmp_path / "c.pcd")


def test_nan_points_are_dropped_and_the_rest_kept(tmp_path):
    pts = np.random.default_rng(1).normal(size=(20, 3))
    pts[::2] = np.nan
    write_pcd(tmp_path / "c.pcd", pts, binary=False)
    np.testing.assert_allclose(read_pcd(tmp_path / "c.pcd"), pts[1::2], atol=1e-6)


def test_a_pcd_with_2_byte_floats_is_refused_with_a_message(tmp_path):
    p = _pcd(tmp_path, HEAD.format(n=1).replace("SIZE 4 4 4", "SIZE 2 2 2"), b"\0" * 6)
    with pytest.raises(PCDError, match="TYPE F SIZE 2; expected F with SIZE 4 or 8"):
        read_pcd(p)


def test_a_pcd_count_shorter_than_fields_is_refused_with_a_message(tmp_path):
    p = _pcd(tmp_path, HEAD.format(n=1).replace("COUNT 1 1 1", "COUNT 1 1"), b"\0" * 12)
    with pytest.raises(PCDError, match="COUNT has 2 entries for 3 FIELDS"):
        read_pcd(p)


def test_preprocess_skips_unusable_clouds_with_the_reason_and_writes_no_gt(synth_root, tmp_path):
    from bevgs.data.preprocess import preprocess_dataset

    root = tmp_path / "ds"
    shutil.copytree(synth_root, root)
    pcds = sorted(root.glob("*/*/pcd/*.pcd"))
    write_pcd(pcds[0], np.full((10, 3), np.nan))  # all NaN
    write_pcd(pcds[1], np.array([[0.0, -50.0, 0.0]]))  # finite, but nowhere near the road
    bad = {p.stem for p in pcds[:2]}
    for split in ("train", "test"):
        for t in bad:
            (root / "preprocessed" / split / f"{t}.pkl").unlink(missing_ok=True)
    stats = preprocess_dataset(root)
    assert len(stats["skipped"]) == 2 and stats["written"] == len(pcds) - 2
    assert any("none of the cloud's 10 points is finite" in r for r in stats["skipped"])
    assert any("none of its points falls in the ROI" in r for r in stats["skipped"])
    assert not any((root / "preprocessed" / s / f"{t}.pkl").exists() for s in ("train", "test") for t in bad)


# ------------------------------------------------------------------ 4. images


def _grey16(path, shape=(540, 960)):
    Image.fromarray(np.full(shape, 30000, np.uint16)).save(path)
    assert Image.open(path).mode.startswith("I")


def test_a_16_bit_grey_png_is_refused_not_clipped_to_white(tmp_path):
    from bevgs.data.rsrd import load_image
    from bevgs.infer.reconstruct import load_user_image

    p = tmp_path / "grey16.png"
    _grey16(p)
    with pytest.raises(InputError, match=r"grey16.png: a 16-bit image \(mode 'I;16'\); expected an 8-bit"):
        load_user_image(p)
    with pytest.raises(DatasetError, match="16-bit image"):
        load_image(p, (960, 540))


def test_an_8_bit_grey_image_is_still_read(tmp_path):
    from bevgs.infer.reconstruct import load_user_image

    p = tmp_path / "grey8.png"
    Image.fromarray(np.full((54, 96), 100, np.uint8)).save(p)
    assert np.asarray(load_user_image(p))[0, 0].tolist() == [100, 100, 100]


# ------------------------------------------------------------------ 5. outputs


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o002, 0o664), (0o077, 0o600)])
def test_written_files_honour_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / "a.txt", "x")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == mode


def test_a_full_disk_is_reported_and_leaves_no_partial_file(tmp_path, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputError, match="a.txt: cannot write: the disk is full"):
        atomic_write_text(tmp_path / "a.txt", "x" * 1000)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root may write anywhere")
def test_an_unwritable_folder_is_reported_as_permission_denied(tmp_path):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o500)
    try:
        with pytest.raises(OutputError, match="permission denied"):
            atomic_write_text(d / "a.txt", "x")
    finally:
        d.chmod(0o700)


def test_a_permission_error_while_writing_is_reported_and_leaves_no_partial_file(tmp_path, monkeypatch):
    import tempfile

    def denied(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", denied)
    with pytest.raises(OutputError, match="a.txt: cannot write: permission denied"):
        atomic_write_text(tmp_path / "a.txt", "x")
    assert list(tmp_path.iterdir()) == []


def test_a_file_in_the_way_of_a_folder_is_reported(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="a part of the path exists and is not a folder"):
        atomic_write_text(tmp_path / "f" / "a.txt", "x")
    with pytest.raises(OutputError, match="/dev/null/x/a.txt: cannot write: a part of the path"):
        atomic_write_text("/dev/null/x/a.txt", "x")


def _fake_result(folder, names=("summary.json", "render_left.png", "gaussians.ply")):
    from bevgs.outdir import result_folder

    with result_folder(folder, "reconstruct", overwrite=True, log=lambda m: None):
        for n in names:
            atomic_write_text(folder / n, "old")


@pytest.mark.parametrize("out, message", [
    ("", "--out is empty"),
    ("/dev/null/x", "cannot write: /dev/null is not a folder"),
])
def test_output_folders_that_cannot_be_written_are_refused_up_front(out, message):
    from bevgs.outdir import result_folder

    with pytest.raises(OutputError, match=message):
        with result_folder(out, "reconstruct"):
            pass


def test_an_existing_file_as_out_is_refused(tmp_path):
    from bevgs.outdir import result_folder

    (tmp_path / "f").write_text("x")
    with pytest.raises(OutputError, match="f: exists and is not a folder"):
        with result_folder(tmp_path / "f", "eval"):
            pass


def test_out_into_an_earlier_result_needs_overwrite(tmp_path):
    from bevgs.outdir import result_folder

    _fake_result(tmp_path / "rec")
    with pytest.raises(OutputError, match="holds an earlier 'reconstruct' result; pass --overwrite"):
        with result_folder(tmp_path / "rec", "reconstruct"):
            pass
    assert (tmp_path / "rec" / "summary.json").read_text() == "old"  # untouched


def test_overwrite_removes_what_bevgs_wrote_and_leaves_unknown_files_saying_so(tmp_path):
    from bevgs.outdir import MANIFEST, result_folder

    rec = tmp_path / "rec"
    _fake_result(rec)
    (rec / "my_notes.txt").write_text("mine")
    said = []
    with result_folder(rec, "reconstruct", overwrite=True, log=said.append) as out:
        atomic_write_text(out / "summary.json", "new")
    assert sorted(p.name for p in rec.iterdir()) == sorted([MANIFEST, "my_notes.txt", "summary.json"])
    assert (rec / "summary.json").read_text() == "new"  # no stale render or PLY beside it
    assert any("removed 3 file(s)" in s for s in said) and any("left alone: my_notes.txt" in s for s in said)
    assert json.loads((rec / MANIFEST).read_text())["files"] == ["summary.json"]


def test_an_earlier_result_without_a_manifest_is_recognised_by_its_files(tmp_path):
    from bevgs.outdir import result_folder

    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "metrics.json").write_text("{}")
    with pytest.raises(OutputError, match=r"earlier eval result \(metrics.json\)"):
        with result_folder(tmp_path / "ev", "eval"):
            pass


def test_a_hostile_manifest_cannot_remove_files_outside_the_folder(tmp_path):
    from bevgs.outdir import MANIFEST, result_folder

    (tmp_path / "precious.txt").write_text("keep")
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / MANIFEST).write_text(json.dumps({"command": "reconstruct", "files": ["../precious.txt"]}))
    with result_folder(tmp_path / "rec", "reconstruct", overwrite=True, log=lambda m: None):
        pass
    assert (tmp_path / "precious.txt").read_text() == "keep"


def test_eval_says_which_frames_had_no_valid_gt_instead_of_dropping_them_silently(capsys):
    from bevgs.commands.eval import _empty_note

    _empty_note({"n_skipped_empty": 2})
    assert "2 frame(s) have no valid GT cell and are not in the averages" in capsys.readouterr().out
    _empty_note({"n_skipped_empty": 0})
    assert capsys.readouterr().out == ""


# ------------------------------------------------------------------ 6. messages instead of tracebacks


def test_a_truncated_safetensors_model_is_a_message(tmp_path):
    from bevgs.model.model_file import ModelFileError, export_model, read_model_file
    from bevgs.config import get_preset

    path = export_model(torch.nn.Linear(3, 2), get_preset("cpu"), tmp_path / "m.safetensors")
    path.write_bytes(path.read_bytes()[:-7])
    with pytest.raises(ModelFileError, match="m.safetensors: not a readable safetensors file"):
        read_model_file(path)


def test_a_model_file_with_nan_weights_is_refused(tmp_path):
    from bevgs.model.model_file import ModelFileError, export_model, read_model_file
    from bevgs.config import get_preset

    lin = torch.nn.Linear(3, 2)
    with torch.no_grad():
        lin.weight[0, 0] = float("nan")
    path = export_model(lin, get_preset("cpu"), tmp_path / "m.safetensors")
    with pytest.raises(ModelFileError, match="weight 'weight' .* NaN or inf"):
        read_model_file(path)


@pytest.mark.parametrize("argv, message", [
    (["--video-frames", "0"], "--video-frames: 0 is outside"),
    (["--next-distance", "nan"], "--next-distance: nan is not a finite number"),
    (["--next-distance", "-1"], "--next-distance: -1 is not a finite number"),
    (["--refine", "-3"], "--refine: -3 is outside"),
])
def test_bad_numeric_options_are_refused_by_the_parser(argv, message, capsys):
    from bevgs.cli import main

    with pytest.raises(SystemExit) as e:
        main(["reconstruct", "x.jpg", "--out", "o", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_cli_bad_input_exits_2_internal_errors_exit_1_and_debug_shows_the_traceback(monkeypatch, capsys, tmp_path):
    from bevgs import cli
    from bevgs.commands import inspect as inspect_cmd

    def boom(args):
        raise KeyError("internal")

    monkeypatch.setattr(inspect_cmd, "run", boom)
    assert cli.main(["inspect", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "internal error (KeyError" in err and "Traceback" not in err and "--debug" in err
    assert cli.main(["inspect", str(tmp_path), "--debug"]) == 1
    assert "Traceback" in capsys.readouterr().err

    def bad(args):
        raise CameraFileError("cam.yaml: 'fx' = nan is not finite")

    monkeypatch.setattr(inspect_cmd, "run", bad)
    assert cli.main(["inspect", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == "bevgs inspect: error: cam.yaml: 'fx' = nan is not finite"


def test_reconstruct_with_a_nan_camera_file_is_a_message_and_writes_nothing(tmp_path, capsys):
    from bevgs.cli import main

    cam = tmp_path / "cam.yaml"
    cam.write_text("".join(f"{k}: {v}\n" for k, v in {**BASE_CAMERA, "pitch_deg": ".nan"}.items()))
    img = tmp_path / "road.png"
    Image.fromarray(np.zeros((540, 960, 3), np.uint8)).save(img)
    assert main(["reconstruct", str(img), "--camera", str(cam), "--out", str(tmp_path / "rec")]) == 2
    assert "'pitch_deg' = nan is not finite" in capsys.readouterr().err
    assert not (tmp_path / "rec").exists()  # not even an empty folder


def test_reconstruct_into_an_earlier_result_is_refused_before_any_work(tmp_path, capsys):
    from bevgs.cli import main

    _fake_result(tmp_path / "rec")
    assert main(["reconstruct", "missing.jpg", "--camera", "none.yaml", "--out", str(tmp_path / "rec")]) == 2
    assert "pass --overwrite" in capsys.readouterr().err


# ------------------------------------------------------------------ 7. quiet defaults


@pytest.mark.slow
def test_inspect_works_on_a_dataset_with_only_a_test_split(root, tmp_path, capsys):
    from bevgs.cli import main

    shutil.rmtree(root / "filenames" / "train")
    assert main(["inspect", str(root), "--figures", "1", "--out", str(tmp_path / "insp")]) == 0
    assert list((tmp_path / "insp").glob("*_gt.png"))


def test_inspect_reports_skipped_frames_with_their_reasons_on_the_console_and_exits_2(root, tmp_path, capsys):
    from bevgs.cli import main

    d = safe_pickle_load(_calib(root))
    d["R"] = d["R"] * np.array([1.0, 1.0, -1.0])
    atomic_save_pickle(_calib(root), d)
    assert main(["inspect", str(root), "--figures", "0", "--out", str(tmp_path / "insp")]) == 2
    out = capsys.readouterr()
    assert "skipped: " in out.out and "is a reflection" in out.out and "frame(s) skipped" in out.err


def test_two_calibration_files_for_one_date_are_reported(root):
    cal = _calib(root)
    shutil.copy(cal, cal.with_name(cal.name.replace("_half", "_2_half")))
    with pytest.raises(DatasetError, match=r"2 calibration files for date \d{8} .*: calib_\d{8}_half.pkl, "
                                           r"calib_\d{8}_2_half.pkl"):
        RSRDDataset(root, "train")


class _Tiny(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.head = torch.nn.Conv2d(3, 1, 1)

    def forward(self, image, K, R_vert2cam):
        return {"elevation": torch.nn.functional.adaptive_avg_pool2d(self.head(image), (164, 64)).squeeze(1)}


class _Roads(torch.utils.data.Dataset):
    def __len__(self):
        return 4

    def __getitem__(self, i):
        g = torch.Generator().manual_seed(i)
        return {"image": torch.rand(3, 8, 16, generator=g), "K": torch.eye(3), "R_vert2cam": torch.eye(3),
                "ele_gt": torch.zeros(164, 64), "valid": torch.ones(164, 64, dtype=torch.bool)}


def test_resume_with_another_batch_size_or_lr_is_refused_unless_overridden_and_then_recorded(tmp_path):
    from bevgs.config import get_preset
    from bevgs.train import Trainer
    from bevgs.train.geometry import GeometryTask
    from bevgs.train.resume import ResumeError, allow_overrides
    from bevgs.train.trainer import write_run_info

    cfg = get_preset("cpu")
    cfg.train.epochs, cfg.train.batch_size = 1, 2
    Trainer(_Tiny(), GeometryTask(), cfg, tmp_path, _Roads(), progress=False).fit()
    saved = (tmp_path / "config.json").read_text()

    changed = get_preset("cpu")
    changed.train.epochs, changed.train.batch_size, changed.train.lr = 2, 4, 5e-3
    again = Trainer(_Tiny(), GeometryTask(), changed, tmp_path, _Roads(), progress=False)
    with pytest.raises(ResumeError, match=r"train.batch_size 2 -> 4, train.lr 0.001 -> 0.005\); .* Pass --override"):
        again.resume()
    assert (tmp_path / "config.json").read_text() == saved  # nothing rewritten

    longer = get_preset("cpu")
    longer.train.epochs, longer.train.batch_size = 3, 2  # more epochs: always allowed
    Trainer(_Tiny(), GeometryTask(), longer, tmp_path, _Roads(), progress=False).resume()

    with allow_overrides(True):
        again.resume()
    res = again.fit()
    info = write_run_info(again, res, {}, 0.0, argv=["test"])
    assert info["overrides"] == [{"epoch": 1, "changes": {"train.batch_size": [2, 4], "train.lr": [0.001, 0.005]}}]
    assert json.loads((tmp_path / "run.json").read_text())["overrides"] == info["overrides"]

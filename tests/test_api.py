"""The Python API (``import bevgs``): the same results as the command line, and light to import."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import bevgs
from bevgs.cli import main
from bevgs.data.rsrd import load_index


def _frame(root: Path):
    """(image, calibration, index chunk, the frame's record) of a drive's second frame."""
    idx = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    records = load_index(idx)
    rec = records[1]
    seq = rec["path"].split("/", 1)[1]
    calib = next((root / "calib").glob(f"calib_{rec['time'][:8]}_half.pkl"))
    return root / "train" / seq / "left_half" / f"{rec['time']}.jpg", calib, idx, rec, records


@pytest.mark.slow
def test_import_bevgs_loads_no_torch_until_a_name_is_used():
    code = ("import sys, bevgs; assert 'torch' not in sys.modules, 'import bevgs pulled in torch'; "
            "bevgs.rasterize; assert 'torch' in sys.modules; print(sorted(bevgs.__all__))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "reconstruct" in out and "load_model" in out
    with pytest.raises(AttributeError, match="no attribute 'reconstruction'"):
        bevgs.reconstruction  # noqa: B018


@pytest.mark.slow
@pytest.mark.parametrize("plane", ["car", "track"])
def test_reconstruct_gives_what_the_command_writes(synth_root, shipped, tmp_path, plane):
    image, calib, idx, rec, records = _frame(synth_root)
    got = bevgs.reconstruct(image, calib=calib, ins=rec, model=shipped, plane=plane, drive=records)
    args = ["reconstruct", str(image), "--calib", str(calib), "--index", str(idx), "--out", str(tmp_path / "cli"),
            "--video-frames", "1"]
    assert main(args + (["--track-plane"] if plane == "track" else [])) == 0
    want = np.load(tmp_path / "cli" / "elevation.npy")
    np.testing.assert_array_equal(np.isnan(got.elevation), np.isnan(want))
    np.testing.assert_allclose(got.elevation, want, atol=1e-5, equal_nan=True)
    assert got.elevation.shape == (164, 64) and got.uncertainty.shape == (164, 64)
    assert got.plane == plane and ("track_plane" in got.meta) == (plane == "track")
    written = {p.name for p in got.save(tmp_path / "api", video_frames=1)}
    assert written == {p.name for p in (tmp_path / "cli").iterdir() if not p.name.startswith(".")}
    np.testing.assert_array_equal(np.load(tmp_path / "api" / "elevation.npy"), got.elevation)


@pytest.mark.slow
def test_reconstruct_with_a_camera_file_and_the_gaussians_in_metres(synth_root, shipped):
    image, *_ = _frame(synth_root)
    rec = bevgs.reconstruct(image, camera=Path(__file__).parents[1] / "examples" / "camera.yaml", model=shipped)
    assert np.isfinite(rec.elevation).mean() > 0.5
    means = rec.gaussians.means.numpy()
    assert means.shape[-1] == 3 and np.all(means[:, 2] > 2.0) and np.all(means[:, 2] < 7.2)  # z: the ROI, metres
    assert rec.grid["cell_cm"] == pytest.approx(3.0)


@pytest.mark.slow
def test_reconstruct_names_what_is_wrong(synth_root, shipped):
    image, calib, _, rec, _ = _frame(synth_root)
    with pytest.raises(ValueError, match="unknown plane 'tracks'.*'track-past'"):
        bevgs.reconstruct(image, calib=calib, ins=rec, model=shipped, plane="tracks")
    with pytest.raises(bevgs.api.CameraFileError, match="reads the other frames of the drive: give calib=, ins= and drive="):
        bevgs.reconstruct(image, calib=calib, ins=rec, model=shipped, plane="track")
    with pytest.raises(bevgs.api.CameraFileError, match="no camera"):
        bevgs.reconstruct(image, model=shipped)
    with pytest.raises(bevgs.api.CameraFileError, match="not both"):
        bevgs.reconstruct(image, camera="examples/camera.yaml", calib=calib, ins=rec, model=shipped)

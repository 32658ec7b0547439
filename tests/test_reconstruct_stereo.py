"""``bevgs reconstruct --sources right``: the model's shape on the plane the stereo sweep
measures (``bevgs.infer.stereo``)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID
from bevgs.infer.reconstruct import Reconstruction
from bevgs.infer.stereo import StereoPlane, apply_stereo_plane
from bevgs.model.baselines import plane_coefficients
from bevgs.render import GridGaussians


def _frame(root):
    index = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    rec = min(pickle.loads(index.read_bytes()), key=lambda r: r["time"])
    seq = rec["path"].split("/", 1)[1]
    left = root / "train" / seq / "left_half" / f"{rec['time']}.jpg"
    return left, root / "train" / seq / "right_half" / f"{rec['time']}.jpg", \
        root / "calib" / f"calib_{rec['time'][:8]}_half.pkl", index


def fit_grid_plane(elevation, mask):
    """(a, b, c) of the least-squares plane a + b x + c z of a [164, 64] map over ``mask``."""
    return plane_coefficients(torch.as_tensor(np.asarray(elevation, dtype=np.float64))[None],
                              torch.as_tensor(mask)[None])[0].numpy()


def _bumpy():
    x, z = GEOMETRY_GRID.centres()
    return (1.0 + 0.3 * x - 0.2 * z + 2.0 * np.exp(-((x - 0.2) ** 2 + (z - 4.0) ** 2) / 0.05)).astype(np.float32)


def test_the_stereo_plane_moves_the_map_and_the_gaussians_by_one_plane():
    mono = _bumpy()
    sh = torch.zeros(4 * mono.size, 1, 3)
    g = GridGaussians.from_elevation(torch.as_tensor(mono), sh)
    rec = Reconstruction(2.0 * mono, np.full(mono.shape, 0.6, np.float32), camera=None, gaussians=g, scale=2.0)
    x, z = GEOMETRY_GRID.centres()
    target = np.array([-3.0, 0.5, 0.4])  # the sweep's plane (model-world cm)
    said = apply_stereo_plane(rec, StereoPlane(target, np.full(mono.shape, 0.3, np.float32), {"time": "t"}))
    model = rec.elevation / 2.0
    # the shape is the network's, the plane the sweep's
    np.testing.assert_allclose(fit_grid_plane(model, np.ones(model.shape, bool)), target, atol=1e-4)
    def shape(e):
        c = fit_grid_plane(e, np.ones(e.shape, bool))
        return e - (c[0] + c[1] * x + c[2] * z)

    np.testing.assert_allclose(shape(model), shape(mono), atol=1e-4)
    np.testing.assert_allclose(rec.uncertainty, 2.0 * np.sqrt(0.3 ** 2 + 0.3 ** 2), rtol=1e-5)
    # the Gaussians sit on the new map (to 0.1 mm: the map's upsampling to the Gaussian grid holds
    # the border cells' values where the plane moves on)
    moved = GridGaussians.from_elevation(torch.as_tensor(model), sh)
    torch.testing.assert_close(rec.gaussians.means, moved.means, atol=1e-4, rtol=0)
    assert float((rec.gaussians.means - g.means)[..., 1].abs().max()) > 1e-3
    assert said["measured"] and said["plane_shift_cm"]["mean"] != 0


def test_a_frame_the_sweep_does_not_measure_keeps_the_model_s_map():
    mono = _bumpy()
    rec = Reconstruction(mono.copy(), np.ones_like(mono), camera=None)
    said = apply_stereo_plane(rec, StereoPlane(None, None, {"fallback": {"all": "no source sees the ROI"}}))
    assert not said["measured"] and np.array_equal(rec.elevation, mono)


@pytest.mark.slow
def test_reconstruct_with_the_right_image_puts_the_map_on_the_stereo_plane(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    common = [str(left), "--calib", str(calib), "--index", str(index), "--video-frames", "2"]
    assert main(["reconstruct", *common, "--out", str(tmp_path / "mono")]) == 0
    assert main(["reconstruct", *common, "--right", str(right), "--sources", "right",
                 "--out", str(tmp_path / "stereo")]) == 0
    assert "stereo plane: measured" in capsys.readouterr().out
    said = json.loads((tmp_path / "stereo" / "summary.json").read_text())
    assert said["stereo_plane"]["measured"] and said["stereo_plane"]["frame"]["sources_used"] == ["right"]
    assert said["uncertainty"].endswith("+ stereo plane sd")
    mono, stereo = (np.load(tmp_path / d / "elevation.npy") for d in ("mono", "stereo"))
    seen = np.isfinite(mono)
    assert np.array_equal(seen, np.isfinite(stereo))
    d = np.where(seen, stereo - mono, 0.0)
    c = fit_grid_plane(d, seen)
    x, z = GEOMETRY_GRID.centres()
    assert np.abs((d - (c[0] + c[1] * x + c[2] * z))[seen]).max() < 1e-3 and np.abs(d[seen]).max() > 1e-3
    # bad input: no right image, another source, a right image of another size
    assert main(["reconstruct", *common, "--sources", "right", "--out", str(tmp_path / "x")]) != 0
    assert "give it with --right" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reconstruct", *common, "--right", str(right), "--sources", "prev", "--out", str(tmp_path / "y")])
    assert "this command takes --sources right; prev need" in capsys.readouterr().err
    from PIL import Image

    small = tmp_path / "small.png"
    Image.open(right).resize((480, 270)).save(small)
    assert main(["reconstruct", *common, "--right", str(small), "--sources", "right", "--out", str(tmp_path / "z")]) != 0
    assert "a stereo pair is two images of one size" in capsys.readouterr().err


@pytest.mark.slow
def test_the_api_takes_the_right_image_as_the_command_line_does(synth_root, tmp_path):
    import bevgs
    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    record = min(pickle.loads(index.read_bytes()), key=lambda r: r["time"])
    ins = {k: record[k] for k in ("yaw", "pitch", "roll")}
    rec = bevgs.reconstruct(left, calib=calib, ins=ins, right=right)
    assert rec.meta["stereo_plane"]["measured"]
    ins_file = tmp_path / "ins.json"
    ins_file.write_text(json.dumps(ins))
    assert main(["reconstruct", str(left), "--calib", str(calib), "--ins", str(ins_file), "--right", str(right),
                 "--sources", "right", "--video-frames", "2", "--out", str(tmp_path / "cli")]) == 0
    np.testing.assert_array_equal(rec.elevation, np.load(tmp_path / "cli" / "elevation.npy"))


@pytest.mark.slow
def test_a_map_with_the_right_images_puts_each_frame_on_its_stereo_plane(synth_root, tmp_path):
    import csv

    from bevgs.cli import main

    seq = sorted(p.name for p in (synth_root / "train").iterdir())[0]
    common = ["map", "--data", str(synth_root), "--sequence", seq, "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "mono")]) == 0
    assert main([*common, "--sources", "right", "--out", str(tmp_path / "stereo")]) == 0
    said = json.loads((tmp_path / "stereo" / "summary.json").read_text())["stereo_plane"]
    assert said["measured"] == said["frames"] > 0
    rows = list(csv.DictReader((tmp_path / "stereo" / "frames.csv").open()))
    assert all(r["stereo_measured"] == "True" and r["stereo_shift_cm"] for r in rows)
    assert "stereo_plane" not in json.loads((tmp_path / "mono" / "summary.json").read_text())
    mono, stereo = (np.load(tmp_path / d / "map.npy") for d in ("mono", "stereo"))
    assert mono.shape == stereo.shape and np.nanmax(np.abs(stereo - mono)) > 1e-3

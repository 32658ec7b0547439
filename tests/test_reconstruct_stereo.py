"""``bevgs reconstruct --sources right``: the model's shape on the weighted mean of its own
plane and the one aligned on the stereo pair (``bevgs.infer.stereo``)."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID
from bevgs.infer.reconstruct import Reconstruction
from bevgs.infer.stereo import StereoPlane, apply_stereo_plane, plane_sd, plane_values
from bevgs.model.baselines import plane_coefficients
from bevgs.model.sweep_plane import MONO_PLANE_COV, weigh_planes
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


def shape_of(e, mask):
    """The map less its least-squares plane over ``mask`` (0 outside it)."""
    return np.where(mask, e - plane_values(fit_grid_plane(e, mask)), 0.0)


def weighed(own, coef, cov):
    c, C = weigh_planes(torch.as_tensor(own, dtype=torch.float64)[None], torch.as_tensor(coef, dtype=torch.float64)[None],
                        torch.as_tensor(cov, dtype=torch.float64)[None])
    return c[0].numpy(), C[0].numpy()


def _bumpy():
    x, z = GEOMETRY_GRID.centres()
    return (1.0 + 0.3 * x - 0.2 * z + 2.0 * np.exp(-((x - 0.2) ** 2 + (z - 4.0) ** 2) / 0.05)).astype(np.float32)


def test_the_weighted_plane_moves_the_map_and_the_gaussians_by_one_plane():
    mono = _bumpy()
    sh = torch.zeros(4 * mono.size, 1, 3)
    g = GridGaussians.from_elevation(torch.as_tensor(mono), sh)
    rec = Reconstruction(2.0 * mono, np.full(mono.shape, 0.6, np.float32), camera=None, gaussians=g, scale=2.0)
    views, cov = np.array([-3.0, 0.5, 0.4]), np.diag([0.04, 0.01, 0.02])  # the views' plane (model-world cm)
    said = apply_stereo_plane(rec, StereoPlane(views, cov, {"time": "t", "pixels": 9000, "residual_sd": 0.01}))
    model = rec.elevation / 2.0
    own = fit_grid_plane(mono, np.ones(mono.shape, bool))
    expected, expected_cov = weighed(own, views, cov)
    # between the two planes, nearer the views' (the smaller covariance), and exactly their weighted mean
    assert np.all(np.abs(expected - views) < np.abs(expected - own))
    np.testing.assert_allclose(fit_grid_plane(model, np.ones(model.shape, bool)), expected, atol=1e-4)
    everywhere = np.ones(mono.shape, bool)
    np.testing.assert_allclose(shape_of(model, everywhere), shape_of(mono, everywhere), atol=1e-4)
    np.testing.assert_allclose(rec.uncertainty, 2.0 * np.sqrt(0.3 ** 2 + plane_sd(expected_cov) ** 2), rtol=1e-5)
    assert rec.uncertainty_kind.endswith("+ weighted plane sd")
    # the Gaussians moved along their rays from the camera (the input view sees them where it did),
    # each onto its point raised by the correction there, their sizes with their distances
    old, new = g.means.double(), rec.gaussians.means.double()
    lam = new.norm(dim=-1) / old.norm(dim=-1)
    torch.testing.assert_close(new, old * lam[..., None], atol=1e-6, rtol=0)
    torch.testing.assert_close(rec.gaussians.scales.double(), g.scales.double() * lam[..., None], atol=1e-9, rtol=1e-6)
    delta = expected - own
    raised = 100 * (old[..., 1] - new[..., 1])  # cm: elevation = 110 - 100 y
    torch.testing.assert_close(raised, delta[0] + delta[1] * new[..., 0] + delta[2] * new[..., 2], atol=1e-3, rtol=0)
    assert float((lam - 1).abs().max()) > 1e-3
    # recorded in real units: a (cm) scales with the world, b and c (cm per m) do not
    assert said["measured"] and said["plane_shift_cm"]["mean"] != 0
    np.testing.assert_allclose(said["views_plane"]["coef"], [-6.0, 0.5, 0.4])
    np.testing.assert_allclose(said["weighted_plane"]["coef"], expected * [2.0, 1.0, 1.0], rtol=1e-9)
    np.testing.assert_allclose(said["own_plane"]["coef"], own * [2.0, 1.0, 1.0], rtol=1e-5)
    np.testing.assert_allclose(said["weighted_plane"]["sd_cm"], 2.0 * plane_sd(expected_cov).mean(), rtol=1e-9)


def test_a_poorly_measured_plane_leaves_the_model_s_own():
    mono = _bumpy()
    rec = Reconstruction(mono.copy(), np.ones_like(mono), camera=None)
    said = apply_stereo_plane(rec, StereoPlane(np.array([-3.0, 0.5, 0.4]), np.eye(3) * 1e6, {"time": "t"}))
    own = fit_grid_plane(mono, np.ones(mono.shape, bool))
    np.testing.assert_allclose(said["weighted_plane"]["coef"], own, atol=1e-4)
    np.testing.assert_allclose(said["weighted_plane"]["cov"], MONO_PLANE_COV, atol=1e-5)
    assert np.abs(rec.elevation - mono).max() < 1e-3


def test_a_frame_the_views_do_not_measure_keeps_the_model_s_map():
    mono = _bumpy()
    sh = torch.zeros(4 * mono.size, 1, 3)
    g = GridGaussians.from_elevation(torch.as_tensor(mono), sh)
    rec = Reconstruction(mono.copy(), np.ones_like(mono), camera=None, gaussians=g)
    said = apply_stereo_plane(rec, StereoPlane(None, None, {"fallback": {"all": "too few pixels"}}))
    assert not said["measured"] and said["views_plane"] is None and said["weighted_plane"] is None
    assert np.array_equal(rec.elevation, mono) and np.array_equal(rec.uncertainty, np.ones_like(mono))
    assert rec.gaussians is g and rec.uncertainty_kind == "bin spread"


@pytest.mark.slow
def test_reconstruct_with_the_right_image_weighs_the_two_planes(synth_root, tmp_path, capsys):
    from PIL import Image

    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    common = [str(left), "--calib", str(calib), "--index", str(index), "--video-frames", "2"]
    assert main(["reconstruct", *common, "--out", str(tmp_path / "mono")]) == 0
    assert main(["reconstruct", *common, "--right", str(right), "--sources", "right",
                 "--out", str(tmp_path / "stereo")]) == 0
    assert "plane of the views (right): measured on right from" in capsys.readouterr().out
    said = json.loads((tmp_path / "stereo" / "summary.json").read_text())
    plane = said["stereo_plane"]
    assert plane["measured"] and plane["frame"]["sources_used"] == ["right"] and plane["frame"]["fallback"] == {}
    assert plane["frame"]["pixels"] > 2000 and plane["frame"]["residual_sd"] > 0
    assert said["uncertainty"].endswith("+ weighted plane sd") and said["grid"]["scale"] == 1.0
    (mono, stereo), (mono_sd, stereo_sd) = ([np.load(tmp_path / d / f"{n}.npy") for d in ("mono", "stereo")]
                                            for n in ("elevation", "uncertainty"))
    seen = np.isfinite(mono)
    assert np.array_equal(seen, np.isfinite(stereo))
    # the shape is the model's, exactly (to float32 rounding), and the plane moved
    np.testing.assert_allclose(shape_of(stereo, seen), shape_of(mono, seen), atol=2e-5)
    assert np.abs((stereo - mono)[seen]).max() > 1e-3
    # the plane is weigh_planes of the model's own and the views'
    own = fit_grid_plane(mono, seen)
    np.testing.assert_allclose(plane["own_plane"]["coef"], own, rtol=1e-6, atol=1e-7)
    coef, cov = weighed(plane["own_plane"]["coef"], plane["views_plane"]["coef"], plane["views_plane"]["cov"])
    np.testing.assert_allclose(plane["weighted_plane"]["coef"], coef, rtol=1e-12)
    np.testing.assert_allclose(fit_grid_plane(stereo, seen), coef, atol=2e-5)
    np.testing.assert_allclose(stereo_sd[seen], np.sqrt(mono_sd ** 2 + plane_sd(cov) ** 2)[seen], rtol=1e-5)
    assert plane["weighted_plane"]["sd_cm"] < min(plane["views_plane"]["sd_cm"], float(plane_sd(MONO_PLANE_COV).mean()))
    # bad input: no right image, a source reconstruct does not take, a right image of another size
    assert main(["reconstruct", *common, "--sources", "right", "--out", str(tmp_path / "x")]) != 0
    assert "give it with --right" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["reconstruct", *common, "--right", str(right), "--sources", "right,next", "--out", str(tmp_path / "y")])
    assert "reconstruct takes --sources right and prev; next needs" in capsys.readouterr().err
    small = tmp_path / "small.png"
    Image.open(right).resize((480, 270)).save(small)
    assert main(["reconstruct", *common, "--right", str(small), "--sources", "right", "--out", str(tmp_path / "z")]) != 0
    assert "a stereo pair is two images of one size" in capsys.readouterr().err


@pytest.mark.slow
def test_a_right_image_with_nothing_to_align_keeps_the_model_s_map(synth_root, shipped):
    from PIL import Image

    import bevgs

    left, _, calib, index = _frame(synth_root)
    record = min(pickle.loads(index.read_bytes()), key=lambda r: r["time"])
    ins = {k: record[k] for k in ("yaw", "pitch", "roll")}
    blank = Image.new("RGB", Image.open(left).size, (128, 128, 128))
    mono = bevgs.reconstruct(left, calib=calib, ins=ins, model=shipped)
    rec = bevgs.reconstruct(left, calib=calib, ins=ins, model=shipped, right=blank)
    said = rec.meta["stereo_plane"]
    assert not said["measured"] and said["frame"]["sources_used"] == [] and "all" in said["frame"]["fallback"]
    assert np.array_equal(rec.elevation, mono.elevation, equal_nan=True)
    assert np.array_equal(rec.uncertainty, mono.uncertainty)
    torch.testing.assert_close(rec.gaussians.means, mono.gaussians.means, rtol=0, atol=0)


@pytest.mark.slow
def test_the_api_takes_the_right_image_as_the_command_line_does(synth_root, tmp_path):
    import bevgs
    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    record = min(pickle.loads(index.read_bytes()), key=lambda r: r["time"])
    ins = {k: record[k] for k in ("yaw", "pitch", "roll")}
    rec = bevgs.reconstruct(left, calib=calib, ins=ins, right=right)
    assert rec.meta["stereo_plane"]["measured"]
    # the input view renders as the model's own reconstruction does; the right view does not
    from bevgs.infer.outputs import render_view

    mono = bevgs.reconstruct(left, calib=calib, ins=ins, model=rec.model)
    cam = rec._rec.camera
    (l0, _), (l1, _), (r0, _), (r1, _) = (render_view(r._rec.gaussians, cam, V, "cpu") for V, r in (
        (cam.viewmat_left(), mono), (cam.viewmat_left(), rec), (cam.viewmat_right(), mono), (cam.viewmat_right(), rec)))
    assert np.abs(l1 - l0).mean() < 0.1 * np.abs(r1 - r0).mean()
    ins_file = tmp_path / "ins.json"
    ins_file.write_text(json.dumps(ins))
    assert main(["reconstruct", str(left), "--calib", str(calib), "--ins", str(ins_file), "--right", str(right),
                 "--sources", "right", "--video-frames", "2", "--out", str(tmp_path / "cli")]) == 0
    for name, values in (("elevation", rec.elevation), ("uncertainty", rec.uncertainty)):
        assert np.load(tmp_path / "cli" / f"{name}.npy").tobytes() == values.tobytes()
    said = json.loads((tmp_path / "cli" / "summary.json").read_text())["stereo_plane"]
    assert said == json.loads(json.dumps(rec.meta["stereo_plane"]))


@pytest.mark.slow
def test_a_map_with_the_right_images_or_the_previous_frames_weighs_each_frame_s_plane(synth_root, tmp_path):
    import csv

    from bevgs.cli import main

    seq = sorted(p.name for p in (synth_root / "train").iterdir())[0]
    common = ["map", "--data", str(synth_root), "--sequence", seq, "--threads", "1"]
    assert main([*common, "--out", str(tmp_path / "mono")]) == 0
    assert main([*common, "--sources", "right", "--out", str(tmp_path / "stereo")]) == 0
    said = json.loads((tmp_path / "stereo" / "summary.json").read_text())["stereo_plane"]
    assert said["measured"] == said["frames"] > 0 and "weighted mean" in said["given"]
    rows = list(csv.DictReader((tmp_path / "stereo" / "frames.csv").open()))
    assert all(r["stereo_measured"] == "True" and r["stereo_shift_cm"] for r in rows)
    assert any(abs(float(r["stereo_shift_cm"])) > 1e-3 for r in rows)
    assert "stereo_plane" not in json.loads((tmp_path / "mono" / "summary.json").read_text())
    mono, stereo = (np.load(tmp_path / d / "map.npy") for d in ("mono", "stereo"))
    assert mono.shape == stereo.shape and np.nanmax(np.abs(stereo - mono)) > 1e-3
    assert main([*common, "--sources", "prev", "--out", str(tmp_path / "prev")]) == 0
    rows = list(csv.DictReader((tmp_path / "prev" / "frames.csv").open()))
    first, *later = rows
    assert first["stereo_measured"] == "False" and "first frame has no previous" in first["stereo_fallback"]
    assert later and all(r["stereo_measured"] == "True" and r["stereo_sources_used"] == "prev" for r in later)
    said = json.loads((tmp_path / "prev" / "summary.json").read_text())["stereo_plane"]
    assert said["sources"] == ["prev"] and said["measured"] == len(later)
    with pytest.raises(SystemExit):
        main([*common, "--sources", "next", "--out", str(tmp_path / "next")])

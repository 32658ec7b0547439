"""``--sweep-readout relief`` on ``reconstruct``, ``map`` and ``bevgs.reconstruct``: the views'
relief read out with the model's shape (``infer.stereo.apply_relief``), as ``bevgs eval`` reads
it, and the Gaussians moved onto it along their rays."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID, y_to_elevation
from bevgs.infer.reconstruct import Reconstruction
from bevgs.infer.stereo import StereoPlane, along_rays, apply_stereo_plane, grid_values
from bevgs.model.baselines import plane_coefficients
from bevgs.model.relief_head import ReliefHead
from bevgs.model.sweep_plane import relief_readout
from bevgs.render import GridGaussians
from test_reconstruct_stereo import _frame


def _bump(height=2.0, x0=0.2, z0=4.0, width=0.3):
    x, z = GEOMETRY_GRID.centres()
    return (height * np.exp(-((x - x0) ** 2 + (z - z0) ** 2) / (2 * width ** 2))).astype(np.float64)


def _flat_gaussians(elevation):
    sh = torch.zeros(4 * elevation.size, 1, 3)
    return GridGaussians.from_elevation(torch.as_tensor(elevation, dtype=torch.float32), sh)


def test_grid_values_are_the_cells_at_their_centres_and_bilinear_between():
    values = np.random.default_rng(0).normal(size=GEOMETRY_GRID.shape)
    x, z = (torch.as_tensor(v) for v in GEOMETRY_GRID.centres())
    torch.testing.assert_close(grid_values(values, x, z), torch.as_tensor(values), atol=1e-12, rtol=0)
    half = 0.5 * GEOMETRY_GRID.cell  # half-way between two columns: their mean
    mid = grid_values(values, x[:, :-1] + half, z[:, :-1])
    torch.testing.assert_close(mid, torch.as_tensor(0.5 * (values[:, :-1] + values[:, 1:])), atol=1e-12, rtol=0)


def test_the_shape_raises_each_gaussian_along_its_ray_onto_the_bump():
    g = _flat_gaussians(np.zeros(GEOMETRY_GRID.shape))
    bump = _bump()
    moved = along_rays(g, np.zeros(3), bump)
    old, new = g.means.double(), moved.means.double()
    lam = new.norm(dim=-1) / old.norm(dim=-1)
    torch.testing.assert_close(new, old * lam[..., None], atol=1e-6, rtol=0)  # the input view sees them where it did
    torch.testing.assert_close(moved.scales.double(), g.scales.double() * lam[..., None], atol=1e-9, rtol=1e-6)
    # each sits on the bump where it landed, to the fixed point's settling
    landed = grid_values(bump, new[:, 0], new[:, 2])
    raised = y_to_elevation(new[:, 1])
    assert float((raised - landed).abs().max()) < 0.01
    assert float(raised.max()) > 1.5 and float((lam < 1).sum()) > 100  # raised: nearer the camera
    # no shape: the plane's move alone
    torch.testing.assert_close(along_rays(g, np.array([1.0, 0.0, 0.0]), np.zeros(GEOMETRY_GRID.shape)).means,
                               along_rays(g, np.array([1.0, 0.0, 0.0])).means, atol=1e-7, rtol=0)


def _relief_case():
    x, z = GEOMETRY_GRID.centres()
    mono = (0.5 + 0.2 * x - 0.1 * z + _bump(1.5)).astype(np.float32)
    views_relief = _bump(2.5) + 0.3 * x  # their relief, with a plane of its own
    views_sd = np.where(z < 7.0, 0.8, np.inf)  # nothing measured past 7 m
    plane = StereoPlane(np.array([-1.0, 0.3, 0.2]), np.diag([0.05, 0.01, 0.01]), {"time": "t", "pixels": 9000},
                        readout="relief", relief_cm=views_relief, relief_sd=views_sd)
    return mono, plane


def _expected(mono, plane, uncertainty, head):
    e = torch.as_tensor(mono)[None]
    own = plane_coefficients(e.double(), torch.ones_like(e, dtype=torch.bool))
    sw = {"plane_coef": torch.as_tensor(plane.coef)[None], "plane_cov": torch.as_tensor(plane.cov)[None],
          "relief_cm": torch.as_tensor(plane.relief_cm)[None], "relief_sd": torch.as_tensor(plane.relief_sd)[None]}
    with torch.no_grad():
        coef, _, elevation, sd, _ = relief_readout(e, torch.as_tensor(uncertainty)[None], own, sw, head)
    return coef[0].numpy(), own[0].numpy(), elevation[0].numpy(), sd[0].numpy()


@pytest.mark.parametrize("head", ["none", "given"])
def test_the_relief_read_out_of_a_reconstruction_is_evaluation_s(head):
    mono, plane = _relief_case()
    module = None
    if head == "given":
        torch.manual_seed(0)
        module = ReliefHead()
        torch.nn.init.normal_(module.out.weight, std=0.05)  # a head that does something
    unc = np.full(mono.shape, 0.6, np.float32)
    seen = np.ones(mono.shape, bool)
    seen[:10] = False  # the far rows unseen: NaN in the map, still read by the head
    rec = Reconstruction(np.where(seen, 2.0 * mono, np.nan).astype(np.float32), 2.0 * unc, camera=None,
                         gaussians=_flat_gaussians(mono), scale=2.0, model_elevation=mono)
    old_means = rec.gaussians.means.double()
    said = apply_stereo_plane(rec, plane, module if head == "given" else "none")
    coef, own, elevation, sd = _expected(mono, plane, unc, module)
    np.testing.assert_allclose(rec.elevation[seen], 2.0 * elevation[seen], rtol=1e-6, atol=1e-5)
    assert np.isnan(rec.elevation[~seen]).all()
    np.testing.assert_allclose(rec.uncertainty, 2.0 * sd, rtol=1e-6)
    assert said["readout"] == "relief" and said["relief"]["measured"]
    assert said["relief"]["head"] == ("given" if head == "given" else "none (the mean of the two shapes)")
    assert said["relief"]["cells_measured"] == int((np.isfinite(plane.relief_sd) & seen).sum())
    np.testing.assert_allclose(said["weighted_plane"]["coef"], coef * [2.0, 1.0, 1.0], rtol=1e-9)
    np.testing.assert_allclose(said["own_plane"]["coef"], own * [2.0, 1.0, 1.0], rtol=1e-6)
    # the Gaussians moved along their rays onto the new surface (their heights follow the map)
    new = rec.gaussians.means.double()
    lam = new.norm(dim=-1) / old_means.norm(dim=-1)
    torch.testing.assert_close(new, old_means * lam[..., None], atol=1e-6, rtol=0)
    inside = (new[:, 2] < GEOMETRY_GRID.z_max - 0.5) & (new[:, 2] > GEOMETRY_GRID.z_min + 0.5)
    landed = grid_values(elevation - mono, new[:, 0], new[:, 2]) + grid_values(mono, new[:, 0], new[:, 2])
    moved_by = y_to_elevation(new[:, 1]) - y_to_elevation(old_means[:, 1])
    assert float(moved_by.abs().max()) > 0.5
    assert float((y_to_elevation(new[:, 1]) - landed)[inside].abs().median()) < 0.05


def test_a_relief_not_measured_keeps_the_plane_read_out_and_says_so():
    mono, plane = _relief_case()
    plane.relief_cm = plane.relief_sd = None
    rec = Reconstruction(mono.copy(), np.full(mono.shape, 0.6, np.float32), camera=None, model_elevation=mono)
    said = apply_stereo_plane(rec, plane)
    assert said["measured"] and said["relief"] == {"measured": False,
                                                   "note": "the views measured no relief: the plane alone"}
    assert rec.uncertainty_kind.endswith("+ weighted plane sd")


def test_the_relief_read_out_is_refused_without_views_and_the_head_without_it(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    common = [str(left), "--calib", str(calib), "--index", str(index), "--video-frames", "2"]
    assert main(["reconstruct", *common, "--sweep-readout", "relief", "--out", str(tmp_path / "a")]) != 0
    assert "--sweep-readout relief reads the shape the other views measure: give --sources" in capsys.readouterr().err
    assert main(["reconstruct", *common, "--right", str(right), "--sources", "right", "--relief-head", "none",
                 "--out", str(tmp_path / "b")]) != 0
    assert "--relief-head is the relief read-out's: give --sweep-readout relief" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    import bevgs

    with pytest.raises(ValueError, match="give right= or prev="):
        bevgs.reconstruct(left, calib=calib, ins={"yaw": 0.0, "pitch": 0.0, "roll": 0.0}, sweep_readout="relief")
    with pytest.raises(ValueError, match="one of direct, relief"):
        bevgs.reconstruct(left, calib=calib, ins={"yaw": 0.0, "pitch": 0.0, "roll": 0.0}, right=right,
                          sweep_readout="cells")


@pytest.mark.slow
def test_reconstruct_and_map_read_the_views_relief(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    left, right, calib, index = _frame(synth_root)
    common = [str(left), "--calib", str(calib), "--index", str(index), "--video-frames", "2", "--right", str(right),
              "--sources", "right"]
    assert main(["reconstruct", *common, "--out", str(tmp_path / "direct")]) == 0
    assert main(["reconstruct", *common, "--sweep-readout", "relief", "--out", str(tmp_path / "relief")]) == 0
    assert "the views' relief on" in capsys.readouterr().out
    said = json.loads((tmp_path / "relief" / "summary.json").read_text())
    relief = said["stereo_plane"]["relief"]
    assert said["stereo_plane"]["readout"] == "relief" and relief["measured"] and relief["cells_measured"] > 1000
    assert relief["head"].endswith("bevgs_relief_head.safetensors")
    direct, mixed = (np.load(tmp_path / d / "elevation.npy") for d in ("direct", "relief"))
    seen = np.isfinite(direct)
    assert np.array_equal(seen, np.isfinite(mixed)) and np.abs(mixed - direct)[seen].mean() > 1e-3
    assert said["uncertainty"].startswith("relief read-out")
    # a map: each frame read out the same way, and frames.csv says so
    seq = sorted(p.name for p in (synth_root / "train").iterdir())[0]
    out = tmp_path / "map"
    assert main(["map", "--data", str(synth_root), "--sequence", seq, "--threads", "1", "--sources", "right",
                 "--sweep-readout", "relief", "--relief-head", "none", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())["stereo_plane"]
    rows = list(csv.DictReader((out / "frames.csv").open()))
    assert summary["readout"] == "relief" and summary["relief"]["head"] == "none"
    assert summary["relief"]["measured"] == len(rows) > 0
    assert all(r["relief_measured"] == "True" and float(r["relief_shape_change_cm"]) > 0 for r in rows)

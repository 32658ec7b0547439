"""Geometry metrics against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevgs.metrics import GeometryMetrics, sample_geometry_errors, segment_slices


def test_segments_are_11_rows_from_the_far_edge():
    sl = segment_slices(164)
    assert len(sl) == 15
    assert [s.stop - s.start for s in sl] == [11] * 14 + [10]
    assert sl[0] == slice(0, 11) and sl[-1] == slice(154, 164)


def test_sample_metrics_by_hand():
    gt = np.zeros((164, 64))
    pred = np.zeros((164, 64))
    valid = np.zeros((164, 64), dtype=bool)
    # Four valid cells with errors 0.2, -0.6, 1.0, 0.0 cm; one invalid cell with a huge error.
    cells = [(0, 0, 0.2), (5, 3, -0.6), (160, 10, 1.0), (80, 63, 0.0)]
    for r, c, e in cells:
        valid[r, c] = True
        gt[r, c] = 3.0
        pred[r, c] = 3.0 + e
    pred[100, 5] = 50.0
    m = sample_geometry_errors(pred, gt, valid)
    assert m["aae_cm"] == pytest.approx((0.2 + 0.6 + 1.0 + 0.0) / 4)
    assert m["rmse_cm"] == pytest.approx(math.sqrt((0.04 + 0.36 + 1.0) / 4))
    assert m["over_5mm_pct"] == pytest.approx(50.0)  # 0.6 and 1.0 exceed 0.5 cm
    assert m["n_valid"] == 4
    seg = m["segment_aae_cm"]  # near -> far
    assert len(seg) == 15
    assert seg[-1] == pytest.approx(0.4)  # far segment: rows 0 and 5 -> (0.2 + 0.6) / 2
    assert seg[0] == pytest.approx(1.0)  # near segment: row 160
    assert seg[15 - 1 - 80 // 11] == pytest.approx(0.0)  # row 80 is in far-segment 7
    assert sum(not math.isnan(s) for s in seg) == 3


def test_averages_are_per_sample_not_per_cell():
    gt = np.zeros((2, 164, 64))
    pred = np.zeros((2, 164, 64))
    valid = np.zeros((2, 164, 64), dtype=bool)
    valid[0, :1, :1] = True  # sample 0: one cell, error 2 cm
    pred[0, 0, 0] = 2.0
    valid[1, :10, :10] = True  # sample 1: 100 cells, error 0.1 cm
    pred[1, :10, :10] = 0.1
    acc = GeometryMetrics()
    acc.update(pred, gt, valid, names=["a", "b"])
    acc.update(np.zeros((164, 64)), np.zeros((164, 64)), np.zeros((164, 64), dtype=bool), names=["empty"])
    s = acc.summary()
    assert s["aae_cm"] == pytest.approx((2.0 + 0.1) / 2)  # per-cell pooling would give ~0.119
    assert s["rmse_cm"] == pytest.approx((2.0 + 0.1) / 2)
    assert s["over_5mm_pct"] == pytest.approx((100.0 + 0.0) / 2)
    assert s["n_samples"] == 2 and s["n_skipped_empty"] == 1
    assert s["segment_aae_cm"][-1] == pytest.approx((2.0 + 0.1) / 2)
    assert all(math.isnan(v) for v in s["segment_aae_cm"][:-1])
    assert [r["name"] for r in acc.rows] == ["a", "b", "empty"]


def test_metrics_accept_torch_tensors():
    torch = pytest.importorskip("torch")
    pred = torch.ones(1, 164, 64)
    gt = torch.zeros(1, 164, 64)
    valid = torch.ones(1, 164, 64, dtype=torch.bool)
    acc = GeometryMetrics()
    acc.update(pred, gt, valid)
    s = acc.summary()
    assert s["aae_cm"] == pytest.approx(1.0) and s["over_5mm_pct"] == pytest.approx(100.0)
    assert s["segment_aae_cm"] == pytest.approx([1.0] * 15)


def test_shape_mismatch_is_an_error():
    with pytest.raises(ValueError, match="shape"):
        sample_geometry_errors(np.zeros((164, 64)), np.zeros((164, 63)), np.ones((164, 64), bool))


def test_plane_diagnostics_split_the_error_into_plane_and_shape():
    from bevgs.metrics import plane_diagnostics

    rows, cols = np.mgrid[0:164, 0:64].astype(np.float64)
    valid = np.ones((164, 64), bool)
    valid[:20] = False  # masked cells take no part
    plane = 1.5 + 0.01 * rows - 0.02 * cols
    bump = np.zeros((164, 64))
    bump[80:90, 30:40] = 2.0
    gt = np.sin(rows / 7.0)
    bias, free = plane_diagnostics(plane, valid)
    assert bias == pytest.approx(plane[valid].mean()) and free == pytest.approx(0.0, abs=1e-9)
    m = sample_geometry_errors(gt + plane + bump, gt, valid)
    # a plane added to any error leaves the plane-free part unchanged: here it is the bump's
    assert m["plane_free_aae_cm"] == pytest.approx(plane_diagnostics(bump, valid)[1], abs=1e-9)
    assert 0 < m["plane_free_aae_cm"] < 0.2 * m["aae_cm"]
    assert m["bias_cm"] == pytest.approx((plane + bump)[valid].mean())
    assert np.isnan(plane_diagnostics(plane, np.zeros_like(valid))[0])


def test_relief_is_the_shape_without_height_and_tilt():
    from bevgs.metrics.geometry import relief

    rows, cols = np.mgrid[0:164, 0:64].astype(np.float64)
    valid = np.ones((164, 64), bool)
    valid[:, :4] = False
    plane = -3.0 + 0.02 * rows + 0.05 * cols
    pothole = np.zeros((164, 64))
    pothole[100:110, 30:40] = -7.0
    r = relief(plane + pothole, valid)
    assert np.isnan(r[~valid]).all() and np.isfinite(r[valid]).all()
    # any plane added leaves the relief unchanged; on a flat road the pothole stands out at nearly its depth
    np.testing.assert_allclose(r[valid], relief(pothole, valid)[valid], atol=1e-9)
    assert np.nanmin(r) == pytest.approx(-7.0, abs=0.2) and np.nanmax(np.abs(relief(plane, valid))) < 1e-9
    m = sample_geometry_errors(np.zeros((164, 64)), plane + pothole, valid)
    assert m["gt_relief_cm"] == pytest.approx(float(np.nanpercentile(np.abs(r), 99.9)))
    assert 6.5 < m["gt_relief_cm"] <= 7.0  # the pothole's 100 cells count, ...
    spike = plane + pothole
    spike[20, 20] = 30.0
    assert sample_geometry_errors(np.zeros((164, 64)), spike, valid)["gt_relief_cm"] < 8.0  # ... one stray cell not
    assert np.isnan(relief(plane, np.zeros_like(valid))).all()


@pytest.mark.slow
def test_the_report_draws_the_frame_with_the_deepest_feature(tmp_path):
    import torch

    from bevgs.eval.loop import Predictions
    from bevgs.eval.report import write_geometry_report

    valid = np.ones((164, 64), bool)
    flat = np.zeros((164, 64), np.float32)
    hump = flat.copy()
    hump[40:60, 10:30] = 4.0
    gts = [flat, hump, flat + 1.0]
    acc = GeometryMetrics()
    acc.update(np.stack([g + 0.3 for g in gts]), np.stack(gts), np.stack([valid] * 3), names=["a", "b", "c"])
    dataset = [{"image": torch.rand(3, 33, 60), "ele_gt": torch.from_numpy(g), "valid": torch.from_numpy(valid)}
               for g in gts]
    pred = Predictions(acc, np.stack(gts) + 0.3, np.zeros((3, 164, 64)))
    write_geometry_report(tmp_path, pred, dataset, {"arch": "test"})
    assert [p.name for p in (tmp_path / "examples").glob("relief_*.png")] == ["relief_b.png"]
    assert "gt_relief_cm" in (tmp_path / "per_sample.csv").read_text().splitlines()[0]

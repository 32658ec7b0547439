"""The parameter-free baselines of ``bevgs eval --baseline`` and ``bevgs compare``."""

import json

import numpy as np
import pytest
import torch

from bevgs import frames as F
from bevgs.model.baselines import BASELINES, CarPlaneRoad, PlaneFitOracle, fit_planes
from bevgs.model.inputs import model_inputs
from bevgs.plane.car import CarPlane


def test_plane_fit_recovers_a_plane_from_its_valid_cells_only():
    x, z = F.GEOMETRY_GRID.centres()
    plane = 1.5 + 2.0 * x - 0.8 * z
    gt = torch.tensor(np.stack([plane, -plane]), dtype=torch.float32)
    valid = torch.rand(2, 164, 64, generator=torch.Generator().manual_seed(0)) > 0.6
    gt[~valid] = 99.0  # invalid cells must not count
    fitted = fit_planes(gt, valid)
    np.testing.assert_allclose(fitted[0].numpy(), plane, atol=1e-4)
    np.testing.assert_allclose(fitted[1].numpy(), -plane, atol=1e-4)
    few = torch.zeros(1, 164, 64, dtype=torch.bool)
    few[0, 3, :2] = True
    assert (fit_planes(gt[:1], few) == 0).all()  # two cells define no plane


def test_car_plane_baseline_is_the_car_plane_of_each_sample():
    R_l2c = F.rot_x(np.deg2rad(19.0) + F.HALF_PI) @ F.rot_y(0.004) @ F.rot_z(0.01)
    body = F.rot_x(np.arctan(0.02)) @ F.rot_y(np.arctan(-0.015))  # a car on a graded, cross-sloped road
    rec = dict(zip(("yaw", "pitch", "roll"), F.ins_angles(F.rot_z(1.0) @ body)))
    _, _, R_vert2cam, _ = F.ins_pose(rec, R_l2c)
    net = CarPlaneRoad(height=1.25)
    batch = {"image": torch.zeros(1, 3, 8, 8), "R_l2c": torch.tensor(R_l2c)[None],
             "R_vert2cam": torch.tensor(R_vert2cam)[None]}
    out = net(batch["image"], None, batch["R_vert2cam"], **model_inputs(net, batch))
    expect = CarPlane.from_calibration(R_l2c, R_vert2cam, 1.25).elevation_map()
    np.testing.assert_allclose(out["elevation"][0].numpy(), expect, atol=1e-4)
    assert np.ptp(expect) > 5  # a 2 % grade over 5 m: a ramp, not the reference plane
    with pytest.raises(KeyError, match="R_l2c"):
        model_inputs(net, {"image": batch["image"]})


@pytest.fixture(scope="module")
def baseline_reports(synth_root, tmp_path_factory):
    from bevgs.cli import main

    out = tmp_path_factory.mktemp("baselines")
    for name in ("flat", "car-plane", "plane-fit", "warp"):
        assert main(["eval", "--data", str(synth_root), "--baseline", name, "--split", "train", "--out",
                     str(out / name), "--no-examples"]) == 0
    return {n: json.loads((out / n / "metrics.json").read_text()) for n in ("flat", "car-plane", "plane-fit", "warp")}


@pytest.mark.slow
def test_baselines_on_a_synthetic_set_rank_as_they_must(baseline_reports):
    m = baseline_reports
    assert m["plane-fit"]["oracle"] is True and m["car-plane"]["oracle"] is False
    assert "oracle" in m["plane-fit"]["label"]
    # The oracle sees each frame's plane; the car plane knows the INS; the flat road knows nothing.
    assert m["plane-fit"]["aae_cm"] < m["car-plane"]["aae_cm"] < m["flat"]["aae_cm"]
    assert m["car-plane"]["camera_height_m"] == pytest.approx(1.1)
    assert m["warp"]["aae_cm"] == pytest.approx(m["car-plane"]["aae_cm"])  # the warp's surface is the car plane


@pytest.mark.slow
def test_warp_baseline_scores_both_novel_views(baseline_reports):
    w = baseline_reports["warp"]
    assert w["right"]["n_samples"] == baseline_reports["flat"]["n_samples"]
    assert w["right"]["psnr"] > 28 and 0.5 < w["right"]["ssim"] <= 1  # a 12 cm baseline: nearly the left image
    assert w["next"]["n_samples"] >= 1 and w["next"]["psnr"] > 18
    assert 0.05 < w["right"]["splat_fraction"] < 1


def test_the_warp_scores_its_views_at_the_asked_size_and_other_rows_refuse_it(synth_root, baseline_reports, tmp_path,
                                                                              capsys):
    from bevgs.cli import main

    out = tmp_path / "warp_x05"
    assert main(["eval", "--data", str(synth_root), "--baseline", "warp", "--split", "train", "--view-scale", "0.25",
                 "--out", str(out), "--no-examples"]) == 0
    assert "novel views scored at 132 x 240" in capsys.readouterr().out
    m, default = json.loads((out / "metrics.json").read_text()), baseline_reports["warp"]
    assert default["novel_view_size"] == [264, 480] and m["novel_view_size"] == [132, 240]  # the cpu preset's size
    assert m["aae_cm"] == pytest.approx(default["aae_cm"])  # the same plane
    assert m["right"]["n_samples"] == default["right"]["n_samples"] and m["right"]["psnr"] != default["right"]["psnr"]
    assert main(["eval", "--data", str(synth_root), "--baseline", "flat", "--view-scale", "0.25",
                 "--out", str(tmp_path / "flat"), "--no-examples"]) == 2
    assert "not to 'flat'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["eval", "--data", str(synth_root), "--baseline", "warp", "--view-scale", "1.5", "--out", str(out)])


def test_scored_at_pairs_each_frame_with_its_views_and_refuses_other_frames():
    from bevgs.eval.full import ScoredAt, view_batch

    frames = [{"time": t, "image": torch.zeros(3, 2, 4), "K": torch.eye(3), "ele_gt": torch.ones(2)} for t in "ab"]
    views = [{"time": t, "image": torch.ones(3, 4, 8), "K": 2 * torch.eye(3), "right_image": torch.ones(3, 4, 8),
              "ele_gt": torch.zeros(2)} for t in "ab"]
    s = ScoredAt(frames, views)[1]
    assert s["image"].shape == (3, 2, 4) and set(s["views"]) == {"image", "K", "right_image"}
    vb = view_batch(s)
    assert vb["image"].shape == (3, 4, 8) and float(vb["K"][0, 0]) == 2 and float(vb["ele_gt"][0]) == 1
    assert view_batch(frames[0]) is frames[0]
    with pytest.raises(ValueError, match="frame b, the model's a"):
        ScoredAt(frames, views[::-1])[0]
    with pytest.raises(ValueError, match="has 1 frames, the model's 2"):
        ScoredAt(frames, views[:1])


def test_every_baseline_has_a_label():
    for name, (cls, label) in BASELINES.items():
        assert label and issubclass(cls, torch.nn.Module), name
    assert PlaneFitOracle.extra_inputs == ("ele_gt", "valid")

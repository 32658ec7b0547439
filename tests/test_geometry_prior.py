"""The geometry branch's car-plane prior: H = P + H_ref + H_off."""

import numpy as np
import pytest
import torch

from bevgs import frames as F
from bevgs.config import get_preset
from bevgs.plane.car import CarPlane
from bevgs.model.geometry import (PLANE_TILT_RANGE, PRIOR_ANCHOR_SPAN, GeometryNet, plane_prior,
                                  prior_anchor_offsets, prior_anchor_points)
from bevgs.model.inputs import run_model


def _graded_frame(grade=0.02, crossfall=-0.015, mount_pitch_deg=19.0):
    """(R_l2c, R_vert2cam) of a car resting on a graded, cross-sloped road."""
    R_l2c = F.rot_x(np.deg2rad(mount_pitch_deg) + F.HALF_PI) @ F.rot_y(0.003) @ F.rot_z(-0.008)
    body = F.rot_x(np.arctan(grade)) @ F.rot_y(np.arctan(crossfall))
    rec = dict(zip(("yaw", "pitch", "roll"), F.ins_angles(F.rot_z(2.0) @ body)))
    _, _, R_vert2cam, _ = F.ins_pose(rec, R_l2c)
    return R_l2c, R_vert2cam


def _net(prior="car-plane"):
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    cfg.model.channels, cfg.model.n_anchors = 8, 6
    cfg.model.geometry_prior = prior
    cfg.data.image_scale = 0.25
    torch.manual_seed(0)
    return GeometryNet(cfg.model, cfg.data.input_size).eval(), cfg


def _zero_heads(net):
    """H_ref = 0 and equal offset logits (the symmetric bins' mean is 0): the model outputs its prior."""
    with torch.no_grad():
        for layer in (net.ref_head[-2], net.offset_head):
            layer.weight.zero_()
            layer.bias.zero_()


def _batch(cfg, R_l2c, R_vert2cam):
    H, W = cfg.data.input_size
    K = F.scale_intrinsics(np.array([[1000.0, 0, 498], [0, 1000.0, 260], [0, 0, 1]]), cfg.data.image_scale)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)[None]  # noqa: E731
    return {"image": torch.rand(1, 3, H, W), "K": t(K), "R_vert2cam": t(R_vert2cam), "R_l2c": t(R_l2c)}


def test_the_prior_is_the_car_plane_of_a_frame_with_a_known_attitude():
    R_l2c, R_vert2cam = _graded_frame()
    prior = plane_prior(torch.tensor(R_vert2cam)[None], torch.tensor(R_l2c)[None])[0].numpy()
    expect = CarPlane.from_calibration(R_l2c, R_vert2cam).elevation_map()
    np.testing.assert_allclose(prior, expect, atol=1e-4)
    assert np.ptp(expect) > 8  # a 2 % grade over the 5 m patch: a ramp
    # without a calibration the car is level: the prior is the reference plane
    level = plane_prior(torch.tensor(F.vert2cam(0.33, 0.01))[None], None)
    assert level.abs().max() < 1e-4


@pytest.mark.slow
def test_with_the_prior_and_zero_heads_the_model_outputs_the_car_plane():
    net, cfg = _net()
    _zero_heads(net)
    R_l2c, R_vert2cam = _graded_frame()
    batch = _batch(cfg, R_l2c, R_vert2cam)
    assert net.extra_inputs == ("R_l2c",)
    with torch.no_grad():
        out = run_model(net, batch)
    expect = CarPlane.from_calibration(R_l2c, R_vert2cam).elevation_map()
    np.testing.assert_allclose(out["elevation"][0].numpy(), expect, atol=1e-3)
    np.testing.assert_allclose(out["prior"][0].numpy(), expect, atol=1e-4)


def test_a_prior_offset_raises_the_prior_the_anchors_and_the_output_by_it():
    net, cfg = _net()
    _zero_heads(net)
    R_l2c, R_vert2cam = _graded_frame()
    batch = _batch(cfg, R_l2c, R_vert2cam)
    assert net.optional_inputs == ("prior_offset_cm",)
    with torch.no_grad():
        plain = run_model(net, batch)
        raised = run_model(net, {**batch, "prior_offset_cm": torch.tensor([0.7])})
    torch.testing.assert_close(raised["prior"], plain["prior"] + 0.7)
    torch.testing.assert_close(raised["elevation"], plain["elevation"] + 0.7, atol=1e-4, rtol=0)
    assert not torch.equal(raised["anchor_weights"], plain["anchor_weights"])  # the anchors moved with it
    # the car-plane baseline takes it the same way; the paper's head has no prior to raise
    from bevgs.model.baselines import CarPlaneRoad

    base = CarPlaneRoad()
    assert base.optional_inputs == ("prior_offset_cm",)
    b0, b1 = (run_model(base, dict(batch, **extra))["elevation"] for extra in ({}, {"prior_offset_cm": torch.tensor([0.7])}))
    torch.testing.assert_close(b1, b0 + 0.7)
    assert _net("none")[0].optional_inputs == ()


def test_the_anchors_bracket_the_prior():
    R_l2c, R_vert2cam = _graded_frame(grade=-0.02, crossfall=0.025)
    prior = plane_prior(torch.tensor(R_vert2cam)[None], torch.tensor(R_l2c)[None])
    offsets = prior_anchor_offsets(10)
    pts = prior_anchor_points(prior, offsets)  # [1, 164, 64, 10, 3]
    y_prior = F.elevation_to_y(prior)
    assert (pts[..., 0, 1] < y_prior).all() and (pts[..., -1, 1] > y_prior).all()  # above and below the road
    span = pts[..., -1, 1] - pts[..., 0, 1]
    torch.testing.assert_close(span, torch.full_like(span, PRIOR_ANCHOR_SPAN * 9 / 10))
    x, z = F.GEOMETRY_GRID.centres()
    torch.testing.assert_close(pts[0, ..., 3, 0], torch.tensor(x, dtype=torch.float32))
    torch.testing.assert_close(pts[0, ..., 3, 2], torch.tensor(z, dtype=torch.float32))


def test_the_plane_correction_is_an_offset_and_two_bounded_tilts():
    net, cfg = _net()
    R_l2c, R_vert2cam = _graded_frame()
    with torch.no_grad():
        out = run_model(net, _batch(cfg, R_l2c, R_vert2cam))
    h = out["h_ref_map"][0].numpy().astype(np.float64)
    x, z = F.GEOMETRY_GRID.centres()
    A = np.stack([np.ones(x.size), x.ravel(), z.ravel()], 1)
    coef, res, *_ = np.linalg.lstsq(A, h.ravel(), rcond=None)
    assert np.abs(A @ coef - h.ravel()).max() < 1e-4  # exactly a plane
    assert np.all(np.abs(coef[1:]) <= PLANE_TILT_RANGE + 1e-6)


def test_the_paper_head_without_prior_keeps_a_scalar_reference_plane():
    net, cfg = _net("none")
    assert net.extra_inputs == ()
    R_l2c, R_vert2cam = _graded_frame()
    with torch.no_grad():
        out = run_model(net, _batch(cfg, R_l2c, R_vert2cam))
    assert (out["prior"] == 0).all()
    h = out["h_ref_map"][0]
    assert torch.allclose(h, h[0, 0].expand_as(h))
    assert net.ref_head[-2].out_features == 1


def test_an_unknown_prior_is_refused():
    with pytest.raises(ValueError, match="unknown geometry prior"):
        _net("sky")


# ------------------------------------------------------------ uncertainty


def test_spearman_rho_ranks_with_ties():
    from bevgs.metrics import spearman_rho

    x = np.array([1.0, 2.0, 2.0, 3.0, 4.0])
    assert spearman_rho(x, x ** 3) == pytest.approx(1.0)
    assert spearman_rho(x, -x) == pytest.approx(-1.0)
    assert spearman_rho(x, np.ones(5)) is None  # a constant spread ranks nothing
    # ties share their average rank: ranks of x are 1, 2.5, 2.5, 4, 5
    y = np.array([5.0, 1.0, 2.0, 3.0, 4.0])
    rx, ry = np.array([1, 2.5, 2.5, 4, 5]), np.array([5, 1, 2, 3, 4.0])
    assert spearman_rho(x, y) == pytest.approx(np.corrcoef(rx, ry)[0, 1])


def test_calibration_separates_the_frames_plane_from_the_cells_it_ranks():
    from bevgs.metrics import UncertaintyCalibration

    rng = np.random.default_rng(0)
    rows, cols = np.mgrid[0:164, 0:64].astype(np.float64)
    cal, gts, preds, spreads, valids = UncertaintyCalibration(), [], [], [], []
    for i in range(6):
        spread = rng.uniform(0.1, 1.0, (164, 64))
        shape = spread * rng.choice([-1.0, 1.0], (164, 64))  # |shape error| = spread
        plane = 3.0 * (i - 2.5) + 0.01 * rows - 0.02 * cols  # each frame's own plane error, mostly an offset
        gt = rng.normal(0, 2, (164, 64))
        valid = rng.random((164, 64)) > 0.2
        gts.append(gt), preds.append(gt + plane + shape), spreads.append(spread), valids.append(valid)
    cal.update(np.stack(preds[:4]), np.stack(spreads[:4]), np.stack(gts[:4]), np.stack(valids[:4]))  # a batch
    for k in (4, 5):  # and single samples
        cal.update(preds[k], spreads[k], gts[k], valids[k])
    out = cal.summary()
    assert out["n_cells"] == sum(int(v.sum()) for v in valids)
    assert out["plane_free_spearman_rho"] > 0.9  # the spread is the shape error
    assert out["spearman_rho"] < 0.3  # the frames' planes swamp it over all cells
    frame_rhos = []
    for p_, s_, g_, v_ in zip(preds, spreads, gts, valids):
        from bevgs.metrics import spearman_rho
        frame_rhos.append(spearman_rho(s_[v_], np.abs(p_ - g_)[v_]))
    assert out["frame_spearman_rho"] == pytest.approx(np.mean(frame_rhos))
    assert len(out["deciles"]) == 10
    assert [d["spread_cm"] for d in out["deciles"]] == sorted(d["spread_cm"] for d in out["deciles"])
    flat = UncertaintyCalibration()
    flat.update(preds[0], np.ones((164, 64)), gts[0], valids[0])
    assert flat.summary()["spearman_rho"] is None and flat.summary()["frame_spearman_rho"] is None


def test_offset_bin_loss_is_least_at_the_target_split_between_its_bins():
    from bevgs.losses import offset_bin_loss

    centres = torch.arange(-9.5, 10.0, 1.0)  # 20 bins of 1 cm
    target = torch.full((1, 2, 2), 2.3)
    valid = torch.ones(1, 2, 2, dtype=torch.bool)
    best = torch.full((1, 20, 2, 2), -30.0)
    best[:, 11], best[:, 12] = np.log(0.2), np.log(0.8)  # 1.5 and 2.5 cm: 2.3 = 0.2 * 1.5 + 0.8 * 2.5
    worse = best.clone()
    worse[:, 11], worse[:, 12] = np.log(0.5), np.log(0.5)
    assert offset_bin_loss(best, target, valid, centres) < offset_bin_loss(worse, target, valid, centres)
    far = torch.full((1, 2, 2), 50.0)  # outside the bins: left out
    assert offset_bin_loss(best, far, valid, centres) == 0


@pytest.mark.slow
def test_the_calibration_loss_lowers_the_spread_on_confident_cells_in_a_short_run():
    """Cells whose GT the features predict (confident) beside cells whose GT is noise: with
    the calibration term the head's spread tells them apart; with the L1 loss alone it does not."""
    from bevgs.losses import elevation_loss, offset_bin_loss
    from bevgs.model.geometry import bin_centres, soft_argmax

    bins = bin_centres(40, -10.0, 10.0)
    confident = torch.zeros(1, 164, 64, dtype=torch.bool)
    confident[:, :, :32] = True
    x = torch.stack([confident[0].float(), torch.ones(164, 64)])[None]  # features say which cells are which
    valid = torch.ones(1, 164, 64, dtype=torch.bool)
    ratio = {}
    for weight in (0.0, 1.0):
        torch.manual_seed(0)
        head = torch.nn.Conv2d(2, 40, 1)
        opt = torch.optim.Adam(head.parameters(), lr=0.05)
        g = torch.Generator().manual_seed(0)
        for _ in range(150):
            target = torch.where(confident, torch.tensor(1.3), 1.3 + 3.0 * torch.randn(1, 164, 64, generator=g))
            logits = head(x)
            mean, _ = soft_argmax(logits, bins)
            loss = elevation_loss(mean, target, valid) + weight * offset_bin_loss(logits, target, valid, bins)
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            mean, spread = soft_argmax(head(x), bins)
        assert float((mean[confident] - 1.3).abs().mean()) < 0.3  # both learn the confident cells' value
        ratio[weight] = float(spread[~confident].mean() / spread[confident].mean())
        if weight:
            assert float(spread[confident].mean()) < 1.0
    assert ratio[1.0] > 2.0 and ratio[1.0] > ratio[0.0] + 1.0, ratio


def test_the_geometry_task_adds_the_calibration_term():
    from bevgs.train.geometry import GeometryTask

    net, cfg = _net()
    R_l2c, R_vert2cam = _graded_frame()
    batch = _batch(cfg, R_l2c, R_vert2cam)
    batch["ele_gt"] = plane_prior(batch["R_vert2cam"], batch["R_l2c"]) + 2.0
    batch["valid"] = torch.ones(1, 164, 64, dtype=torch.bool)
    with torch.no_grad():
        plain, logs0 = GeometryTask(0.0).loss(net, batch)
        both, logs1 = GeometryTask(0.5).loss(net, batch)
    assert "bin_ce" not in logs0 and logs1["bin_ce"] > 0
    assert float(both) == pytest.approx(float(plain) + 0.5 * logs1["bin_ce"], rel=1e-5)


def test_predict_gives_the_prior_the_calibration_when_there_is_one():
    """Reconstruct and the drive map call the model through ``predict``: with the
    calibration's R_l2c the prior is the graded car plane, without it a level car."""
    from bevgs.infer.reconstruct import predict

    net, cfg = _net()
    R_l2c, R_vert2cam = _graded_frame()
    batch = _batch(cfg, R_l2c, R_vert2cam)
    H, W = cfg.data.input_size
    cam = F.StereoCamera(batch["K"][0].double().numpy(), R_vert2cam, 0.12, W, H)
    with torch.no_grad():
        want = run_model(net, batch)["elevation"][0].numpy()
    got = predict(net, batch["image"], cam, R_l2c=R_l2c).elevation
    seen = np.isfinite(got)
    assert seen.mean() > 0.5
    np.testing.assert_allclose(got[seen], want[seen], atol=1e-4)
    level = predict(net, batch["image"], cam).elevation
    assert np.nanmax(np.abs(level - got)) > 1.0  # the level-car prior differs on a graded road
    # a prior offset in real cm: divided by the world's scale for the model, multiplied back
    with torch.no_grad():
        want = run_model(net, {**batch, "prior_offset_cm": torch.tensor([0.25])})["elevation"][0].numpy()
    got = predict(net, batch["image"], cam, scale=2.0, R_l2c=R_l2c, prior_offset_cm=0.5).elevation
    np.testing.assert_allclose(got[seen], 2.0 * want[seen], atol=2e-4)


def test_the_geometry_task_adds_the_shape_term():
    from bevgs.train.geometry import GeometryTask

    net, cfg = _net()
    R_l2c, R_vert2cam = _graded_frame()
    batch = _batch(cfg, R_l2c, R_vert2cam)
    gt = plane_prior(batch["R_vert2cam"], batch["R_l2c"]) + 2.0
    gt[:, 90:100, 20:30] -= 4.0  # a pothole
    batch["ele_gt"], batch["valid"] = gt, torch.ones(1, 164, 64, dtype=torch.bool)
    with torch.no_grad():
        plain, logs0 = GeometryTask(0.0, 0.0).loss(net, batch)
        both, logs1 = GeometryTask(0.0, 2.0).loss(net, batch)
    assert "shape" not in logs0 and logs1["shape"] > 0
    assert float(both) == pytest.approx(float(plain) + 2.0 * logs1["shape"], rel=1e-5)

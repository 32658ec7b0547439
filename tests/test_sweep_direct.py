"""The road plane aligned directly on the images (``bevgs.sweep.direct``) and the weighing
of that plane against a mono model's (``bevgs.model.sweep_plane``).

The scenes are those of ``test_sweep``: its own ray caster, a sum-of-sinusoids texture.
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
import torch

from bevgs import frames as F
from bevgs import sweep as SW
from bevgs.model.sweep_plane import MONO_PLANE_COV, weigh_planes
from test_sweep import BASELINE_M, K_RSRD, R_VERT2CAM, _temporal_scene, render, tensors

#: The grid's full width, 3.0-4.2 m ahead, and the image box it projects into (with a margin).
GRID = F.Grid(F.ROI_X[0], 3.0, F.CELL, 64, 40)
BOX = (150, 130, 850, 360)


def _plane(coef):
    a, b, c = coef
    return lambda x, z: a + b * x + c * z


def _stereo(coef, right_t=(-BASELINE_M, 0.0, 0.0), same=False):
    left = render(R_VERT2CAM, np.zeros(3), _plane(coef), box=BOX)
    right = left.clone() if same else render(R_VERT2CAM, np.array(right_t), _plane(coef), box=BOX)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    R = torch.eye(3)[None, None]
    T = torch.tensor(right_t, dtype=torch.float32).view(1, 1, 3)
    return left[None], [right[None]], K, Rv, R, T


def _align(left, sources, K, Rv, R, T, prior=(0.0, 0.0, 0.0), present=None):
    present = torch.ones(1, len(sources), dtype=torch.bool) if present is None else present
    return SW.align_plane(left, sources, K, Rv, R, T, present, torch.tensor([prior], dtype=torch.float64),
                          grid=GRID)


def test_a_planar_scene_gives_its_plane_back_from_a_prior_centimetres_off():
    truth = (1.5, 0.8, -0.6)  # cm, cm per m: 1.5 cm up at the camera's foot, tilted both ways
    fit = _align(*_stereo(truth), prior=(-1.0, 0.0, 0.0))
    assert bool(fit.found[0]) and fit.reasons[0] is None
    err = SW.plane_map(fit.coef, GRID) - SW.plane_map(torch.tensor([truth], dtype=torch.float64), GRID)
    assert float(err.abs().max()) < 0.03  # cm over the whole crop
    assert fit.pixels[0] > 20000
    sd = fit.sd_cm(GRID)
    assert bool(torch.isfinite(sd).all()) and float(sd.max()) < 0.5


def test_the_car_plane_start_matters_not_within_a_few_centimetres():
    truth = (0.5, -0.4, 0.3)
    scene = _stereo(truth)
    planes = [SW.plane_map(_align(*scene, prior=p).coef, GRID) for p in ((0, 0, 0), (3.0, 0.5, -0.5), (-2.5, 0, 0))]
    assert float((planes[1] - planes[0]).abs().max()) < 0.01 and float((planes[2] - planes[0]).abs().max()) < 0.01


def test_zero_baseline_has_nothing_to_align_and_says_so():
    fit = _align(*_stereo((0.5, 0.0, 0.0), right_t=(0.0, 0.0, 0.0), same=True))
    assert not bool(fit.found[0])
    assert "do not constrain the plane" in fit.reasons[0]
    assert torch.equal(fit.coef, torch.zeros(1, 3, dtype=torch.float64))  # the prior, unchanged
    assert bool(torch.isinf(fit.sd_cm(GRID)).all())


def test_a_frame_without_its_source_keeps_the_prior_and_says_why():
    left, sources, K, Rv, R, T = _stereo((0.5, 0.0, 0.0))
    fit = _align(left, sources, K, Rv, R, T, prior=(0.2, 0.0, 0.0), present=torch.zeros(1, 1, dtype=torch.bool))
    assert not bool(fit.found[0]) and fit.reasons[0] == "no source view"
    np.testing.assert_allclose(fit.coef[0].numpy(), [0.2, 0.0, 0.0])


def test_a_view_that_sees_none_of_the_grid_is_refused_with_a_reason():
    left, sources, K, Rv, R, T = _stereo((0.5, 0.0, 0.0))
    T_far = torch.tensor([[[-40.0, 0.0, 0.0]]])  # a "right" camera 40 m to the side
    fit = _align(left, sources, K, Rv, R, T_far)
    assert not bool(fit.found[0]) and "pixels" in fit.reasons[0]


def test_a_temporal_pair_gives_the_plane_through_its_pose():
    left, nxt, R_rel, T_rel, plane = _temporal_scene()
    K, Rv, R, T = tensors(K_RSRD, R_VERT2CAM, R_rel, T_rel)
    fit = SW.align_plane(left[None], [nxt[None]], K, Rv, R[:, None], T[:, None], torch.ones(1, 1, dtype=torch.bool),
                         torch.zeros(1, 3, dtype=torch.float64), grid=GRID)
    x, z = GRID.centres()
    truth = torch.as_tensor(plane(x, z), dtype=torch.float64)
    assert bool(fit.found[0])
    assert float((SW.plane_map(fit.coef, GRID)[0] - truth).abs().max()) < 0.05


def test_the_planes_are_weighed_by_their_covariances():
    mono = torch.tensor([[1.0, 0.2, -0.1], [1.0, 0.2, -0.1], [1.0, 0.2, -0.1]], dtype=torch.float64)
    views = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    Cm = torch.tensor(MONO_PLANE_COV, dtype=torch.float64)
    cov = torch.stack([Cm * 1e-6, Cm, torch.diag(torch.full((3,), float("inf"), dtype=torch.float64))])
    coef, fused = weigh_planes(mono, views, cov)
    np.testing.assert_allclose(coef[0].numpy(), views[0].numpy(), atol=1e-5)  # a sure view wins
    np.testing.assert_allclose(coef[1].numpy(), 0.5 * (mono[1] + views[1]).numpy(), atol=1e-9)  # equal: the mean
    np.testing.assert_allclose(coef[2].numpy(), mono[2].numpy())  # unmeasured: the mono plane
    np.testing.assert_allclose(fused[1].numpy(), 0.5 * Cm.numpy(), atol=1e-9)
    np.testing.assert_allclose(fused[2].numpy(), Cm.numpy())


def test_plane_map_and_its_sd_agree_with_the_grid():
    x, z = GRID.centres()
    m = SW.plane_map(torch.tensor([[1.0, 2.0, -0.5]], dtype=torch.float64), GRID)[0].numpy()
    np.testing.assert_allclose(m, 1.0 + 2.0 * x - 0.5 * z, atol=1e-12)
    cov = torch.diag(torch.tensor([0.04, 0.0, 0.0], dtype=torch.float64))[None]  # the offset alone: 0.2 cm
    np.testing.assert_allclose(SW.plane_sd_map(cov, GRID)[0].numpy(), 0.2, atol=1e-12)


def test_the_sweep_plane_model_weighs_the_direct_plane_against_its_own():
    from bevgs.model.baselines import plane_coefficients
    from bevgs.model.inputs import run_model
    from bevgs.model.sweep_plane import SweepPlaneGeometry
    from test_sweep import _StubMono

    truth = (1.0, 0.6, -0.4)
    box = (0, 120, 960, 528)  # the whole ROI
    left = render(R_VERT2CAM, np.zeros(3), _plane(truth), box=box, ss=1)
    right = render(R_VERT2CAM, np.array([-BASELINE_M, 0.0, 0.0]), _plane(truth), box=box, ss=1)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    batch = {"image": left[None], "right_image": right[None], "K": K, "R_vert2cam": Rv,
             "R_l2c": Rv @ torch.tensor(F.LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32),
             "baseline": torch.tensor([BASELINE_M]), "time": ["20230317031540.046"]}
    mono = _StubMono()
    model = SweepPlaneGeometry(mono, (132, 240), sources=("right",)).eval()
    with torch.no_grad():
        out = run_model(model, batch)
        sweep = run_model(model.sweep, batch)
    assert model.sweep.readout == "direct" and out["sweep_frames"][0]["sources_used"] == ["right"]
    e = mono(left[None], K, Rv)["elevation"]
    full = torch.ones_like(e, dtype=torch.bool)
    own, fused = plane_coefficients(e, full), plane_coefficients(out["elevation"], full)
    # the shape is the network's: the output less its plane is the mono prediction less its own
    torch.testing.assert_close(out["elevation"] - SW.plane_map(fused).float(), e - SW.plane_map(own).float(),
                               atol=2e-3, rtol=0)
    # the plane is the covariance-weighted mean of the two, and here (a sharp texture) the views'
    expected, _ = weigh_planes(own, sweep["plane_coef"], sweep["plane_cov"])
    torch.testing.assert_close(fused, expected, atol=2e-3, rtol=0)
    true_map = SW.plane_map(torch.tensor([truth], dtype=torch.float64))
    assert float((SW.plane_map(fused) - true_map).abs().max()) < 0.1 < float((SW.plane_map(own) - true_map).abs().max())
    assert bool((out["uncertainty"] >= 0.7 - 1e-6).all())


def test_the_sweep_plane_model_mixes_the_views_relief_and_its_uncertainty():
    """``readout="relief"``: the views' surface split into its least-squares plane and its
    shape; that plane weighed against the network's with ``VIEWS_SURFACE_COV_SHARE`` of the
    views' covariance, the two shapes mixed on it, the uncertainty ``mixed_relief_sd`` of the
    two."""
    from bevgs.model.baselines import plane_coefficients
    from bevgs.model.inputs import run_model
    from bevgs.model.sweep_plane import (MONO_RELIEF_WEIGHT, VIEWS_SURFACE_COV_SHARE, SweepPlaneGeometry,
                                          mixed_relief_sd, weigh_planes)
    from test_sweep import _StubMono

    box = (0, 120, 960, 528)
    left = render(R_VERT2CAM, np.zeros(3), _bump, box=box, ss=1)
    right = render(R_VERT2CAM, np.array([-BASELINE_M, 0.0, 0.0]), _bump, box=box, ss=1)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    batch = {"image": left[None], "right_image": right[None], "K": K, "R_vert2cam": Rv,
             "R_l2c": Rv @ torch.tensor(F.LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32),
             "baseline": torch.tensor([BASELINE_M]), "time": ["20230317031540.046"]}
    mono = _StubMono()
    model = SweepPlaneGeometry(mono, (132, 240), sources=("right",), readout="relief", relief_head="none").eval()
    with torch.no_grad():
        out = run_model(model, batch)
        sweep = run_model(model.sweep, batch)
    assert bool(sweep["relief_found"][0]) and float(sweep["relief_cm"].abs().max()) > 0.5
    m = mono(left[None], K, Rv)
    e = m["elevation"]
    own = plane_coefficients(e, torch.ones_like(e, dtype=torch.bool))
    relief = sweep["relief_cm"].double()
    r_plane = plane_coefficients(relief, torch.ones_like(relief, dtype=torch.bool))
    assert float(SW.plane_map(r_plane).abs().max()) > 0.01  # the bump's relief has a plane of its own
    coef, cov = weigh_planes(own, sweep["plane_coef"] + r_plane, VIEWS_SURFACE_COV_SHARE * sweep["plane_cov"])
    torch.testing.assert_close(out["plane_coef"], coef)
    plane = SW.plane_map(coef).float()
    on_plane = e - SW.plane_map(own).float() + plane
    views = plane + (relief - SW.plane_map(r_plane)).float()
    w = MONO_RELIEF_WEIGHT
    torch.testing.assert_close(out["elevation"], w * on_plane + (1 - w) * views, atol=2e-3, rtol=0)
    sd = mixed_relief_sd(m["uncertainty"], SW.plane_sd_map(cov).float(), on_plane, views, sweep["relief_sd"].float())
    torch.testing.assert_close(out["uncertainty"], sd, atol=2e-3, rtol=0)
    # an untrained relief head (its last layer zero) reads out the same elevation, with its own spread
    from bevgs.model.relief_head import ReliefHead

    headed = SweepPlaneGeometry(mono, (132, 240), sources=("right",), readout="relief", relief_head=ReliefHead())
    with torch.no_grad():
        out_h = run_model(headed.eval(), batch)
    torch.testing.assert_close(out_h["elevation"], out["elevation"], atol=2e-3, rtol=0)
    torch.testing.assert_close(out_h["uncertainty"], torch.sqrt(SW.plane_sd_map(cov).float() ** 2
                                                                + 2 * m["uncertainty"] ** 2), atol=2e-3, rtol=0)
    assert out_h["relief_features"].shape == (1, 5, *F.GEOMETRY_GRID.shape) and bool(out_h["relief_found"][0])


def test_the_mixed_relief_s_uncertainty_takes_the_two_estimates_disagreement_in():
    """``mixed_relief_sd``: for two estimates with independent errors of one sd, the
    disagreement term alone is the mix's error variance on average, for any weight; with no
    disagreement the spreads' kept shares and the plane's sd are left, and a cell no view
    measures takes the network's spread for the views'."""
    from bevgs.model.sweep_plane import MONO_SPREAD_SHARE, VIEWS_SPREAD_SHARE, mixed_relief_sd

    gen = torch.Generator().manual_seed(3)
    truth = torch.randn(1, 200, 500, generator=gen, dtype=torch.float64) * 2.0
    a = truth + 0.7 * torch.randn(truth.shape, generator=gen, dtype=torch.float64)
    b = truth + 0.7 * torch.randn(truth.shape, generator=gen, dtype=torch.float64)
    zero = torch.zeros_like(truth)
    for w in (0.5, 0.3):
        sd = mixed_relief_sd(zero, zero, a, b, zero, weight=w)
        error = w * a + (1 - w) * b - truth
        assert abs(float((sd ** 2).mean()) / float((error ** 2).mean()) - 1.0) < 0.02
    mono, views, plane = torch.full_like(truth, 2.0), torch.full_like(truth, 5.0), torch.full_like(truth, 0.3)
    expected = (0.09 + (0.5 * MONO_SPREAD_SHARE * 2.0) ** 2 + (0.5 * VIEWS_SPREAD_SHARE * 5.0) ** 2) ** 0.5
    torch.testing.assert_close(mixed_relief_sd(mono, plane, a, a, views), torch.full_like(truth, expected))
    unseen = (0.09 + 0.25 * (MONO_SPREAD_SHARE ** 2 + VIEWS_SPREAD_SHARE ** 2) * 4.0) ** 0.5
    torch.testing.assert_close(mixed_relief_sd(mono, plane, a, a, torch.full_like(truth, float("inf"))),
                               torch.full_like(truth, unseen))


def _smooth_pair():
    """A left image and a 'next' image of a slowly varying texture: central differences of
    the image are its derivative there, so the analytic Jacobian can be held to numbers."""
    H, W = 96, 160
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")

    def img(u):
        return (0.5 + 0.2 * torch.sin(u / 9.0) * torch.cos(v / 7.0) + 0.1 * torch.sin((u + 2 * v) / 13.0))[None, None]

    return img(u), img(u + 2.0)


def test_the_analytic_jacobian_matches_central_differences_of_the_residuals():
    from bevgs.sweep.direct import PixelLevel

    left, other = _smooth_pair()
    K = torch.tensor(F.scale_intrinsics(K_RSRD, 160 / 960), dtype=torch.float64)
    Rv = torch.tensor(R_VERT2CAM, dtype=torch.float64)
    R = torch.tensor(F.rot_x(np.deg2rad(-0.2)), dtype=torch.float64)
    T = torch.tensor([0.01, 0.02, -1.2], dtype=torch.float64)
    grid = F.Grid(F.ROI_X[0], 2.5, F.CELL, 64, 60)
    # plane, height (cm), heading (mrad), lateral (cm)
    theta = torch.tensor([0.5, 0.3, -0.2, 0.4, 0.3, -0.5], dtype=torch.float64)
    level = PixelLevel(left, [other], K, Rv, [(R, T)], theta[:3], 1, grid, free=[True])
    r, J = level.residuals(theta)
    assert J.shape == (r.numel(), 6) and r.numel() > 500
    for k, eps in enumerate([1e-3] * 6):
        d = torch.zeros(6, dtype=torch.float64)
        d[k] = eps
        hi, _ = level.residuals(theta + d)
        lo, _ = level.residuals(theta - d)
        n = min(hi.numel(), lo.numel(), r.numel())
        if hi.numel() != r.numel() or lo.numel() != r.numel():
            continue  # a pixel crossed the image's edge: the residual sets differ
        fd = (hi - lo) / (2 * eps)
        scale = float(fd[:n].abs().mean())
        assert scale > 0
        assert float((J[:n, k] - fd[:n]).abs().mean()) < 0.05 * scale, k


@functools.lru_cache(maxsize=1)
def _whole_temporal_scene():
    """``_temporal_scene(whole=True)``, rendered once for the tests that share it."""
    return _temporal_scene(whole=True)


def _bad_temporal_record():
    """(images, K, Rv, R, T of the next view's record off by 4 mm in height and 0.03 deg of
    heading, the heading's truth (rad), the plane's truth on ``GRID``)."""
    left, nxt, R_rel, T_rel, plane = _whole_temporal_scene()
    K, Rv, R, T = tensors(K_RSRD, R_VERT2CAM, R_rel, T_rel)
    up = R[0] @ Rv[0] @ torch.tensor([0.0, -1.0, 0.0])
    turn = torch.tensor(F.vert2cam(0.0, 0.0), dtype=torch.float32)  # identity: the heading turn comes next
    psi = np.deg2rad(0.03)
    heading = torch.tensor(R_VERT2CAM @ F.rot_y(psi) @ R_VERT2CAM.T, dtype=torch.float32)
    R_bad = (R[0] @ heading @ turn)[None]
    T_bad = T + 0.004 * up  # the record 4 mm off in height
    x, z = GRID.centres()
    truth = torch.as_tensor(plane(x, z), dtype=torch.float64)
    return (left[None], [nxt[None]], K, Rv), R_bad, T_bad, psi, truth


def _free_alignment(args, R_bad, T_bad):
    common = dict(present=torch.ones(1, 1, dtype=torch.bool), prior=torch.zeros(1, 3, dtype=torch.float64), grid=GRID)
    return SW.align_plane(*args, R_bad[:, None], T_bad[:, None], free_pose=[True], **common)


def test_a_temporal_pose_s_height_and_heading_errors_are_aligned_out_of_the_plane():
    args, R_bad, T_bad, psi, truth = _bad_temporal_record()
    common = dict(present=torch.ones(1, 1, dtype=torch.bool), prior=torch.zeros(1, 3, dtype=torch.float64), grid=GRID)
    fixed = SW.align_plane(*args, R_bad[:, None], T_bad[:, None], **common)
    free = _free_alignment(args, R_bad, T_bad)
    err_fixed = float((SW.plane_map(fixed.coef, GRID)[0] - truth).abs().mean())
    err_free = float((SW.plane_map(free.coef, GRID)[0] - truth).abs().mean())
    assert err_fixed > 0.5  # cm: the pose's errors went into the plane
    assert err_free < 0.1
    assert abs(float(free.pose[0, 0, 0]) - 0.4) < 0.1  # cm of height found (sign: the record's camera too low)
    # the heading is found in part: the lateral position, which moves the far view's pixels nearly
    # as a turn does, takes the rest, and the two are held by their priors (``POSE_PRIOR_SD``)
    assert 0.1 < abs(float(free.pose[0, 0, 1])) <= 1000 * psi + 0.15
    assert abs(float(free.pose[0, 0, 2])) < 2 * SW.free_pose.POSE_PRIOR_SD[2]  # cm of lateral position


def test_a_free_view_s_pose_is_found_better_on_the_road_beyond_the_grid(monkeypatch):
    """``free_pose.pose_roi``: aligned on the road around the grid, the heading and lateral
    position are told apart better and the plane comes out nearer the truth than aligned on the
    grid alone; the plane's checks stay on the grid."""
    args, R_bad, T_bad, psi, truth = _bad_temporal_record()
    wide = _free_alignment(args, R_bad, T_bad)
    monkeypatch.setattr(SW.free_pose, "POSE_ROI_HALF_WIDTH_M", 0.0)
    monkeypatch.setattr(SW.free_pose, "POSE_ROI_Z_MAX_M", 0.0)
    assert SW.free_pose.pose_roi(GRID) == GRID
    narrow = _free_alignment(args, R_bad, T_bad)
    assert int(wide.pixels[0]) > 2 * int(narrow.pixels[0])
    err = [float((SW.plane_map(f.coef, GRID)[0] - truth).abs().mean()) for f in (wide, narrow)]
    assert err[0] < 0.7 * err[1]
    heading = [abs(abs(float(f.pose[0, 0, 1])) - 1000 * psi) for f in (wide, narrow)]
    assert heading[0] < 0.5 * heading[1]  # mrad off the truth
    assert abs(float(wide.pose[0, 0, 2])) < abs(float(narrow.pose[0, 0, 2]))  # cm of lateral; the truth is 0


def test_the_pose_roi_widens_the_grid_and_never_narrows_it():
    from bevgs.sweep.free_pose import POSE_ROI_HALF_WIDTH_M, POSE_ROI_Z_MAX_M, pose_roi

    roi = pose_roi(GRID)
    assert roi.cell == GRID.cell and roi.z_min == GRID.z_min
    assert roi.x_min <= -POSE_ROI_HALF_WIDTH_M and roi.x_max >= POSE_ROI_HALF_WIDTH_M - 1e-9
    assert roi.z_max >= POSE_ROI_Z_MAX_M - 1e-9
    big = F.Grid(-6.0, 2.0, F.CELL, 400, 500)  # wider and longer than the ROI: kept as it is
    assert pose_roi(big) == big


def test_the_pose_prior_holds_corrections_the_pixels_cannot_tell_apart():
    """``direct._step``: two pose columns that move the pixels alike leave the normal matrix
    singular; held by their prior the step is finite and shared between them by their prior
    variances."""
    from bevgs.sweep.direct import SD_SCALE, _step
    from bevgs.sweep.free_pose import POSE_PRIOR_SD, pose_prior

    gen = torch.Generator().manual_seed(0)
    plane_cols = torch.randn(400, 3, generator=gen, dtype=torch.float64)
    shared = torch.randn(400, 1, generator=gen, dtype=torch.float64)
    J = torch.cat([plane_cols, shared, torch.randn(400, 1, generator=gen, dtype=torch.float64), shared], 1)
    r = 0.3 * shared[:, 0] + 0.01 * torch.randn(400, generator=gen, dtype=torch.float64)
    theta = torch.zeros(6, dtype=torch.float64)
    free_step = _step(r, J, 1e9)[0]
    assert not bool(torch.isfinite(free_step).all()) or float(free_step.abs().max()) > 1e6
    step, N, sd, _ = _step(r, J, 1e9, theta)
    assert bool(torch.isfinite(step).all())
    v = torch.tensor(POSE_PRIOR_SD, dtype=torch.float64) ** 2
    # the shared move -0.3 split between columns 3 and 5 in proportion to their prior variances
    assert abs(float(step[3] + step[5]) + 0.3) < 0.02
    assert abs(float(step[3] / step[5]) - float(v[0] / v[2])) < 0.05
    torch.testing.assert_close(N - (J.T @ J), torch.diag((SD_SCALE * sd) ** 2 * pose_prior(3)), atol=1e-9, rtol=0)


def _bump(x, z):  # a 3 cm hump 40 cm across on a tilted plane
    return 0.6 + 0.5 * x - 0.3 * z + 3.0 * np.exp(-((x - 0.1) ** 2 + (z - 3.6) ** 2) / (2 * 0.1 ** 2))


def _relief(height_cm):
    left = render(R_VERT2CAM, np.zeros(3), height_cm, box=BOX)
    right = render(R_VERT2CAM, np.array([-BASELINE_M, 0.0, 0.0]), height_cm, box=BOX)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    R, T = torch.eye(3)[None, None], torch.tensor([[[-BASELINE_M, 0.0, 0.0]]])
    present = torch.ones(1, 1, dtype=torch.bool)
    fit = SW.align_plane(left[None], [right[None]], K, Rv, R, T, present, torch.zeros(1, 3, dtype=torch.float64),
                         grid=GRID)
    rel = SW.align_relief(left[None], [right[None]], K, Rv, R, T, present, fit.coef, fit.found, grid=GRID, level=1)
    return fit, rel


def test_the_relief_about_the_plane_shows_a_hump_and_stays_flat_on_a_plane():
    from test_sweep import cell_means

    fit, rel = _relief(_bump)
    assert bool(rel.found[0]) and bool(torch.isfinite(rel.sd_cm).all())
    surface = SW.plane_map(fit.coef, GRID)[0] + rel.relief_cm[0]
    truth = torch.as_tensor(cell_means(_bump, GRID), dtype=torch.float64)
    x, z = GRID.centres()
    top = torch.as_tensor(np.hypot(x - 0.1, z - 3.6) < 0.06)
    assert float(surface[top].mean() - SW.plane_map(fit.coef, GRID)[0][top].mean()) > 1.5  # the hump shows
    assert float((surface - truth).abs().mean()) < float((SW.plane_map(fit.coef, GRID)[0] - truth).abs().mean())
    flat, flat_rel = _relief(_plane((0.6, 0.5, -0.3)))
    a = flat_rel.relief_cm.abs()
    assert float(a.mean()) < 0.03 and float(a.quantile(0.95)) < 0.1  # no shape where there is none (edges aside)


def test_the_smoothness_is_the_first_differences_squared():
    """``relief.smoothness`` (the grid graph's Laplacian, built directly) against DᵀD of the
    first differences between neighbouring nodes, written out."""
    from bevgs.sweep.relief import _smoothness, smoothness

    rows, cols = 5, 7
    diffs = []
    for r in range(rows):
        for c in range(cols):
            for dr, dc in ((0, 1), (1, 0)):
                if r + dr < rows and c + dc < cols:
                    d = torch.zeros(rows * cols, dtype=torch.float64)
                    d[r * cols + c], d[(r + dr) * cols + c + dc] = 1.0, -1.0
                    diffs.append(d)
    Dm = torch.stack(diffs)
    assert torch.equal(smoothness(rows, cols), Dm.T @ Dm)
    assert _smoothness(rows, cols) is _smoothness(rows, cols)  # one per node grid


def test_detrended_removes_the_weighted_plane_and_nothing_else():
    from bevgs.sweep.relief import detrended

    x, z = (torch.as_tensor(v, dtype=torch.float64) for v in GRID.centres())
    plane = (0.7 + 0.4 * x - 0.2 * z)[None]
    bump = (2.0 * torch.exp(-((x - 0.1) ** 2 + (z - 3.6) ** 2) / 0.02))[None]
    ones = torch.ones_like(plane)
    torch.testing.assert_close(detrended(plane, ones, GRID), torch.zeros_like(plane), atol=1e-9, rtol=0)
    # cells of no weight do not move the fit: a plane with a spike there keeps the spike alone
    spike = torch.zeros_like(plane)
    spike[0, :5, :5] = 9.0
    torch.testing.assert_close(detrended(plane + spike, (spike == 0).double(), GRID), spike, atol=1e-9, rtol=0)
    # a shape keeps what is not planar in it
    out = detrended(plane + bump, ones, GRID)
    assert abs(float(out.max() - out.min()) - float(bump.max() - bump.min())) < 0.05
    assert torch.equal(detrended(plane, torch.zeros_like(plane), GRID), plane)  # no weight: as it was


@pytest.mark.slow
def test_the_next_view_joins_the_stereo_relief_less_its_own_plane():
    """``align_relief_views``: a temporal view outside ``joining`` is left out where the right
    view is there; a joining one enters less its own plane, so a 3 mm error in its recorded
    height, which bends its own relief by centimetres, leaves the joint relief where the right
    view's is."""
    left = render(R_VERT2CAM, np.zeros(3), _bump, box=BOX)
    right = render(R_VERT2CAM, np.array([-BASELINE_M, 0.0, 0.0]), _bump, box=BOX)
    ahead = np.array([0.0, 0.0, 0.6])  # the next camera, 0.6 m ahead
    nxt = render(R_VERT2CAM, -ahead, _bump, box=(60, 200, 900, 528), ss=1)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    R = torch.eye(3)[None, None].repeat(1, 2, 1, 1)
    T = torch.tensor([[[-BASELINE_M, 0.0, 0.0], list(-ahead)]], dtype=torch.float32)
    T_bad = T + torch.tensor([[0.0, 0.0, 0.0], [0.0, -0.003, 0.0]])
    present = torch.ones(1, 2, dtype=torch.bool)
    fit = SW.align_plane(left[None], [right[None]], K, Rv, R[:, :1], T[:, :1], present[:, :1],
                         torch.zeros(1, 3, dtype=torch.float64), grid=GRID)
    pose = torch.full((1, 2, 2), float("nan"), dtype=torch.float64)
    views = (left[None], [right[None], nxt[None]], K, Rv, R)
    alone = SW.align_relief(left[None], [right[None]], K, Rv, R[:, :1], T[:, :1], present[:, :1], fit.coef,
                            fit.found, grid=GRID, level=1).relief_cm
    left_out = SW.align_relief_views(*views, T_bad, present, fit.coef, fit.found, pose, [False, True], grid=GRID,
                                     level=1).relief_cm
    torch.testing.assert_close(left_out, alone, atol=1e-9, rtol=0)
    joined = {tag: SW.align_relief_views(*views, TT, present, fit.coef, fit.found, pose, [False, True],
                                         joining=[False, True], grid=GRID, level=1).relief_cm
              for tag, TT in (("exact", T), ("bad", T_bad))}
    assert float((joined["exact"] - alone).abs().max()) > 1e-3  # the next view is in it
    bent = SW.align_relief(left[None], [nxt[None]], K, Rv, R[:, 1:], T_bad[:, 1:], present[:, 1:], fit.coef,
                           fit.found, grid=GRID, level=1).relief_cm
    assert float((bent - alone).abs().mean()) > 1.0  # cm: the height error bends the next view's own relief
    assert float((joined["bad"] - alone).abs().max()) < 0.05


def test_a_frame_without_a_plane_has_no_relief():
    fit, _ = _relief(_bump)
    left = torch.zeros(1, 3, 528, 960)
    K, Rv = tensors(K_RSRD, R_VERT2CAM)
    rel = SW.align_relief(left, [left], K, Rv, torch.eye(3)[None, None], torch.zeros(1, 1, 3),
                          torch.ones(1, 1, dtype=torch.bool), fit.coef, torch.tensor([False]), grid=GRID)
    assert not bool(rel.found[0]) and float(rel.relief_cm.abs().max()) == 0 and bool(torch.isinf(rel.sd_cm).all())


@pytest.mark.slow
def test_compare_puts_each_run_on_the_views_plane_as_a_row(synth_root, tmp_path):
    from bevgs.cli import main
    from bevgs.config import get_preset
    from bevgs.train.geometry import train_geometry

    cfg = get_preset("cpu")
    cfg.train.epochs, cfg.train.batch_size = 1, 2
    train_geometry(synth_root, cfg, tmp_path / "r", val_split=None, progress=False, max_steps_per_epoch=1)
    out = tmp_path / "cmp"
    assert main(["compare", "--data", str(synth_root), "--split", "train", "--out", str(out), "--run",
                 f"bevgs={tmp_path / 'r'}", "--baselines", "sweep", "--sweep-readout", "direct", "--sources", "right",
                 "--no-examples"]) == 0
    rows = json.loads((out / "comparison.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["bevgs", "bevgs@right", "sweep-right"]
    assert "on the plane of the sweep over right" in rows[1]["label"] and rows[1]["parameters"] == rows[0]["parameters"]
    assert rows[1]["aae_cm"] != rows[0]["aae_cm"] and rows[2]["sweep_frames_fallback"] == 0
    report = json.loads((out / "eval" / "sweep-right" / "metrics.json").read_text())
    assert report["sweep"]["readout"] == "direct"


def test_the_direct_read_outs_take_images_at_full_or_half_resolution_only():
    from bevgs.model.baselines import SweepRoad

    assert SweepRoad(readout="direct").pool == 2 and SweepRoad(readout="direct", image_scale=0.5).pool == 1
    with pytest.raises(ValueError, match="whole number"):
        SweepRoad(readout="direct", image_scale=0.75)
    with pytest.raises(ValueError, match="align each temporal view"):
        SweepRoad(sources=("prev",), readout="direct", refine_pose=True)


@pytest.mark.slow
def test_eval_renders_the_novel_views_from_the_views_plane(synth_root, tmp_path):
    from bevgs.cli import main

    assert main(["eval", "--data", str(synth_root), "--novel-views", "--out", str(tmp_path / "x")]) != 0  # no sources
    out = tmp_path / "nv"
    assert main(["eval", "--data", str(synth_root), "--split", "train", "--sources", "right", "--novel-views",
                 "--limit", "1", "--threads", "1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["sweep"]["sources"] == ["right"] and m["sweep"]["readout"] == "direct"
    assert m["sweep"]["frames"][0]["sources_used"] == ["right"]  # the plane was measured, not fallen back
    assert np.isfinite(m["right"]["psnr"]) and np.isfinite(m["aae_cm"]) and m["n_samples"] == 1


def test_the_relief_moves_each_road_point_along_its_ray_onto_the_surface():
    """``relief.surface_depth``: the hit lies on the plane raised by the relief (not above the
    plane's own hit), and its d t / d elevation matches a finite difference."""
    from bevgs.sweep import relief as RL

    g = torch.Generator().manual_seed(3)
    rows, cols = RL.node_shape(GRID)
    span = GRID.cell * RL.NODE_CELLS
    nz, nx = torch.meshgrid(GRID.z_max - span * torch.arange(rows, dtype=torch.float64),
                            GRID.x_min + span * torch.arange(cols, dtype=torch.float64), indexing="ij")
    h = (3.0 * torch.sin(2 * np.pi * nx / 0.8) * torch.cos(2 * np.pi * nz / 0.6)).reshape(-1)  # cm, potholes' slopes
    plane = torch.tensor([0.6, 0.5, -0.3], dtype=torch.float64)
    x = torch.empty(400, dtype=torch.float64).uniform_(GRID.x_min + 0.1, GRID.x_max - 0.1, generator=g)
    z = torch.empty(400, dtype=torch.float64).uniform_(GRID.z_min + 0.1, GRID.z_max - 0.1, generator=g)
    rays = torch.stack([x, torch.full_like(x, F.REF_PLANE_Y), z], 1)
    rays = rays / rays.norm(dim=1, keepdim=True)
    t, index, weight, dt = RL.surface_depth(rays, plane, h, GRID)
    hit = torch.isfinite(t)
    assert float(hit.double().mean()) > 0.95
    p = t[:, None] * rays
    surface_y = F.REF_PLANE_Y - (plane[0] + plane[1] * p[:, 0] + plane[2] * p[:, 2] + (weight * h[index]).sum(1)) / 100
    assert float((p[:, 1] - surface_y)[hit].abs().max()) < RL.INTERSECT_TOLERANCE_M  # m: on the surface
    flat_t, *_ = RL.surface_depth(rays, plane, torch.zeros_like(h), GRID)
    assert float((t - flat_t)[hit].abs().max()) > 0.05  # m: centimetres of relief move the hit by more along the ray
    eps = 1e-4  # cm
    t_up, *_ = RL.surface_depth(rays, plane + torch.tensor([eps, 0, 0], dtype=torch.float64), h, GRID, steps=12)
    t_at, *_ = RL.surface_depth(rays, plane, h, GRID, steps=12)
    both = torch.isfinite(t_up) & torch.isfinite(t_at) & hit
    err = ((dt - (t_up - t_at) / eps).abs() / dt.abs())[both]
    assert float((err < 1e-3).double().mean()) > 0.98  # (a hit on a node cell's edge sees the slope jump)


def _level_rays(K, Rv, uv):
    from bevgs.sweep.direct import _rays_at

    near = [_rays_at(uv + torch.tensor(d, dtype=torch.float64), K, Rv) for d in ((1.0, 0.0), (0.0, 1.0))]
    return _rays_at(uv, K, Rv), near


def test_the_footprint_ratio_is_one_across_a_baseline_and_grows_with_the_distance_behind():
    from bevgs.sweep.scale import footprint_ratio

    K = torch.tensor(K_RSRD, dtype=torch.float64)
    Rv = torch.eye(3, dtype=torch.float64)  # a level camera: the ratio has a closed form
    uv = torch.tensor([[300.0, 400.0], [500.0, 330.0], [700.0, 480.0]], dtype=torch.float64)
    rays, near = _level_rays(K, Rv, uv)
    flat = torch.zeros(3, dtype=torch.float64)
    M = K @ Rv
    points = [SW.direct.road_points(flat, r) for r in (rays, *near)]
    lateral = footprint_ratio(*points, M, K @ torch.tensor([-BASELINE_M, 0.0, 0.0], dtype=torch.float64))
    np.testing.assert_allclose(lateral.numpy(), 1.0, atol=1e-6)
    d = 1.7  # the source 1.7 m behind: a road point at depth z is at z + d there
    behind = footprint_ratio(*points, M, K @ torch.tensor([0.0, 0.0, d], dtype=torch.float64))
    z = points[0][:, 2]
    # image area per road area is f^2 h / z^3 for a level camera: one source pixel spans
    # ((z + d) / z)^1.5 reference pixels (to first order over one pixel)
    np.testing.assert_allclose(behind.numpy(), (((z + d) / z) ** 1.5).numpy(), rtol=0.02)


def _robust_sd(level, theta):
    t, _ = SW.direct._ray_depth(theta, level.rays)
    seen, r, *_ = level.view_terms(t, theta)[0]
    return float(1.4826 * r[seen].abs().median())


def test_a_sharper_view_from_ahead_is_blurred_to_the_reference_s_scale_and_the_others_are_kept():
    from bevgs.sweep.direct import PixelLevel
    from bevgs.sweep.prefilter import gaussian_blur

    grey = SW.direct.grey
    left, sources, K, Rv, R, T = _stereo((0.5, 0.2, -0.1))
    stereo = PixelLevel(grey(left).double(), [grey(sources[0]).double()], K[0].double(), Rv[0].double(),
                        [(R[0, 0].double(), T[0, 0].double())], torch.tensor([0.5, 0.2, -0.1], dtype=torch.float64),
                        1, GRID)
    assert stereo.scale_matches == [0.0]
    x, z = GRID.centres()
    A = np.stack([np.ones(x.size), x.ravel(), z.ravel()], 1)
    for forward, kept in ((1.0, False), (-1.0, True)):
        # the next frame 1 m ahead sees the road at a finer scale than a reference whose
        # optics blur (1.5 px); the previous frame, 1 m behind, at a coarser one
        left, other, R_rel, T_rel, plane = _temporal_scene(forward=forward)
        left = gaussian_blur(left[None], 1.5)[0]
        K, Rv, R, T = (a[0].double() for a in tensors(K_RSRD, R_VERT2CAM, R_rel, T_rel))
        truth = torch.tensor(np.linalg.lstsq(A, plane(x, z).ravel(), rcond=None)[0], dtype=torch.float64)
        args = (grey(left[None]).double(), [grey(other[None]).double()], K, Rv, [(R, T)], truth, 1, GRID)
        plain, matched = PixelLevel(*args, scale_match=0.0), PixelLevel(*args)
        if kept:
            assert matched.scale_matches == [0.0]  # the reference keeps its resolution
        else:
            assert matched.scale_matches[0] > 0
            assert _robust_sd(matched, truth) < 0.8 * _robust_sd(plain, truth)


def test_a_temporal_plane_weighs_less_beside_a_stereo_plane_than_beside_the_mono_one(monkeypatch):
    """``direct.align_views``: a temporal view's covariance is scaled by ``TEMPORAL_SD_FACTOR``
    squared, and by ``TEMPORAL_SD_FACTOR_BESIDE_STEREO`` squared in a frame whose stereo view
    found its plane (frame 0 here; frame 1's stereo alignment failed)."""
    D = SW.direct
    eye = torch.eye(3, dtype=torch.float64).expand(2, 3, 3)
    found = {0: torch.tensor([True, False]), 1: torch.tensor([True, True])}  # per source: right, prev
    coefs = {0: torch.zeros(2, 3, dtype=torch.float64), 1: torch.ones(2, 3, dtype=torch.float64)}

    def stub(reference, sources, K, Rv, R, T, present, prior, free_pose=None, **options):
        s = 1 if free_pose[0] else 0
        cov = torch.where(found[s].view(-1, 1, 1), eye, torch.diag(torch.full((3,), float("inf"))).double())
        return D.DirectPlane(coefs[s], cov, torch.zeros(2, dtype=torch.float64), torch.full((2,), 5000), found[s],
                             [None, None], torch.full((2, 1, 3), float("nan"), dtype=torch.float64))

    monkeypatch.setattr(D, "align_plane", stub)
    images = [torch.zeros(2, 1, 4, 4)] * 2
    fit = D.align_views(torch.zeros(2, 1, 4, 4), images, None, None, torch.zeros(2, 2, 3, 3), torch.zeros(2, 2, 3),
                        torch.ones(2, 2, dtype=torch.bool), torch.zeros(2, 3, dtype=torch.float64), [False, True])
    beside = D.TEMPORAL_SD_FACTOR_BESIDE_STEREO ** 2
    # frame 0: right's plane (0, cov 1) and prev's (1, cov beside): their inverse-variance mean
    assert torch.allclose(fit.coef[0], torch.full((3,), 1.0 / (1.0 + beside), dtype=torch.float64))
    assert torch.allclose(fit.cov[0], eye[0] * beside / (1.0 + beside))
    # frame 1: prev alone, its covariance times the factor against the mono plane
    assert torch.allclose(fit.coef[1], torch.ones(3, dtype=torch.float64))
    assert torch.allclose(fit.cov[1], eye[0] * D.TEMPORAL_SD_FACTOR ** 2)
    assert D.TEMPORAL_SD_FACTOR_BESIDE_STEREO > D.TEMPORAL_SD_FACTOR

"""Masked SSIM, the colour loss and the novel-view image metrics (PSNR, SSIM, LPIPS)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bevgs.metrics.image import LPIPSMetric, NovelViewMetrics, masked_psnr
from bevgs.losses import colour_loss, masked_l1, splat_mask
from bevgs.metrics.ssim import mask_box, masked_ssim, masked_ssim_full_frame, masked_ssim_map

torch.set_num_threads(2)


def _images(seed=0, B=2, H=40, W=56):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, 3, H, W, generator=g)
    y = (x + 0.2 * torch.randn(B, 3, H, W, generator=g)).clamp(0, 1)
    return x, y


def _reference_ssim_map(x, y, window=11, sigma=1.5):
    """Textbook SSIM (Gaussian window, 'valid' convolution) written independently."""
    coords = torch.arange(window, dtype=x.dtype) - (window - 1) / 2
    g = torch.exp(-coords ** 2 / (2 * sigma ** 2))
    g = g / g.sum()
    w2 = (g[:, None] * g[None, :]).expand(x.shape[1], 1, window, window)
    f = lambda t: F.conv2d(t, w2, groups=x.shape[1])  # noqa: E731
    mx, my = f(x), f(y)
    vx, vy, cxy = f(x * x) - mx ** 2, f(y * y) - my ** 2, f(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))


def test_ssim_with_full_mask_is_textbook_ssim_away_from_the_border():
    x, y = _images()
    s, defined = masked_ssim_map(x, y, None)
    ref = _reference_ssim_map(x, y)
    torch.testing.assert_close(s[..., 5:-5, 5:-5], ref, rtol=1e-4, atol=1e-5)
    assert defined.all()
    one = masked_ssim(x, x)
    torch.testing.assert_close(one, torch.ones(2))


@pytest.mark.parametrize("where", ["middle", "edges", "two islands"])
def test_ssim_over_the_masks_box_equals_it_over_the_whole_frame(where):
    x, y = _images(4, B=3, H=48, W=64)
    x, y = x.double().requires_grad_(), y.double()
    mask = torch.zeros(3, 48, 64, dtype=torch.bool)
    if where == "middle":  # a different patch in each image: the box is the batch's union
        mask[0, 10:20, 12:30], mask[1, 25:40, 30:50], mask[2, 15:33, 20:41] = True, True, True
    elif where == "edges":  # the box touches the frame's border on two sides
        mask[:, 30:, :20] = torch.rand(3, 18, 20, generator=torch.Generator().manual_seed(0)) > 0.4
    else:
        mask[:, 2:6, 3:9], mask[1:, 40:45, 50:60] = True, True
    assert mask_box(mask) is not None
    box, full = masked_ssim(x, y, mask), masked_ssim_full_frame(x, y, mask)
    torch.testing.assert_close(box, full, rtol=1e-12, atol=1e-12)
    (g_box,) = torch.autograd.grad(box.sum(), x)
    (g_full,) = torch.autograd.grad(masked_ssim_full_frame(x, y, mask).sum(), x)
    torch.testing.assert_close(g_box, g_full, rtol=1e-10, atol=1e-12)
    assert mask_box(torch.zeros(2, 5, 5, dtype=torch.bool)) is None


def test_masked_loss_ignores_unsplatted_pixels():
    x, y = _images(1)
    mask = torch.zeros(2, 40, 56, dtype=torch.bool)
    mask[:, 10:30, 8:40] = True
    loss, parts = colour_loss(x, y, mask)
    # Anything outside the mask - in the render and in the target - must not matter.
    x2, y2 = x.clone(), y.clone()
    out = ~mask[:, None].expand_as(x)
    x2[out] = torch.rand(int(out.sum()))
    y2[out] = 1.0 - y2[out]
    loss2, parts2 = colour_loss(x2, y2, mask)
    assert float(loss) == pytest.approx(float(loss2), abs=1e-6)
    assert parts["ssim"] == pytest.approx(parts2["ssim"], abs=1e-6)
    # ... while a change inside it does.
    y3 = y.clone()
    y3[:, :, 15, 20] = 1.0 - y3[:, :, 15, 20]
    assert abs(float(colour_loss(x, y3, mask)[0]) - float(loss)) > 1e-5


def test_colour_loss_is_half_l1_half_dssim():
    x, y = _images(2)
    mask = torch.rand(2, 40, 56) > 0.3
    loss, _ = colour_loss(x, y, mask, l1_weight=0.5)
    expect = (0.5 * masked_l1(x, y, mask) + 0.5 * (1 - masked_ssim(x, y, mask))).mean()
    torch.testing.assert_close(loss, expect)
    l1 = ((x - y).abs() * mask[:, None]).sum((1, 2, 3)) / (3 * mask.sum((1, 2)))
    torch.testing.assert_close(masked_l1(x, y, mask), l1)


def test_empty_mask_gives_zero_loss_that_keeps_the_graph():
    x, y = _images(3)
    x.requires_grad_()
    loss, parts = colour_loss(x, y, torch.zeros(2, 40, 56, dtype=torch.bool))
    assert float(loss.detach()) == 0.0 and math.isnan(parts["l1"])
    loss.backward()
    assert torch.count_nonzero(x.grad) == 0


def test_splat_mask_thresholds_detached_alpha():
    a = torch.tensor([[0.2, 0.5, 0.9]], requires_grad=True)
    m = splat_mask(a)
    assert m.tolist() == [[False, True, True]] and not m.requires_grad


def test_masked_psnr_matches_definition():
    x, y = _images(4)
    mask = torch.zeros(2, 40, 56, dtype=torch.bool)
    mask[0, :20] = True
    mask[1, 5:9, 5:9] = True
    p = masked_psnr(x, y, mask)
    for i in range(2):
        mse = ((x[i] - y[i]) ** 2)[:, mask[i]].mean()
        assert float(p[i]) == pytest.approx(float(10 * torch.log10(1 / mse)), rel=1e-5)
    assert math.isnan(float(masked_psnr(x, y, torch.zeros_like(mask))[0]))


def test_lpips_reports_unavailable_without_weights(tmp_path):
    lp = LPIPSMetric(weights=tmp_path / "missing_alexnet.pth")
    assert not lp.available
    assert "missing_alexnet.pth" in lp.reason and "not downloaded" in lp.reason
    x, y = _images(5)
    mask = torch.ones(2, 40, 56, dtype=torch.bool)
    assert lp(x, y, mask) is None
    acc = NovelViewMetrics(lpips=lp)
    acc.update("right", x, y, mask)
    s = acc.summary()["right"]
    assert s["lpips"] is None and s["lpips_unavailable"] == lp.reason
    assert s["psnr"] is not None and s["n_samples"] == 2


@pytest.mark.slow
def test_lpips_with_local_backbone_file_scores_images(tmp_path):
    """With a backbone file on disk (here random AlexNet weights, no network), LPIPS runs:
    zero for identical images, positive for different ones, and a wrong file is refused."""
    from torchvision.models import alexnet

    torch.manual_seed(0)
    path = tmp_path / "alexnet.pth"
    torch.save(alexnet().state_dict(), path)
    lp = LPIPSMetric(weights=path)
    assert lp.available, lp.reason
    x, y = _images(6, H=64, W=64)
    mask = torch.ones(2, 64, 64, dtype=torch.bool)
    same = lp(x, x, mask)
    diff = lp(x, y, mask)
    assert torch.allclose(same, torch.zeros(2), atol=1e-6)
    assert (diff > 1e-4).all()
    bad = tmp_path / "bad.pth"
    torch.save({"features.0.weight": torch.zeros(3)}, bad)
    lpb = LPIPSMetric(weights=bad)
    assert not lpb.available and "could not load" in lpb.reason


def test_remove_error_plane_matches_the_metrics_plane_free_aae():
    from bevgs.losses import remove_error_plane
    from bevgs.metrics.geometry import plane_diagnostics

    gen = torch.Generator().manual_seed(3)
    err = torch.randn(2, 164, 64, generator=gen)
    valid = torch.rand(2, 164, 64, generator=gen) > 0.4
    resid = remove_error_plane(err, valid)
    for b in range(2):
        _, plane_free = plane_diagnostics(err[b].numpy(), valid[b].numpy())
        assert float(resid[b][valid[b]].abs().mean()) == pytest.approx(plane_free, rel=1e-5)


def test_shape_loss_ignores_the_error_plane_and_sees_the_shape():
    """Adding any plane a + b row + c col to the prediction leaves the shape term as it
    is; a pothole the prediction misses raises it. The elevation loss sees both."""
    from bevgs.losses import elevation_loss, shape_loss

    rows, cols = torch.meshgrid(torch.arange(164.0), torch.arange(64.0), indexing="ij")
    gt = torch.zeros(1, 164, 64)
    gt[0, 100:110, 30:40] = -3.0  # a 3 cm pothole
    valid = torch.ones(1, 164, 64, dtype=torch.bool)
    valid[0, :20] = False
    tilted = (2.0 + 0.03 * rows - 0.05 * cols)[None]
    exact = gt + tilted
    assert float(shape_loss(exact, gt, valid)) < 1e-5
    assert float(elevation_loss(exact, gt, valid)) > 1.0
    missed = torch.zeros(1, 164, 64) + tilted
    assert float(shape_loss(missed, gt, valid)) > 0.02  # 100 cells of 3 cm over 9,216: 0.033
    # a frame with no valid cell gives zero and keeps the graph
    pred = torch.zeros(1, 164, 64, requires_grad=True)
    zero = shape_loss(pred, gt, torch.zeros_like(valid))
    zero.backward()
    assert float(zero.detach()) == 0.0 and pred.grad is not None


def test_relief_weighting_counts_a_missed_pothole_by_its_depth():
    """With ``relief_weight`` w a missed pothole's cells weigh 1 + w x their depth (cm),
    capped at ``RELIEF_WEIGHT_CAP_CM``; a flat error weighs as before, and a plane added
    to the prediction still changes nothing."""
    from bevgs.losses import RELIEF_WEIGHT_CAP_CM, SHAPE_BETA_CM, shape_loss
    from bevgs.metrics.geometry import relief

    rows, cols = torch.meshgrid(torch.arange(164.0), torch.arange(64.0), indexing="ij")
    valid = torch.ones(1, 164, 64, dtype=torch.bool)
    flat = torch.zeros(1, 164, 64)
    noise = 0.05 * torch.sign(torch.randn(1, 164, 64, generator=torch.Generator().manual_seed(0)))
    # on a flat GT the weights are all 1: the weighted term is the unweighted one
    assert float(shape_loss(noise, flat, valid, relief_weight=2.0)) == pytest.approx(
        float(shape_loss(noise, flat, valid)), rel=1e-6)
    for depth in (3.0, 30.0):
        gt = flat.clone()
        gt[0, 100:110, 30:40] = -depth
        missed = (1.0 + 0.02 * rows - 0.04 * cols)[None]  # the car plane, no pothole
        weighted = float(shape_loss(missed, gt, valid, relief_weight=1.0))
        # by hand, with the metrics' own (numpy) plane fit
        v = valid[0].numpy()
        weight = 1.0 + np.minimum(np.abs(relief(gt[0].numpy(), v)), RELIEF_WEIGHT_CAP_CM)
        r = np.abs(relief((missed - gt)[0].numpy(), v))
        per_cell = np.where(r < SHAPE_BETA_CM, 0.5 * r * r / SHAPE_BETA_CM, r - 0.5 * SHAPE_BETA_CM)
        assert weighted == pytest.approx(float((weight * per_cell)[v].mean()), rel=1e-4)
        # the pothole's cells weigh by their depth up to the cap: the term is well above the plain one
        assert weighted > 2.5 * float(shape_loss(missed, gt, valid))
        assert float(shape_loss(missed + 2.0 - 0.01 * rows, gt, valid, relief_weight=1.0)) == pytest.approx(
            weighted, rel=1e-4)


@pytest.mark.parametrize("relief_weight", [0.0, 1.0])
def test_shape_loss_gradient_has_no_plane_component(relief_weight):
    """The term's gradient is orthogonal to every plane over the valid cells, so it cannot
    move the reference plane H_ref: only the offsets learn from it (weighted by the GT's
    relief or not)."""
    from bevgs.losses import shape_loss

    gen = torch.Generator().manual_seed(5)
    gt = torch.randn(1, 164, 64, generator=gen)
    valid = torch.rand(1, 164, 64, generator=gen) > 0.3
    pred = torch.randn(1, 164, 64, generator=gen).requires_grad_(True)
    shape_loss(pred, gt, valid, relief_weight=relief_weight).backward()
    g = pred.grad[0][valid[0]].double()
    rows, cols = torch.nonzero(valid[0], as_tuple=True)
    for basis in (torch.ones_like(g), rows.double(), cols.double()):
        assert abs(float(g @ basis)) < 1e-6 * float(g.norm() * basis.norm())

"""Antialiased rendering: the opacity compensation of sub-pixel Gaussians."""

import math

import numpy as np
import pytest
import torch

from bevgs.render import rasterize
from bevgs.render._project import antialias_compensation

W = H = 32
K = torch.tensor([[40.0, 0.0, 16.0], [0.0, 40.0, 16.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
V = torch.eye(4, dtype=torch.float64)


def _one(scale, opacity=1.0, at=(0.0, 0.0, 2.0)):
    means = torch.tensor([at], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    scales = torch.full((1, 3), scale, dtype=torch.float64)
    opac = torch.tensor([opacity], dtype=torch.float64)
    sh = torch.zeros(1, 1, 3, dtype=torch.float64)
    sh[0, 0] = 0.5 / 0.28209479177387814  # white
    return means, quats, scales, opac, sh


def test_the_compensation_is_one_for_large_gaussians_and_the_area_ratio_for_small_ones():
    big = antialias_compensation(*[t[None] for t in _one(0.5)[:3]], V[None], K[None], W, H)
    var_big = (40.0 * 0.5 / 2.0) ** 2  # 100 px^2
    assert float(big) == pytest.approx(var_big / (var_big + 0.3), rel=1e-6) and float(big) > 0.99
    s = 0.002  # 0.04 px at 2 m with f = 40
    small = antialias_compensation(*[t[None] for t in _one(s)[:3]], V[None], K[None], W, H)
    var = (40.0 * s / 2.0) ** 2
    assert float(small) == pytest.approx(var / (var + 0.3), rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["torch", "cpu"])
def test_a_sub_pixel_gaussian_covers_its_own_area_not_the_blurs(backend):
    """Summed over the image, a lone Gaussian's alpha is its opacity times its 2D integral:
    with the compensation the integral of its own footprint (2 pi sigma^2), without it
    that of the 0.3 px^2 blur, 8.5 times more for this one. (The compensated Gaussian is
    faint, so the 1/255 alpha cut drops more of its tails: about a tenth.) Pixel by pixel
    the compensated alpha is the plain one times the factor."""
    s = 0.01  # 0.2 px at 2 m
    args = _one(s, opacity=1.0)
    var = (40.0 * s / 2.0) ** 2
    _, a_plain = rasterize(*args, V, K, W, H, backend=backend)
    _, a_aa = rasterize(*args, V, K, W, H, backend=backend, antialiased=True)
    assert float(a_plain.sum()) == pytest.approx(2 * math.pi * (var + 0.3), rel=0.02)
    assert float(a_aa.sum()) == pytest.approx(2 * math.pi * var, rel=0.12)
    both = a_aa > 1.0 / 255.0
    assert int(both.sum()) >= 4
    np.testing.assert_allclose((a_aa[both] / a_plain[both]).numpy(), var / (var + 0.3), rtol=1e-5)


@pytest.mark.slow
def test_backends_agree_with_the_compensation_and_it_is_differentiable():
    torch.manual_seed(0)
    n = 200
    means = torch.cat([torch.rand(n, 2) - 0.5, 2.0 + torch.rand(n, 1)], 1).double()
    quats = torch.randn(n, 4).double()
    scales = (0.002 + 0.02 * torch.rand(n, 3)).double().requires_grad_(True)
    opac = (0.3 + 0.7 * torch.rand(n)).double()
    sh = (0.3 * torch.randn(n, 4, 3)).double()
    rgb_t, a_t = rasterize(means, quats, scales, opac, sh, V, K, W, H, backend="torch", antialiased=True)
    rgb_c, a_c = rasterize(means, quats, scales, opac, sh, V, K, W, H, backend="cpu", antialiased=True)
    np.testing.assert_allclose(rgb_c.detach().numpy(), rgb_t.detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(a_c.detach().numpy(), a_t.detach().numpy(), atol=1e-5)
    rgb_c.sum().backward()
    g = scales.grad.clone()
    scales.grad = None
    rasterize(means, quats, scales, opac, sh, V, K, W, H, backend="torch", antialiased=True)[0].sum().backward()
    np.testing.assert_allclose(g.numpy(), scales.grad.numpy(), rtol=1e-4, atol=1e-6)
    assert float(g.abs().sum()) > 0


@pytest.mark.slow
def test_grid_gaussians_carry_the_setting_through_copies_and_the_model():
    from bevgs.config import get_preset
    from bevgs.model.bevgs import BEVGS
    from bevgs.render import GridGaussians
    from bevgs.render.testing import rsrd_camera

    cfg = get_preset("cpu")
    n = cfg.model.gaussian_grid.nz * cfg.model.gaussian_grid.nx
    g = GridGaussians.from_elevation(torch.zeros(164, 64), torch.zeros(n, 4, 3), grid=cfg.model.gaussian_grid,
                                     scale=cfg.model.gaussian_scale, antialiased=True)
    assert g.antialiased and g.detach().antialiased and g.to(torch.float64).antialiased
    cam = rsrd_camera(scale=0.125)
    _, a_own = g.render(cam, backend="torch")
    _, a_aa = g.render(cam, backend="torch", antialiased=True)
    _, a_plain = g.render(cam, backend="torch", antialiased=False)
    assert torch.equal(a_own, a_aa) and not torch.equal(a_aa, a_plain)
    cfg.model.pretrained, cfg.model.channels = False, 8
    frame = rsrd_camera(scale=0.5)  # the cpu preset's input size
    K = torch.as_tensor(frame.K, dtype=torch.float32)[None]
    R = torch.as_tensor(frame.R_vert2cam, dtype=torch.float32)[None]
    for flag in (False, True):
        cfg.model.gaussian_antialiased = flag
        model = BEVGS(cfg.model, cfg.data.input_size).eval()
        with torch.no_grad():
            out = model(torch.rand(1, 3, *cfg.data.input_size), K, R)
        assert out["gaussians"].antialiased is flag

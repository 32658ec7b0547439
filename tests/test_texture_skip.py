"""The colour skip of the texture branch and the per-view exposure fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevgs.config import get_preset
from bevgs.frames import GEOMETRY_GRID, elevation_to_y, project, scale_intrinsics, vert2cam
from bevgs.losses import splat_mask
from bevgs.model.exposure import apply_exposure, exposure_corrected, fit_exposure
from bevgs.model.texture import TextureNet
from bevgs.render import SH_C0, GridGaussians
from bevgs.rig import RSRD_RIG  # the camera of every render test

torch.set_num_threads(2)

SCALE = 0.125  # 66 x 120 input


def _skip_net(factor=1, upsample=2):
    cfg = get_preset("cpu")
    cfg.data.image_scale = SCALE
    cfg.model.pretrained = False
    cfg.model.channels = 8
    cfg.model.texture_factor = factor
    cfg.model.gaussian_upsample = upsample
    assert cfg.model.texture_skip == "colour"  # the preset's choice
    H, W = cfg.data.input_size
    net = TextureNet(cfg.model, (H, W), encoder=False).eval()
    with torch.no_grad():  # residual and kernel modulation exactly zero: the skip alone
        net.head.conv[-1].weight.zero_()
        net.head.conv[-1].bias.zero_()
    return net, cfg, (H, W)


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """[H, W, 3] sampled at pixel positions uv [..., 2] (centres at integers, border clamped)."""
    H, W = image.shape[:2]
    u = np.clip(uv[..., 0], 0, W - 1)
    v = np.clip(uv[..., 1], 0, H - 1)
    u0 = np.clip(np.floor(u).astype(int), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, H - 2)
    a, b = (u - u0)[..., None], (v - v0)[..., None]
    return ((1 - a) * (1 - b) * image[v0, u0] + a * (1 - b) * image[v0, u0 + 1] + (1 - a) * b * image[v0 + 1, u0]
            + a * b * image[v0 + 1, u0 + 1])


def test_colour_skip_alone_gives_every_gaussian_the_image_colour_where_it_projects():
    net, cfg, (H, W) = _skip_net()
    g = torch.Generator().manual_seed(0)
    image = torch.rand(1, 3, H, W, generator=g)
    K = scale_intrinsics(RSRD_RIG.K, SCALE)
    R = vert2cam(np.deg2rad(19.0), np.deg2rad(1.0))
    elev = torch.full((1, 164, 64), 3.0)  # flat, so the up-sampled surface is exact
    with torch.no_grad():
        out = net(image, torch.tensor(K, dtype=torch.float32)[None], torch.tensor(R, dtype=torch.float32)[None], elev,
                  features=torch.zeros(1, 8, 17, 30))
    rgb = (out["sh"][0, :, 0] * SH_C0 + 0.5).numpy()  # what the renderer makes of DC
    # Independent expectation (NumPy, float64): each Gaussian centre projected into the
    # left image, the image sampled bilinearly there.
    grid = net.gaussian_grid
    x, z = grid.centres()
    pts = np.stack(np.broadcast_arrays(x, elevation_to_y(np.full(grid.shape, 3.0)), z), -1).reshape(-1, 3)
    uv, depth = project(K, pts @ R.T)
    inside = (depth > 0.1) & (uv[:, 0] >= 0.5) & (uv[:, 0] <= W - 1.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= H - 1.5)
    assert inside.sum() > 5000
    want = _bilinear(image[0].permute(1, 2, 0).double().numpy(), uv)
    np.testing.assert_allclose(rgb[inside], want[inside], atol=2e-5)
    np.testing.assert_allclose(out["sh"][0, :, 1:].numpy(), 0.0)  # no view dependence yet
    outside = depth <= 0.1
    outside |= (uv[:, 0] < -0.5) | (uv[:, 0] > W - 0.5) | (uv[:, 1] < -0.5) | (uv[:, 1] > H - 0.5)
    np.testing.assert_allclose(rgb[outside], 0.5, atol=1e-6)  # unseen Gaussians are grey
    assert out["base_valid"][0].numpy()[inside].all()


def test_colour_skip_alone_reproduces_a_smooth_image_in_the_left_view():
    net, cfg, (H, W) = _skip_net(factor=2, upsample=2)
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    image = torch.stack([0.3 + 0.4 * uu / W, 0.6 - 0.3 * vv / H, 0.4 + 0.1 * torch.sin(uu / 9.0)])[None]
    K = scale_intrinsics(RSRD_RIG.K, SCALE)
    R = vert2cam(np.deg2rad(19.0), 0.0)
    elev = torch.zeros(1, 164, 64)
    with torch.no_grad():
        out = net(image, torch.tensor(K, dtype=torch.float32)[None], torch.tensor(R, dtype=torch.float32)[None], elev,
                  features=torch.zeros(1, 8, 17, 30))
    from bevgs.frames import StereoCamera

    cam = StereoCamera(K, R, 0.12, W, H)
    gs = GridGaussians.from_elevation(elev[0], out["sh"][0], grid=net.gaussian_grid, scale=0.004)
    with torch.no_grad():
        rgb, alpha = gs.render(cam, "left")
    mask = splat_mask(alpha, 0.95)  # away from the patch's edges, where the black background shows
    assert mask.float().mean() > 0.3
    err = (rgb.permute(2, 0, 1) - image[0]).abs()[:, mask]
    assert float(err.mean()) < 0.01 and float(err.quantile(0.99)) < 0.03


def test_paper_branch_has_no_skip_inputs():
    cfg = get_preset("cpu")
    cfg.model.texture_skip = "none"
    cfg.model.channels = 8
    cfg.data.image_scale = SCALE
    net = TextureNet(cfg.model, cfg.data.input_size, encoder=False)
    assert net.decoder.stem[0].in_channels == 9 and not hasattr(net, "kernel")
    with pytest.raises(ValueError, match="texture skip"):
        cfg.model.texture_skip = "rgb"
        TextureNet(cfg.model, cfg.data.input_size, encoder=False)


def test_exposure_fit_recovers_a_known_gain_and_offset():
    g = torch.Generator().manual_seed(1)
    pred = torch.rand(2, 3, 20, 30, generator=g)
    gain = torch.tensor([[1.03, 0.98, 1.01], [0.97, 1.02, 1.0]])
    offset = torch.tensor([[0.01, -0.02, 0.0], [0.0, 0.015, -0.01]])
    target = apply_exposure(pred, gain, offset)
    mask = torch.rand(2, 20, 30, generator=g) > 0.3
    target = torch.where(mask[:, None], target, torch.rand(2, 3, 20, 30, generator=g))  # garbage outside the mask
    got_gain, got_off = fit_exposure(pred, target, mask)
    torch.testing.assert_close(got_gain, gain, atol=1e-5, rtol=0)
    torch.testing.assert_close(got_off, offset, atol=1e-5, rtol=0)
    fixed = exposure_corrected(pred, target, mask)
    torch.testing.assert_close(fixed[:, :, mask[0]][0], target[:, :, mask[0]][0], atol=1e-5, rtol=0)
    # gain only; an empty mask leaves the render alone
    only, zero = fit_exposure(pred, apply_exposure(pred, gain, torch.zeros_like(offset)), mask, offset=False)
    torch.testing.assert_close(only, gain, atol=1e-5, rtol=0)
    assert float(zero.abs().max()) == 0.0
    g1, o1 = fit_exposure(pred, target, torch.zeros_like(mask))
    assert torch.equal(g1, torch.ones_like(g1)) and torch.equal(o1, torch.zeros_like(o1))

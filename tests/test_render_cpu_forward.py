"""The ``cpu`` backend's forward-only path (``_cpu_forward``, taken without a gradient)
against the plain PyTorch reference and against the differentiable path's forward (alpha
bit for bit; colours to float rounding, as the SH sums are numba's here and PyTorch's
there); and the two pieces it rests on: the ellipse box and the depth order."""

import math

import numpy as np
import pytest
import torch

from bevgs.render import opencv_to_pixel_centre_K, rasterize
from bevgs.render import _cpu_forward, _cpu_raster  # numba kernels compile once, cached
from bevgs.render.testing import random_scene, road_scene, rsrd_camera

SCENES = {
    # name: (n, seed, sh_degree, width, height, depth)
    "dense_sh3": (250, 1, 3, 48, 40, 3.0),
    "near": (120, 2, 0, 40, 30, 1.0),  # large footprints, many per tile, early termination
    "wide": (150, 3, 1, 70, 20, 5.0),  # non-square, partial edge tiles
}


def _no_grad(params, viewmat, K, W, H, **kw):
    with torch.no_grad():
        return rasterize(*params, viewmat, K, W, H, backend="cpu", **kw)


def _differentiable(params, viewmat, K, W, H, **kw):
    """The differentiable path's forward (every input requires a gradient)."""
    leaves = [p.detach().clone().requires_grad_() for p in params]
    rgb, alpha = rasterize(*leaves, viewmat, K, W, H, backend="cpu", **kw)
    return rgb.detach(), alpha.detach()


def _assert_same_render(a, b):
    """The same Gaussians drawn at the same pixels: alpha bit for bit, colours to rounding."""
    assert torch.equal(a[1], b[1])
    # (float64 too: the numba SH constants are float32, those of PyTorch's SH are not)
    torch.testing.assert_close(a[0], b[0], rtol=1e-6, atol=1e-6)


def _road(scale=0.08):
    from bevgs.render import GridGaussians

    g = torch.Generator().manual_seed(0)
    road = GridGaussians.from_elevation(torch.randn(164, 64, generator=g),
                                        torch.randn(164 * 64, 4, 3, generator=g) * 0.3,
                                        scale=0.012)
    cam = rsrd_camera(scale)
    viewmat = torch.tensor(cam.viewmat_left(), dtype=torch.float32)
    K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32)
    return [road.means, road.quats, road.scales, road.opacities, road.sh], viewmat, K, \
        cam.width, cam.height


@pytest.mark.parametrize("scene", list(SCENES) + ["road"])
def test_forward_only_matches_reference_and_differentiable_path(scene):
    if scene == "road":
        params, viewmat, K, W, H = _road()
    else:
        n, seed, deg, W, H, depth = SCENES[scene]
        params, viewmat, K, W, H = random_scene(n, seed=seed, sh_degree=deg, width=W, height=H,
                                                depth=depth)
    rgb, alpha = _no_grad(params, viewmat, K, W, H)
    with torch.no_grad():
        rgb_ref, alpha_ref = rasterize(*params, viewmat, K, W, H, backend="torch")
    assert alpha_ref.max() > 0.5, "scene should cover pixels"
    torch.testing.assert_close(rgb, rgb_ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(alpha, alpha_ref, rtol=1e-4, atol=1e-4)
    _assert_same_render((rgb, alpha), _differentiable(params, viewmat, K, W, H))


@pytest.mark.slow
def test_forward_only_on_the_paper_preset_equals_differentiable_path():
    """The scene of the benchmark (672k grid Gaussians at 960x528)."""
    g, cam = road_scene("paper")
    viewmat = torch.tensor(cam.viewmat_left(), dtype=torch.float32)
    K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32)
    params = [g.means, g.quats, g.scales, g.opacities, g.sh]
    rgb, alpha = _no_grad(params, viewmat, K, cam.width, cam.height)
    assert (alpha > 0.99).float().mean() > 0.3
    _assert_same_render((rgb, alpha), _differentiable(params, viewmat, K, cam.width, cam.height))


def test_forward_only_batched_float64_and_background():
    """Cameras batched into one output, float64 arithmetic, a background colour."""
    params, viewmat, K, W, H = random_scene(80, seed=4, sh_degree=2, width=36, height=28)
    params = [p.double() for p in params]
    cams = torch.stack([viewmat, viewmat.clone()]).double()
    cams[1, :3, 3] = torch.tensor([0.3, 0.0, 0.2])
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]], dtype=torch.float64)
    rgb, alpha = _no_grad(params, cams, K.double(), W, H, background=bg)
    assert rgb.dtype == torch.float64 and rgb.shape == (2, H, W, 3)
    _assert_same_render((rgb, alpha), _differentiable(params, cams, K.double(), W, H,
                                                      background=bg))
    with torch.no_grad():
        rgb_ref, _ = rasterize(*params, cams, K.double(), W, H, backend="torch", background=bg)
    torch.testing.assert_close(rgb, rgb_ref, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("tile_size", [4, 32, 64, 128])
def test_forward_only_does_not_depend_on_the_tile_size(tile_size):
    """Each pixel composites the same Gaussians in the same order whatever the tiles, so
    the image is the same bit for bit; 64 fills a whole row of the finished-pixel mask and
    128 (over ``MAX_TILE``) takes the differentiable path's kernels."""
    n, seed, deg, W, H, depth = SCENES["near"]
    params, viewmat, K, W, H = random_scene(n, seed=seed, sh_degree=deg, width=150, height=70,
                                            depth=depth)
    rgb, alpha = _no_grad(params, viewmat, K, W, H)
    rgb_t, alpha_t = _no_grad(params, viewmat, K, W, H, tile_size=tile_size)
    assert torch.equal(rgb, rgb_t) and torch.equal(alpha, alpha_t)


def _sigma(mx, my, ca, cb, cc, px, py):
    """The compositing's float32 sigma at pixel centres (px + 0.5, py + 0.5)."""
    f = np.float32
    dx = f(mx) - (px.astype(f) + f(0.5))
    dy = f(my) - (py.astype(f) + f(0.5))
    return f(0.5) * (f(ca) * dx * dx + f(cc) * dy * dy) + f(cb) * dx * dy


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["round", "elongated", "needle", "large"])
def test_ellipse_box_leaves_out_only_pixels_the_cut_rejects(kind):
    """Inside the 3-sigma pixel box, every pixel outside the ellipse box has a float32
    sigma above the cut (so the compositing would skip it); the ellipse box lies within
    the pixel box and is much smaller for round Gaussians."""
    rng = np.random.default_rng(["round", "elongated", "needle", "large"].index(kind))
    f = np.float32
    shrunk = 0
    for _ in range(300):
        ratio, size = {"round": (1.5, 1.0), "elongated": (30.0, 3.0), "needle": (1e5, 30.0),
                       "large": (2.0, 80.0)}[kind]
        s1 = rng.uniform(0.3, 1.0) * size
        s2 = s1 * rng.uniform(1.0, ratio)
        th = rng.uniform(0, np.pi)
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        cov = R @ np.diag([s1 * s1 + 0.3, s2 * s2 + 0.3]) @ R.T
        det = cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2
        ca, cb, cc = f(cov[1, 1] / det), f(-cov[0, 1] / det), f(cov[0, 0] / det)
        op = f(rng.uniform(0.01, 1.0))
        cut = f(np.log(max(op, f(1 / 255)) / f(1 / 255)) + f(1e-3))
        mx, my = f(rng.uniform(-20, 300)), f(rng.uniform(-20, 200))
        extend = min(3.33, math.sqrt(2 * math.log(op * 255)))
        rx = math.ceil(extend * math.sqrt(cov[0, 0]))
        ry = math.ceil(extend * math.sqrt(cov[1, 1]))
        box = _cpu_raster.pixel_box(mx, my, f(rx), f(ry), 280, 180)
        tight = _cpu_raster.ellipse_box(*box, mx, my, ca, cb, cc, cut)
        assert box[0] <= tight[0] and box[1] <= tight[1]
        assert tight[2] <= box[2] and tight[3] <= box[3]
        if box[0] > box[2] or box[1] > box[3]:
            continue
        py, px = np.mgrid[box[1]:box[3] + 1, box[0]:box[2] + 1]
        outside = ((px < tight[0]) | (px > tight[2]) | (py < tight[1]) | (py > tight[3]))
        sigma = _sigma(mx, my, ca, cb, cc, px, py)
        assert np.all(sigma[outside] > cut)
        shrunk += outside.mean()
    if kind == "round":
        assert shrunk / 300 > 0.2


def test_depth_order_is_stable_and_drops_the_culled():
    depth = np.array([2.0, 1.0, np.inf, 1.0, 0.5, 2.0, np.inf, 1.0], dtype=np.float32)
    expect = [4, 1, 3, 7, 0, 5]
    assert _cpu_forward.depth_order(depth).tolist() == expect
    assert _cpu_forward.depth_order(depth.astype(np.float64)).tolist() == expect
    rng = np.random.default_rng(0)
    d = rng.choice(np.float32([0.1, 0.2, 0.30000001, 7.0, np.inf]), 5000)
    assert np.array_equal(_cpu_forward.depth_order(d),
                          np.argsort(d, kind="stable")[:np.count_nonzero(d < np.inf)])

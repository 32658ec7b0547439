"""The ``cpu`` (numba) backend against the ``torch`` reference, and rendering behaviour
that every backend must show (ordering, empty scenes, cameras inside the Gaussians)."""

import pytest
import torch

from bevgs.render import rasterize
from bevgs.render.testing import random_scene

CPU_BACKENDS = ["torch", "cpu"]
NAMES = ["means", "quats", "scales", "opacities", "sh"]


def _render_and_grads(backend, params, viewmat, K, W, H, background=None, seed=7):
    params = [p.detach().clone().requires_grad_() for p in params]
    extra = [] if background is None else [background.detach().clone().requires_grad_()]
    rgb, alpha = rasterize(*params, viewmat, K, W, H, backend=backend,
                           background=extra[0] if extra else None)
    g = torch.Generator().manual_seed(seed)
    w_rgb = torch.randn(rgb.shape, generator=g, dtype=rgb.dtype)
    w_alpha = torch.randn(alpha.shape, generator=g, dtype=alpha.dtype)
    loss = (rgb * w_rgb).sum() + (alpha * w_alpha).sum()
    grads = torch.autograd.grad(loss, params + extra)
    return rgb.detach(), alpha.detach(), grads


def _assert_grads_close(a, b, names):
    for name, x, y in zip(names, a, b):
        assert y.abs().max() > 0, f"reference gradient of {name} is all zero: weak test"
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-4 * y.abs().max(), msg=name)


SCENES = {
    # name: (n, seed, sh_degree, width, height, depth)
    "small": (40, 0, 1, 32, 24, 4.0),
    "dense_sh3": (250, 1, 3, 48, 40, 3.0),
    "near": (120, 2, 0, 40, 30, 1.0),  # large footprints, many per tile, early termination
    "wide": (150, 3, 1, 70, 20, 5.0),  # non-square, partial edge tiles
}


@pytest.mark.parametrize("scene", list(SCENES))
def test_cpu_matches_torch_reference(scene):
    n, seed, deg, W, H, depth = SCENES[scene]
    params, viewmat, K, W, H = random_scene(n, seed=seed, sh_degree=deg, width=W, height=H,
                                            depth=depth)
    ref = _render_and_grads("torch", params, viewmat, K, W, H)
    out = _render_and_grads("cpu", params, viewmat, K, W, H)
    assert ref[1].max() > 0.5, "scene should cover pixels"
    torch.testing.assert_close(out[0], ref[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out[1], ref[1], rtol=1e-4, atol=1e-4)
    _assert_grads_close(out[2], ref[2], NAMES)


def test_cpu_matches_torch_with_background_and_cameras():
    """Background gradient, and one scene seen by a batch of two cameras."""
    params, viewmat, K, W, H = random_scene(80, seed=4, width=36, height=28)
    cams = torch.stack([viewmat, viewmat.clone()])
    cams[1, :3, 3] = torch.tensor([0.3, 0.0, 0.2])
    bg = torch.tensor([[0.2, 0.5, 0.9], [1.0, 0.0, 0.3]])
    ref = _render_and_grads("torch", params, cams, K, W, H, background=bg)
    out = _render_and_grads("cpu", params, cams, K, W, H, background=bg)
    assert out[0].shape == (2, H, W, 3) and out[1].shape == (2, H, W)
    torch.testing.assert_close(out[0], ref[0], rtol=1e-4, atol=1e-4)
    _assert_grads_close(out[2], ref[2], NAMES + ["background"])
    # Batched rendering equals rendering each camera alone.
    for i in range(2):
        rgb_i, _ = rasterize(*params, cams[i], K, W, H, backend="cpu", background=bg[i])
        torch.testing.assert_close(rgb_i, out[0][i])


def test_cpu_matches_torch_with_camera_gradient():
    """A gradient into the view matrix (camera refinement) takes the PyTorch projection."""
    params, viewmat, K, W, H = random_scene(60, seed=8, width=32, height=24)

    def run(backend):
        V = viewmat.clone().requires_grad_()
        rgb, _ = rasterize(*params, V, K, W, H, backend=backend)
        w = torch.randn(rgb.shape, generator=torch.Generator().manual_seed(1))
        return rgb.detach(), torch.autograd.grad((rgb * w).sum(), V)[0]

    (rgb_ref, g_ref), (rgb, g) = run("torch"), run("cpu")
    torch.testing.assert_close(rgb, rgb_ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(g, g_ref, rtol=1e-4, atol=1e-4 * g_ref.abs().max())


@pytest.mark.slow
def test_cpu_matches_torch_on_road():
    """Grid Gaussians on a bumpy road seen by the RSRD-like camera (dense, opaque, near
    ties in depth order), with slightly rotated, anisotropic Gaussians so that every
    input has a gradient."""
    from bevgs.render import GridGaussians, opencv_to_pixel_centre_K
    from bevgs.render.testing import rsrd_camera

    g = torch.Generator().manual_seed(0)
    ele = torch.randn(164, 64, generator=g)
    sh = torch.randn(164 * 64, 4, 3, generator=g) * 0.3
    road = GridGaussians.from_elevation(ele, sh, scale=0.012)  # on the 3 cm geometry grid
    quats = road.quats + 0.2 * torch.randn(road.quats.shape, generator=g)
    scales = road.scales * (1 + 0.3 * torch.rand(road.scales.shape, generator=g))
    opac = road.opacities * 0.97
    params = [road.means, quats, scales, opac, road.sh]
    cam = rsrd_camera(0.08)
    viewmat = torch.tensor(cam.viewmat_left(), dtype=torch.float32)
    K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32)
    ref = _render_and_grads("torch", params, viewmat, K, cam.width, cam.height)
    out = _render_and_grads("cpu", params, viewmat, K, cam.width, cam.height)
    assert (ref[1] > 0.99).float().mean() > 0.2, "road should cover a good part of the image"
    torch.testing.assert_close(out[0], ref[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out[1], ref[1], rtol=1e-4, atol=1e-4)
    _assert_grads_close(out[2], ref[2], NAMES)


def test_cpu_forward_without_grad_matches_reference():
    """Inference uses the fused numba projection; it must give the same image."""
    params, viewmat, K, W, H = random_scene(200, seed=5, sh_degree=2, width=40, height=32)
    with torch.no_grad():
        rgb_ref, a_ref = rasterize(*params, viewmat, K, W, H, backend="torch")
        rgb, a = rasterize(*params, viewmat, K, W, H, backend="cpu")
    torch.testing.assert_close(rgb, rgb_ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(a, a_ref, rtol=1e-4, atol=1e-4)


def test_cpu_sh_only_gradient_matches_reference():
    """Texture training: only SH (and the background) learn, the geometry is fixed; the cpu
    backend then projects in numba and differentiates the colours only."""
    params, viewmat, K, W, H = random_scene(150, seed=6, sh_degree=1, width=40, height=32)
    bg = torch.tensor([0.5, 0.2, 0.1])

    def run(backend):
        sh = params[4].clone().requires_grad_()
        b = bg.clone().requires_grad_()
        rgb, alpha = rasterize(*params[:4], sh, viewmat, K, W, H, backend=backend, background=b)
        w = torch.randn(rgb.shape, generator=torch.Generator().manual_seed(0))
        return (rgb.detach(), alpha.detach()) + torch.autograd.grad((rgb * w).sum(), [sh, b])

    ref, out = run("torch"), run("cpu")
    torch.testing.assert_close(out[0], ref[0], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out[1], ref[1], rtol=1e-4, atol=1e-4)
    _assert_grads_close(out[2:], ref[2:], ["sh", "background"])


@pytest.mark.slow
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_gradcheck_double(backend):
    """Finite differences against the analytic gradient on a tiny float64 scene."""
    params, viewmat, K, W, H = random_scene(4, seed=11, width=8, height=6, depth=3.0)
    params = [p.double() for p in params]
    # Four overlapping Gaussians spread over the image, 1-2 px wide, at different depths.
    params[0] = torch.tensor([[-0.7, -0.45, 3.0], [0.75, -0.4, 3.3], [-0.6, 0.5, 2.7],
                              [0.65, 0.45, 3.1]], dtype=torch.float64)
    params[2] = params[2] * 0 + torch.tensor([[0.3, 0.2, 0.25], [0.25, 0.35, 0.2],
                                              [0.2, 0.3, 0.3], [0.35, 0.25, 0.2]],
                                             dtype=torch.float64)
    params[3] = torch.tensor([0.6, 0.5, 0.7, 0.4], dtype=torch.float64)
    params = [p.requires_grad_() for p in params]

    def f(*p):
        rgb, alpha = rasterize(*p, viewmat.double(), K.double(), W, H, backend=backend)
        return rgb, alpha

    rgb, alpha = f(*params)
    assert (alpha > 0.05).float().mean() > 0.3
    # Full Jacobian for the cpu backend (hand-written backward); the reference's backward
    # is autograd's, so a random projection of it (fast mode) is enough.
    assert torch.autograd.gradcheck(f, params, eps=1e-6, atol=1e-5, rtol=1e-4,
                                    fast_mode=(backend == "torch"))


def _two_gaussians(front_first: bool):
    """A near, nearly opaque red Gaussian in front of a far green one, both centred."""
    means = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 5.0]])
    scales = torch.tensor([[0.05, 0.05, 0.05], [0.5, 0.5, 0.5]])  # 1 px and 4 px wide
    sh = torch.zeros(2, 1, 3)
    sh[0, 0] = torch.tensor([0.5, -0.5, -0.5]) / 0.28209479177387814  # colour (1, 0, 0)
    sh[1, 0] = torch.tensor([-0.5, 0.5, -0.5]) / 0.28209479177387814  # colour (0, 1, 0)
    opac = torch.tensor([0.995, 0.995])
    order = [0, 1] if front_first else [1, 0]
    quats = torch.tensor([[1.0, 0, 0, 0]] * 2)
    return means[order], quats, scales[order], opac[order], sh[order]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("front_first", [True, False])
def test_near_opaque_gaussian_hides_far_one(backend, front_first):
    K = torch.tensor([[40.0, 0, 16.5], [0, 40.0, 16.5], [0, 0, 1]])  # axis at pixel (16, 16)
    rgb, alpha = rasterize(*_two_gaussians(front_first), torch.eye(4), K, 32, 32, backend=backend)
    centre = rgb[16, 16]
    assert centre[0] > 0.99 and centre[1] < 0.01, centre
    assert alpha[16, 16] > 0.99
    # Far from the small red one, the large green one shows.
    assert rgb[16, 22, 1] > 0.25 and rgb[16, 22, 0] < 1e-3


def _assert_blank(rgb, alpha, background=None):
    bg = torch.zeros(3) if background is None else background
    torch.testing.assert_close(rgb, bg.expand_as(rgb).contiguous())
    torch.testing.assert_close(alpha, torch.zeros_like(alpha))


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("case", ["empty", "behind", "off_screen"])
def test_scenes_that_render_nothing(backend, case):
    params, viewmat, K, W, H = random_scene(30, seed=3, width=24, height=16)
    if case == "empty":
        params = [p[:0] for p in params]
    elif case == "behind":
        params[0] = params[0] * torch.tensor([1.0, 1.0, -1.0])  # all at z < 0
    else:
        params[0] = params[0] + torch.tensor([50.0, 0.0, 0.0])  # far right of the view
    params = [p.requires_grad_() for p in params]
    bg = torch.tensor([0.1, 0.2, 0.3])
    rgb, alpha = rasterize(*params, viewmat, K, W, H, backend=backend, background=bg)
    assert rgb.shape == (H, W, 3) and alpha.shape == (H, W)
    _assert_blank(rgb, alpha, bg)
    (rgb.sum() + alpha.sum()).backward()
    for p in params:
        assert p.grad is None or torch.all(p.grad == 0)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_camera_inside_the_gaussians(backend):
    """Gaussians around and behind the camera: those at depth <= near plane are culled,
    the rest render, and nothing is NaN (values or gradients)."""
    g = torch.Generator().manual_seed(0)
    means = torch.randn(200, 3, generator=g) * 0.5  # a cloud around the camera centre
    means[0] = 0.0  # one exactly at the camera centre
    means[1] = torch.tensor([0.0, 0.0, 0.005])  # one in front of it but inside the near plane
    quats = torch.randn(200, 4, generator=g)
    scales = torch.full((200, 3), 0.05)
    opac = torch.full((200,), 0.8)
    sh = torch.randn(200, 4, 3, generator=g) * 0.3
    params = [t.requires_grad_() for t in (means, quats, scales, opac, sh)]
    K = torch.tensor([[30.0, 0, 20], [0, 30.0, 15], [0, 0, 1]])
    rgb, alpha = rasterize(*params, torch.eye(4), K, 40, 30, backend=backend)
    assert torch.isfinite(rgb).all() and torch.isfinite(alpha).all()
    assert alpha.max() > 0.5
    (rgb.sum() + alpha.sum()).backward()
    for p in params:
        assert torch.isfinite(p.grad).all()
    behind = means[:, 2] <= 0.01
    assert torch.all(params[4].grad[behind] == 0)  # culled Gaussians get no gradient
    # Culling equals removing them.
    keep = ~behind
    rgb2, _ = rasterize(*(p.detach()[keep] for p in params), torch.eye(4), K, 40, 30,
                        backend=backend)
    torch.testing.assert_close(rgb.detach(), rgb2, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_pixel_centre_convention(backend):
    """A small Gaussian on the optical axis is brightest at the pixel whose centre is (cx, cy):
    with cx = cy = 8.5 that is pixel (8, 8), as in gsplat."""
    means = torch.tensor([[0.0, 0.0, 2.0]])
    params = [means, torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), 0.01),
              torch.tensor([0.9]), torch.ones(1, 1, 3)]
    K = torch.tensor([[100.0, 0, 8.5], [0, 100.0, 8.5], [0, 0, 1]])
    _, alpha = rasterize(*params, torch.eye(4), K, 17, 17, backend=backend)
    assert divmod(int(alpha.argmax()), 17) == (8, 8)
    torch.testing.assert_close(alpha[8, 7], alpha[8, 9])  # symmetric about the centre


def test_unknown_backend():
    params, viewmat, K, W, H = random_scene(3)
    with pytest.raises(ValueError, match="unknown backend"):
        rasterize(*params, viewmat, K, W, H, backend="vulkan")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without CUDA")
def test_gsplat_backend_without_cuda_is_a_clear_error():
    params, viewmat, K, W, H = random_scene(3)
    with pytest.raises(RuntimeError, match="CUDA"):
        rasterize(*params, viewmat, K, W, H, backend="gsplat")

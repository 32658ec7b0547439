"""The ``gsplat`` backend (CUDA) against the ``cpu`` backend: images and gradients.

Skipped without CUDA: gsplat's rasteriser has no CPU implementation, so these run
only on a machine with a GPU (the device check in the render issue).
"""

import pytest
import torch

from bevgs.render import opencv_to_pixel_centre_K, rasterize
from bevgs.render.testing import random_scene, road_scene

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="the gsplat backend needs CUDA; none on this machine")]
NAMES = ["means", "quats", "scales", "opacities", "sh"]


def _run(backend, params, viewmat, K, W, H, device, background=None):
    params = [p.detach().to(device).clone().requires_grad_() for p in params]
    bg = None if background is None else background.to(device)
    rgb, alpha = rasterize(*params, viewmat.to(device), K.to(device), W, H, backend=backend,
                           background=bg)
    g = torch.Generator().manual_seed(3)
    w1 = torch.randn(rgb.shape, generator=g).to(device)
    w2 = torch.randn(alpha.shape, generator=g).to(device)
    grads = torch.autograd.grad((rgb * w1).sum() + (alpha * w2).sum(), params)
    return rgb.detach().cpu(), alpha.detach().cpu(), [x.cpu() for x in grads]


def _compare(params, viewmat, K, W, H, background=None, grad_rtol=1e-3):
    ref = _run("cpu", params, viewmat, K, W, H, "cpu", background)
    out = _run("gsplat", params, viewmat, K, W, H, "cuda", background)
    # Pixels may differ where a Gaussian sits exactly on the 1/255 or 1e-4 thresholds
    # (CUDA's __expf is not libm's expf); require the bulk to agree to 1e-4.
    diff = (out[0] - ref[0]).abs()
    assert diff.max() < 1e-2 and (diff > 1e-4).float().mean() < 1e-3, diff.max()
    torch.testing.assert_close(out[1], ref[1], rtol=1e-3, atol=1e-3)
    for name, a, b in zip(NAMES, out[2], ref[2]):
        atol = grad_rtol * max(float(b.abs().max()), 1e-6)
        torch.testing.assert_close(a, b, rtol=grad_rtol, atol=atol, msg=name)


@pytest.mark.parametrize("seed", [0, 1])
def test_gsplat_matches_cpu_random(seed):
    params, viewmat, K, W, H = random_scene(400, seed=seed, sh_degree=3, width=64, height=48)
    _compare(params, viewmat, K, W, H, background=torch.tensor([0.3, 0.6, 0.1]))


def test_gsplat_matches_cpu_road():
    g, cam = road_scene("cpu", image_scale=0.25)
    viewmat = torch.tensor(cam.viewmat_left(), dtype=torch.float32)
    K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32)
    _compare([g.means, g.quats, g.scales, g.opacities, g.sh], viewmat, K, cam.width, cam.height)

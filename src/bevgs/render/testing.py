"""Synthetic scenes for the render tests and the benchmark.

``rsrd_camera`` is the RSRD rig (``rig.RSRD_RIG``) pitched down at the road; ``road_scene``
lays grid Gaussians on a random bumpy road for a preset; ``random_scene`` is a cloud of random
Gaussians.
"""

from __future__ import annotations

import torch

from bevgs.frames import StereoCamera, scale_intrinsics, vert2cam
from bevgs.rig import RSRD_RIG


def rsrd_camera(scale: float = 1.0) -> StereoCamera:
    """The RSRD rig's cameras at ``scale`` of its frames, cropped to the rows the models keep,
    pitched 0.33 rad down and rolled 0.01 rad."""
    return StereoCamera(scale_intrinsics(RSRD_RIG.K, scale), vert2cam(0.33, 0.01), RSRD_RIG.baseline,
                        round(RSRD_RIG.width * scale), round(RSRD_RIG.crop_rows * scale))


def random_scene(n: int = 60, seed: int = 0, sh_degree: int = 1, dtype=torch.float32,
                 width: int = 48, height: int = 40, depth: float = 4.0):
    """Random Gaussians in front of an identity camera: (params list, viewmat, K, W, H)."""
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * torch.tensor([0.8, 0.6, 0.7],
                                                                      dtype=dtype)
    means[:, 2] += depth
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * 0.08 + 0.01
    opacities = torch.rand(n, generator=g, dtype=dtype) * 0.9 + 0.05
    sh = torch.randn(n, (sh_degree + 1) ** 2, 3, generator=g, dtype=dtype) * 0.4
    viewmat = torch.eye(4, dtype=dtype)
    f = 1.1 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    return [means, quats, scales, opacities, sh], viewmat, K, width, height


def road_scene(preset: str = "cpu", seed: int = 0, image_scale: float | None = None,
               bumps_cm: float = 2.0):
    """(GridGaussians, StereoCamera): a bumpy road on the preset's Gaussian grid, SH of
    degree 1 with a smooth random texture, seen by the RSRD-like camera at the preset's
    image scale (or ``image_scale``)."""
    from ..config import get_preset
    from .gaussians import GridGaussians

    cfg = get_preset(preset)
    nz, nx = cfg.model.gaussian_grid_shape
    g = torch.Generator().manual_seed(seed)
    # Bumps: smooth noise (coarse noise, bilinearly up-sampled by from_elevation).
    coarse = torch.randn(1, 1, 21, 8, generator=g) * bumps_cm
    ele = torch.nn.functional.interpolate(coarse, size=(164, 64), mode="bilinear",
                                          align_corners=False)[0, 0]
    tex = torch.randn(1, 12, 41, 16, generator=g) * 0.3
    tex = torch.nn.functional.interpolate(tex, size=(nz, nx), mode="bilinear",
                                          align_corners=False)[0]  # [12, nz, nx]
    sh = tex.permute(1, 2, 0).reshape(nz * nx, 4, 3).contiguous()
    gaussians = GridGaussians.from_elevation(ele, sh, scale=cfg.model.gaussian_scale,
                                             opacity=cfg.model.gaussian_opacity)
    return gaussians, rsrd_camera(cfg.data.image_scale if image_scale is None else image_scale)

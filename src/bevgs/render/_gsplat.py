"""The ``gsplat`` backend: gsplat's fused CUDA rasteriser (needs CUDA and gsplat installed)."""

from __future__ import annotations

import torch
from torch import Tensor


def available() -> bool:
    """True when gsplat imports and a CUDA device is present."""
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except ImportError:
        return False
    return True


def rasterize_batch(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                    viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int,
                    eps2d: float, near_plane: float, far_plane: float,
                    tile_size: int) -> tuple[Tensor, Tensor]:
    """I images: Gaussians [I, N, ...], viewmats [I, 4, 4], Ks [I, 3, 3] ->
    (rgb [I, H, W, 3], alpha [I, H, W]), no background."""
    from gsplat import rasterization

    rgb, alpha, _ = rasterization(
        means, quats, scales, opacities, sh, viewmats[:, None], Ks[:, None], width, height,
        near_plane=near_plane, far_plane=far_plane, eps2d=eps2d, sh_degree=sh_degree,
        packed=False, tile_size=tile_size, rasterize_mode="classic", radius_clip=0.0,
    )  # [I, 1, H, W, 3], [I, 1, H, W, 1]
    return rgb[:, 0], alpha[:, 0, ..., 0]

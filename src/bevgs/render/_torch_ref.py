"""The ``torch`` backend: a plain PyTorch reference of 3DGS tile rasterisation.

Written to be read and trusted, not to be fast: gradients come from autograd, and
the fast backends are tested against it. It follows gsplat's rasteriser rule for
rule, on 16x16 tiles:

1. every visible Gaussian is listed in each tile its box touches, and each
   tile's list is sorted front to back by depth (ties: lower index first);
2. for every pixel of a tile and every Gaussian of its list,
   ``alpha = min(0.999, opacity * exp(-sigma))`` with
   ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``; Gaussians with ``alpha < 1/255``
   (or ``sigma < 0``) are skipped;
3. front-to-back compositing ``C = sum_i c_i alpha_i T_i``, ``T_{i+1} = T_i (1 - alpha_i)``,
   which stops before the Gaussian that would bring ``T`` to 1e-4 or below;
   the returned alpha is ``1 - T``.

Memory is bounded by working one tile at a time, under activation checkpointing
when a gradient is needed, so the paper scene (672k Gaussians, 528x960) runs in
a few hundred MB.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from ._project import ALPHA_MAX, ALPHA_THRESHOLD, T_THRESHOLD


def tile_intersections(means2d: Tensor, radii: Tensor, depths: Tensor, width: int, height: int,
                       tile_size: int) -> tuple[Tensor, Tensor]:
    """(offsets [n_tiles + 1], gauss_ids [M]): the Gaussians of tile t, front to back, are
    ``gauss_ids[offsets[t]:offsets[t + 1]]``. Tiles are numbered row-major."""
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    ids = torch.nonzero((radii > 0).all(dim=-1))[:, 0]
    ids = ids[torch.argsort(depths[ids], stable=True)]  # front to back, ties by index
    m = means2d.detach()[ids]
    r = radii[ids].to(m.dtype)
    limit = torch.tensor([tiles_x, tiles_y], device=m.device)
    lo = torch.minimum(torch.floor((m - r) / tile_size).long().clamp_min(0), limit)
    hi = torch.minimum(torch.ceil((m + r) / tile_size).long().clamp_min(0), limit)
    span = hi - lo  # [n, 2] tiles covered along x and y
    counts = span.prod(dim=-1)
    owner = torch.repeat_interleave(torch.arange(len(ids), device=m.device), counts)  # [M]
    first = torch.cumsum(counts, 0) - counts
    k = torch.arange(len(owner), device=m.device) - first[owner]  # rank in the owner's box
    tx = lo[owner, 0] + k % span[owner, 0]
    ty = lo[owner, 1] + k // span[owner, 0]
    tile = ty * tiles_x + tx
    order = torch.argsort(tile, stable=True)  # stable: keeps depth order within a tile
    per_tile = torch.bincount(tile, minlength=tiles_x * tiles_y)
    offsets = torch.cat([per_tile.new_zeros(1), torch.cumsum(per_tile, 0)])
    return offsets, ids[owner[order]]


def composite(pixels: Tensor, means2d: Tensor, conics: Tensor, colors: Tensor,
              opacities: Tensor) -> tuple[Tensor, Tensor]:
    """Front-to-back compositing of L depth-sorted Gaussians at P pixels.

    pixels [P, 2] (x, y) px; means2d [L, 2]; conics [L, 3]; colors [L, 3]; opacities [L].
    Returns (rgb [P, 3], final transmittance T [P]).
    """
    d = means2d[:, None, :] - pixels[None, :, :]  # [L, P, 2]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = (conics[:, i, None] for i in range(3))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy  # [L, P]
    alpha = torch.clamp_max(opacities[:, None] * torch.exp(-sigma), ALPHA_MAX)
    used = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    # T after each Gaussian is non-increasing, so "stop before the Gaussian that brings
    # T to 1e-4" keeps exactly the Gaussians whose T-after is still above 1e-4.
    with torch.no_grad():
        used &= torch.cumprod(1 - alpha, dim=0) > T_THRESHOLD
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1 - alpha, dim=0)  # [L, P]
    T_before = torch.cat([torch.ones_like(T_after[:1]), T_after[:-1]], dim=0)
    weights = alpha * T_before
    return weights.transpose(0, 1) @ colors, T_after[-1]


def rasterize_image(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor,
                    depths: Tensor, radii: Tensor, width: int, height: int,
                    tile_size: int = 16) -> tuple[Tensor, Tensor]:
    """Rasterise one image of projected Gaussians [N, ...] -> (rgb [H, W, 3], alpha [H, W])."""
    offsets, gids = tile_intersections(means2d, radii, depths, width, height, tile_size)
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    dev, dt = means2d.device, means2d.dtype
    # Pixel centres of a tile relative to its corner.
    iy, ix = torch.meshgrid(torch.arange(tile_size, device=dev, dtype=dt),
                            torch.arange(tile_size, device=dev, dtype=dt), indexing="ij")
    local = torch.stack([ix, iy], dim=-1).reshape(-1, 2) + 0.5  # [ts*ts, 2]
    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means2d, conics, colors, opacities))
    empty_rgb = torch.zeros(tile_size * tile_size, 3, device=dev, dtype=dt)
    empty_T = torch.ones(tile_size * tile_size, device=dev, dtype=dt)
    rgbs, Ts = [], []
    for t in range(tiles_x * tiles_y):
        g = gids[offsets[t]:offsets[t + 1]]
        if len(g) == 0:
            rgbs.append(empty_rgb)
            Ts.append(empty_T)
            continue
        corner = torch.tensor([(t % tiles_x) * tile_size, (t // tiles_x) * tile_size],
                              device=dev, dtype=dt)
        args = (local + corner, means2d[g], conics[g], colors[g], opacities[g])
        rgb, T = checkpoint(composite, *args, use_reentrant=False) if grad else composite(*args)
        rgbs.append(rgb)
        Ts.append(T)

    def assemble(tiles: list[Tensor], channels: int) -> Tensor:
        x = torch.stack(tiles).reshape(tiles_y, tiles_x, tile_size, tile_size, channels)
        x = x.permute(0, 2, 1, 3, 4).reshape(tiles_y * tile_size, tiles_x * tile_size, channels)
        return x[:height, :width]

    rgb = assemble(rgbs, 3)
    alpha = 1 - assemble(Ts, 1)[..., 0]
    return rgb, alpha

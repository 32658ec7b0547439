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

Memory is bounded by compositing a chunk of tiles at a time (lists padded to the
chunk's longest), under activation checkpointing when a gradient is needed, so the
paper scene (672k Gaussians, 528x960) runs in a few hundred MB.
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
    """Front-to-back compositing of L depth-sorted Gaussians at P pixels, for B tiles.

    pixels [B, P, 2] (x, y) px; means2d [B, L, 2]; conics [B, L, 3]; colors [B, L, 3];
    opacities [B, L] (lists shorter than L are padded with opacity 0, which is never
    used: its alpha is below 1/255). Returns (rgb [B, P, 3], final transmittance [B, P]).
    """
    d = means2d[:, :, None, :] - pixels[:, None, :, :]  # [B, L, P, 2]
    dx, dy = d[..., 0], d[..., 1]
    a, b, c = (conics[..., i, None] for i in range(3))
    sigma = 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy  # [B, L, P]
    alpha = torch.clamp_max(opacities[..., None] * torch.exp(-sigma), ALPHA_MAX)
    used = (sigma >= 0) & (alpha >= ALPHA_THRESHOLD)
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    # T after each Gaussian is non-increasing, so "stop before the Gaussian that brings
    # T to 1e-4" keeps exactly the Gaussians whose T-after is still above 1e-4.
    with torch.no_grad():
        used &= torch.cumprod(1 - alpha, dim=1) > T_THRESHOLD
    alpha = torch.where(used, alpha, torch.zeros_like(alpha))
    T_after = torch.cumprod(1 - alpha, dim=1)  # [B, L, P]
    T_before = torch.cat([torch.ones_like(T_after[:, :1]), T_after[:, :-1]], dim=1)
    weights = alpha * T_before
    return weights.transpose(1, 2) @ colors, T_after[:, -1]


def rasterize_image(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor,
                    depths: Tensor, radii: Tensor, width: int, height: int,
                    tile_size: int = 16, chunk_elements: int = 2**22) -> tuple[Tensor, Tensor]:
    """Rasterise one image of projected Gaussians [N, ...] -> (rgb [H, W, 3], alpha [H, W]).

    Tiles are composited in chunks of up to ``chunk_elements`` (tile, Gaussian, pixel)
    triples, so that PyTorch works on large tensors while memory stays bounded.
    """
    offsets, gids = tile_intersections(means2d, radii, depths, width, height, tile_size)
    tiles_x, tiles_y = math.ceil(width / tile_size), math.ceil(height / tile_size)
    n_tiles, P = tiles_x * tiles_y, tile_size * tile_size
    dev, dt = means2d.device, means2d.dtype
    # Pixel centres of every tile, [n_tiles, P, 2].
    iy, ix = torch.meshgrid(torch.arange(tile_size, device=dev, dtype=dt),
                            torch.arange(tile_size, device=dev, dtype=dt), indexing="ij")
    local = torch.stack([ix, iy], dim=-1).reshape(1, P, 2) + 0.5
    t = torch.arange(n_tiles, device=dev)
    corners = torch.stack([(t % tiles_x) * tile_size, (t // tiles_x) * tile_size], -1).to(dt)
    pixels = corners[:, None, :] + local
    grad = torch.is_grad_enabled() and any(
        x.requires_grad for x in (means2d, conics, colors, opacities))

    counts = (offsets[1:] - offsets[:-1]).tolist()
    rgb = [means2d.new_zeros(P, 3)] * n_tiles  # empty tiles stay black, T = 1
    T = [means2d.new_ones(P)] * n_tiles
    busy = [i for i in range(n_tiles) if counts[i] > 0]
    start = 0
    while start < len(busy):
        # Grow the chunk while its padded size stays within budget.
        end, L = start + 1, counts[busy[start]]
        while end < len(busy):
            longest = max(L, counts[busy[end]])
            if (end - start + 1) * longest * P > chunk_elements:
                break
            L, end = longest, end + 1
        chunk = busy[start:end]
        # [B, L] Gaussian ids; short lists are padded with their own first (visible,
        # finite) Gaussian at opacity 0.
        idx = torch.zeros(len(chunk), L, dtype=torch.long, device=dev)
        pad = torch.zeros(len(chunk), L, dtype=torch.bool, device=dev)
        for row, tile in enumerate(chunk):
            idx[row, :counts[tile]] = gids[offsets[tile]:offsets[tile + 1]]
            idx[row, counts[tile]:] = gids[offsets[tile]]
            pad[row, counts[tile]:] = True
        op = torch.where(pad, torch.zeros_like(opacities[idx]), opacities[idx])
        args = (pixels[chunk], means2d[idx], conics[idx], colors[idx], op)
        out_rgb, out_T = (checkpoint(composite, *args, use_reentrant=False) if grad
                          else composite(*args))
        for row, tile in enumerate(chunk):
            rgb[tile], T[tile] = out_rgb[row], out_T[row]
        start = end

    def assemble(tiles: list[Tensor], channels: int) -> Tensor:
        x = torch.stack(tiles).reshape(tiles_y, tiles_x, tile_size, tile_size, channels)
        x = x.permute(0, 2, 1, 3, 4).reshape(tiles_y * tile_size, tiles_x * tile_size, channels)
        return x[:height, :width]

    return assemble(rgb, 3), 1 - assemble([x[:, None] for x in T], 1)[..., 0]

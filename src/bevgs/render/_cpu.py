"""The ``cpu`` backend: tile rasterisation in numba, with a hand-written backward.

Why numba and not a compiled C++ extension: numba is an ordinary wheel on every
platform (it is already a bevgs dependency), needs no compiler on the user's
machine and no build step in ``pip install`` (the very problem this backend
exists to avoid), and with ``parallel=True`` it runs the tiles on all cores.
Compiled kernels are cached on disk (``cache=True``), so only the first call on
a machine pays the compile time (20-60 s for all kernels, float32 and float64).

What runs where: with the cameras fixed (the usual case) the projection (EWA
covariance, Jacobian, conics; ``_project_forward`` / ``_project_backward``) and the
rasterisation (``forward_kernel`` / ``_backward``) both run in numba with hand-written
backwards, and only the SH colours go through PyTorch autograd (a few element-wise ops,
``_project.eval_sh``). If a gradient into ``viewmat`` or ``K`` is asked for, the
projection falls back to the PyTorch one (``_project``). Both numba halves are tested
against the PyTorch code, which is tested against gsplat's own reference.

The kernels live in two files: ``_cpu_project`` (projection) and ``_cpu_raster``
(binning and compositing); this module puts them together per image.

The layout of the work (binning, forward, backward) is described in ``_cpu_raster``.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ._cpu_project import ProjectCPU, project_no_grad
from ._cpu_raster import RasterizeCPU, bin_tiles, forward_kernel, rasterize_image, threads_for

__all__ = ["rasterize_image", "rasterize_images"]


def rasterize_images(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                     sh: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                     sh_degree: int, eps2d: float, near_plane: float, far_plane: float,
                     tile: int) -> tuple[Tensor, Tensor]:
    """I images [I, N, ...] with the cameras fixed (no gradient into viewmats or Ks).

    Without any gradient everything (projection, SH, rasterisation) runs in numba. With
    one, projection and rasterisation still run in numba with hand-written backwards,
    and only the SH colours go through autograd (a few cheap element-wise ops).
    """
    from ._project import eval_sh

    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means, quats, scales, opacities, sh))
    rgbs, alphas = [], []
    for i in range(means.shape[0]):
        if not grad:
            with threads_for(means.shape[1], width * height):
                means2d, conics, colors, opac, depths, radii = project_no_grad(
                    means[i], quats[i], scales[i], opacities[i], sh[i], viewmats[i], Ks[i],
                    width, height, sh_degree, eps2d, near_plane, far_plane)
                boxes, offsets, ids = bin_tiles(means2d, radii, depths, width, height, tile)
                centres = (np.arange(max(width, height)) + 0.5).astype(conics.dtype)
                rgb, T_final, _ = forward_kernel(means2d, conics, colors, opac, boxes, offsets, ids,
                                           width, height, tile, math.ceil(width / tile), centres)
            rgb, alpha = torch.from_numpy(rgb), torch.from_numpy(1 - T_final)
        else:
            means2d, conics, depths, radii = ProjectCPU.apply(
                means[i], quats[i], scales[i], opacities[i].detach(), viewmats[i], Ks[i], width,
                height, eps2d, near_plane, far_plane)
            campos = torch.linalg.inv(viewmats[i].detach())[:3, 3]
            colors = (eval_sh(sh_degree, means[i] - campos, sh[i]) + 0.5).clamp_min(0.0)
            rgb, alpha = RasterizeCPU.apply(means2d, conics, colors, opacities[i], depths, radii,
                                             width, height, tile)
        rgbs.append(rgb)
        alphas.append(alpha)
    return torch.stack(rgbs).to(means.device), torch.stack(alphas).to(means.device)

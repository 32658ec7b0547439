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

Without any gradient (inference, evaluation) an image is rendered by ``_cpu_forward``
instead: projection, SH colour and pixel boxes fused in one pass, one depth sort, the
same binning, and a compositing pass that keeps nothing for a backward. Its images equal
those of the differentiable path (alpha bit for bit, colours to float rounding).

The kernels live in three files: ``_cpu_project`` (projection), ``_cpu_raster``
(binning and compositing, with the backward) and ``_cpu_forward`` (the forward-only
path); this module puts them together per image.

The layout of the work (binning, forward, backward) is described in ``_cpu_raster``.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._cpu_forward import MAX_TILE, render_no_grad
from ._cpu_project import ProjectCPU
from ._cpu_raster import RasterizeCPU, as_numpy, rasterize_image, threads_for
from ._project import eval_sh

__all__ = ["rasterize_image", "rasterize_images"]


def rasterize_images(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                     sh: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                     sh_degree: int, eps2d: float, near_plane: float, far_plane: float,
                     tile: int) -> tuple[Tensor, Tensor]:
    """I images [I, N, ...] with the cameras fixed (no gradient into viewmats or Ks).

    Without any gradient everything (projection, SH, rasterisation) runs in numba, in
    ``_cpu_forward``'s passes that keep nothing for a backward. With one, projection and
    rasterisation still run in numba with hand-written backwards, and only the SH colours
    go through autograd (a few cheap element-wise ops).
    """
    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means, quats, scales, opacities, sh))
    if not grad and tile <= MAX_TILE and near_plane >= 0:  # else the general path below
        return _render_no_grad(means, quats, scales, opacities, sh, viewmats, Ks, width, height,
                               sh_degree, eps2d, near_plane, far_plane, tile)
    rgbs, alphas = [], []
    for i in range(means.shape[0]):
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


def _render_no_grad(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                    sh: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                    sh_degree: int, eps2d: float, near_plane: float, far_plane: float,
                    tile: int) -> tuple[Tensor, Tensor]:
    """``render_no_grad`` per image, into output tensors allocated once."""
    n_images, dtype = means.shape[0], means.dtype
    rgb = torch.empty((n_images, height, width, 3), dtype=dtype)
    alpha = torch.empty((n_images, height, width), dtype=dtype)
    np_dtype = torch.empty(0, dtype=dtype).numpy().dtype
    with threads_for(means.shape[1], width * height):
        for i in range(n_images):
            arrays = [as_numpy(t[i]).astype(np_dtype, copy=False)
                      for t in (means, quats, scales, opacities, sh, viewmats, Ks)]
            render_no_grad(*arrays, width, height, sh_degree, eps2d, near_plane, far_plane, tile,
                           rgb[i].numpy(), alpha[i].numpy())
    return rgb.to(means.device), alpha.to(means.device)

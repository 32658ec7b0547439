"""``rasterize``: one function in front of every backend."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from . import _gsplat
from ._project import antialias_compensation, project_gaussians, sh_degree_of

BACKENDS = ("auto", "torch", "cpu", "gsplat")


def opencv_to_pixel_centre_K(K) -> np.ndarray | Tensor:
    """K with pixel centres at (j + 0.5, i + 0.5) from an OpenCV K (centres at integers).

    bevgs' cameras (``bevgs.frames``) use OpenCV's convention; the renderer (like
    gsplat) uses the other one. The two differ by half a pixel in cx and cy.
    """
    if isinstance(K, Tensor):
        out = K.clone()
    else:
        out = np.array(K, dtype=np.float64, copy=True)
    out[..., 0, 2] += 0.5
    out[..., 1, 2] += 0.5
    return out


def available_backends() -> list[str]:
    """Backends that can run here (``torch`` and ``cpu`` always; ``gsplat`` with CUDA)."""
    out = ["torch", "cpu"]
    if _gsplat.available():
        out.append("gsplat")
    return out


def resolve_backend(backend: str, device: torch.device) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; expected one of {BACKENDS}")
    if backend == "auto":
        return "gsplat" if device.type == "cuda" and _gsplat.available() else "cpu"
    if backend == "gsplat" and not _gsplat.available():
        raise RuntimeError("backend 'gsplat' needs CUDA and the gsplat package "
                           "(pip install gsplat); use backend='cpu' on this machine")
    if backend == "gsplat" and device.type != "cuda":
        raise ValueError("backend 'gsplat' needs the Gaussians and cameras on a CUDA device")
    return backend


def rasterize(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
              viewmat: Tensor, K: Tensor, width: int, height: int, sh_degree: int | None = None,
              backend: str = "auto", background: Tensor | None = None, *, eps2d: float = 0.3,
              near_plane: float = 0.01, far_plane: float = 1e10,
              tile_size: int = 16, antialiased: bool = False) -> tuple[Tensor, Tensor]:
    """Render 3D Gaussians, differentiably, with gsplat's conventions.

    Args:
        means: [..., N, 3] centres (m), world frame.
        quats: [..., N, 4] rotations, wxyz (normalised internally).
        scales: [..., N, 3] standard deviations along the rotated axes (m).
        opacities: [..., N] in [0, 1] (post-activation).
        sh: [..., N, K, 3] SH coefficients; colour = max(SH(dir) + 0.5, 0), with dir from
            the camera centre to the Gaussian.
        viewmat: [..., 4, 4] world-to-camera (camera x right, y down, z forward); tensor
            or array.
        K: [..., 3, 3] intrinsics with pixel centres at (j + 0.5, i + 0.5); for an OpenCV K
            use ``opencv_to_pixel_centre_K``.
        width, height: image size (px).
        sh_degree: SH degree to use; None = the full degree of ``sh`` (K = (degree + 1)^2).
        backend: "auto" (gsplat on CUDA, else cpu), "torch" (plain reference), "cpu"
            (numba), "gsplat".
        background: [..., 3] colour behind the Gaussians; None = black.
        antialiased: scale each Gaussian's opacity, per camera, by
            sqrt(det Sigma' / det(Sigma' + eps2d I)) (``_project.antialias_compensation``;
            gsplat's ``rasterize_mode="antialiased"``), the same on every backend. Off: the
            classic 3DGS rendering (the paper's).

    The leading ``...`` dims of the Gaussians, ``viewmat``, ``K`` and ``background``
    broadcast together: Gaussians [N, ...] with viewmat [C, 4, 4] render one scene from C
    cameras; Gaussians [B, N, ...] with viewmat [B, 4, 4] render each scene with its camera.

    Returns:
        (rgb [..., H, W, 3], alpha [..., H, W]).
    """
    n = means.shape[-2]
    for name, x, tail in (("means", means, (n, 3)), ("quats", quats, (n, 4)),
                          ("scales", scales, (n, 3)), ("opacities", opacities, (n,))):
        if tuple(x.shape[-len(tail):]) != tail:
            raise ValueError(f"{name} must be [..., {', '.join(map(str, tail))}] "
                             f"(N = {n} from means), got {tuple(x.shape)}")
    if sh.dim() < 3 or sh.shape[-1] != 3 or sh.shape[-3] != n:
        raise ValueError(f"sh must be [..., N, K, 3] with N = {n}, got {tuple(sh.shape)}")
    if sh_degree is None:
        sh_degree = sh_degree_of(sh.shape[-2])
    dtype = means.dtype
    viewmat = torch.as_tensor(viewmat, device=means.device, dtype=dtype)
    K = torch.as_tensor(K, device=means.device, dtype=dtype)
    lead = [means.shape[:-2], quats.shape[:-2], scales.shape[:-2], opacities.shape[:-1],
            sh.shape[:-3], viewmat.shape[:-2], K.shape[:-2]]
    if background is not None:
        lead.append(background.shape[:-1])
    batch = torch.broadcast_shapes(*lead)
    I = math.prod(batch)

    def flat(x: Tensor, tail: tuple[int, ...]) -> Tensor:
        return x.expand(batch + tail).reshape((I,) + tail)

    args = (flat(means, (n, 3)), flat(quats, (n, 4)), flat(scales, (n, 3)),
            flat(opacities, (n,)), flat(sh, (n, sh.shape[-2], 3)), flat(viewmat, (4, 4)),
            flat(K, (3, 3)))
    if antialiased and n and I:
        comp = antialias_compensation(args[0], args[1], args[2], args[5], args[6], width, height, eps2d, near_plane)
        args = args[:3] + (args[3] * comp.to(args[3].dtype),) + args[4:]
    name = resolve_backend(backend, means.device)
    if n == 0 or I == 0:
        rgb = means.new_zeros((I, height, width, 3))
        alpha = means.new_zeros((I, height, width))
    elif name == "gsplat":
        rgb, alpha = _gsplat.rasterize_batch(*args, width, height, sh_degree, eps2d, near_plane,
                                             far_plane, tile_size)
    elif name == "cpu" and not (torch.is_grad_enabled()
                                and (args[5].requires_grad or args[6].requires_grad)):
        # Cameras fixed (the usual case): projection and rasterisation both in numba.
        from ._cpu import rasterize_images

        rgb, alpha = rasterize_images(*args, width, height, sh_degree, eps2d, near_plane,
                                      far_plane, tile_size)
    else:
        # The torch reference, or the cpu backend differentiating the cameras too: the
        # PyTorch projection (autograd) and the backend's rasteriser.
        if name == "torch":
            from ._torch_ref import rasterize_image
        else:
            from ._cpu import rasterize_image
        p = project_gaussians(*args, width, height, sh_degree, eps2d, near_plane, far_plane)
        images = [rasterize_image(p.means2d[i], p.conics[i], p.colors[i], p.opacities[i],
                                  p.depths[i], p.radii[i], width, height, tile_size)
                  for i in range(I)]
        rgb = torch.stack([im[0] for im in images])
        alpha = torch.stack([im[1] for im in images])
    if not rgb.requires_grad and torch.is_grad_enabled():
        # Nothing was visible: keep the outputs in the graph (zero gradients) so that a
        # training step on an empty view still runs.
        zero = sum((0 * a.sum() for a in args if a.requires_grad), rgb.new_zeros(()))
        rgb, alpha = rgb + zero, alpha + zero
    if background is not None:
        bg = flat(background.to(rgb), (3,))
        rgb = rgb + (1 - alpha)[..., None] * bg[:, None, None, :]
    return rgb.reshape(batch + (height, width, 3)), alpha.reshape(batch + (height, width))

"""Masked SSIM: a metric of the novel views (``metrics.image``) and a term of the texture
branch's colour loss (``bevgs.losses`` imports it from here).

Each pixel's local means, variances and covariance are Gaussian-weighted averages over the
masked pixels of its 11 x 11 window only (normalised convolution), so an unmasked pixel
never enters any statistic: changing an image outside the mask leaves the value exactly
unchanged. With an all-ones mask it is the usual SSIM (Gaussian window, sigma 1.5,
C1 = 0.01^2, C2 = 0.03^2 for images in [0, 1]), except at the image border, where the
window is renormalised instead of zero-padded.

``masked_ssim`` (the fast path: over the box that holds the mask) has its plain reference
``masked_ssim_full_frame`` beside it; tests/test_losses.py holds them together.
Images are [B, C, H, W]; masks [B, H, W] or [B, 1, H, W] (bool or float in [0, 1]).
This module imports torch alone.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
#: Windows whose masked weight is below this (of a full window's 1.0) give no SSIM value.
MIN_WINDOW_WEIGHT = 1e-3


def _gaussian_1d(size: int, sigma: float, device, dtype) -> Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _blur(x: Tensor, g: Tensor) -> Tensor:
    """Separable Gaussian filter of [B, C, H, W] with zero padding ('same' size)."""
    C = x.shape[1]
    k = g.numel()
    x = F.conv2d(x, g.view(1, 1, 1, k).expand(C, 1, 1, k), padding=(0, k // 2), groups=C)
    return F.conv2d(x, g.view(1, 1, k, 1).expand(C, 1, k, 1), padding=(k // 2, 0), groups=C)


def masked_ssim_map(x: Tensor, y: Tensor, mask: Tensor | None = None, window: int = SSIM_WINDOW,
                    sigma: float = SSIM_SIGMA) -> tuple[Tensor, Tensor]:
    """Per-pixel SSIM of x, y [B, C, H, W] over the masked pixels of each window.

    Returns (ssim [B, C, H, W], defined [B, 1, H, W] bool): ``defined`` is the mask
    where the window holds enough masked weight to have statistics.
    """
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(f"x and y must both be [B, C, H, W], got {tuple(x.shape)} and {tuple(y.shape)}")
    B, _, H, W = x.shape
    m = torch.ones(B, 1, H, W, device=x.device, dtype=x.dtype) if mask is None else \
        mask.to(x.dtype).reshape(B, 1, H, W)
    g = _gaussian_1d(window, sigma, x.device, x.dtype)
    w = _blur(m, g)
    wn = w.clamp_min(MIN_WINDOW_WEIGHT)
    mx, my = _blur(m * x, g) / wn, _blur(m * y, g) / wn
    sxx = _blur(m * x * x, g) / wn - mx * mx
    syy = _blur(m * y * y, g) / wn - my * my
    sxy = _blur(m * x * y, g) / wn - mx * my
    ssim = ((2 * mx * my + SSIM_C1) * (2 * sxy + SSIM_C2)) / \
        ((mx * mx + my * my + SSIM_C1) * (sxx + syy + SSIM_C2))
    return ssim, (m > 0) & (w >= MIN_WINDOW_WEIGHT)


def mask_box(mask: Tensor) -> tuple[slice, slice] | None:
    """(rows, columns) of the smallest box that holds every masked pixel of ``mask`` [B, H, W]
    (or [B, 1, H, W]) over the whole batch; None when nothing is masked."""
    m = mask.reshape(mask.shape[0], *mask.shape[-2:]).bool().any(dim=0)
    rows, cols = m.any(dim=1).nonzero(), m.any(dim=0).nonzero()
    if rows.numel() == 0:
        return None
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def masked_ssim(x: Tensor, y: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean SSIM per image [B] over the masked pixels (NaN for an image with none).

    With a mask it is computed over the box that holds the batch's masked pixels
    (``mask_box``): every sum of ``masked_ssim_map`` weighs a pixel by its mask, so the pixels
    outside add nothing, and the box gives the values of ``masked_ssim_full_frame`` (the plain
    reference) with less work (on the evaluation's views the box is 51-78 % of the frame;
    ``studies/ssim.py``)."""
    box = None if mask is None else mask_box(mask)
    if box is not None:
        rows, cols = box
        mask = mask.reshape(mask.shape[0], 1, *mask.shape[-2:])[..., rows, cols]
        x, y = x[..., rows, cols], y[..., rows, cols]
    return masked_ssim_full_frame(x, y, mask)


def masked_ssim_full_frame(x: Tensor, y: Tensor, mask: Tensor | None = None) -> Tensor:
    """``masked_ssim`` computed over the whole frame (the reference of the box)."""
    s, d = masked_ssim_map(x, y, mask)
    d = d.to(s.dtype)
    n = d.sum(dim=(1, 2, 3)) * s.shape[1]
    total = (s * d).sum(dim=(1, 2, 3))
    return torch.where(n > 0, total / n.clamp_min(1), torch.full_like(total, float("nan")))

"""The training losses (docs/formulas.md): the geometry branch's smooth-L1 elevation loss,
and the texture branch's masked SSIM and colour loss (paper eq. 8).

    L_ele = smooth-L1 (beta 1 cm) of H - H_gt over the valid cells (docs/frames.md),
    L_rgb = sum over views of  lambda * L1 + (1 - lambda) * (1 - SSIM),   lambda = 0.5,

both colour terms over the SPLATTED pixels only: where the rendered alpha reaches
``SPLAT_ALPHA``. Pixels no Gaussian covers (sky, kerb, car bonnet) say nothing
about the road's texture and must not pull its colours.

SSIM here is *masked*: each pixel's local means, variances and covariance are
Gaussian-weighted averages over the masked pixels of its 11 x 11 window only
(normalised convolution), so an unsplatted pixel never enters any statistic -
changing the target outside the mask leaves the loss exactly unchanged. With an
all-ones mask it is the usual SSIM (Gaussian window, sigma 1.5, C1 = 0.01^2,
C2 = 0.03^2 for images in [0, 1]), except at the image border, where the window
is renormalised instead of zero-padded.

Images are [B, 3, H, W] in [0, 1]; masks [B, H, W] (bool or float in [0, 1]).
The renderer returns channel-last images: ``to_chw`` converts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

#: smooth-L1 transition point of the elevation loss (cm).
SMOOTH_L1_BETA_CM = 1.0
#: smooth-L1 transition point of the shape term (cm): the road's shape departs from its
#: plane by millimetres over most cells, so the term is an L1 down to a millimetre.
SHAPE_BETA_CM = 0.1
#: The shape term's relief weighting (``shape_loss``'s ``relief_weight``) counts a cell's
#: |GT relief| up to this depth (cm): a pothole weighs by its depth, a LiDAR outlier no more.
RELIEF_WEIGHT_CAP_CM = 5.0
#: A pixel is "splatted" when the rendered alpha reaches this.
SPLAT_ALPHA = 0.5
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_C1 = 0.01 ** 2
SSIM_C2 = 0.03 ** 2
#: Windows whose masked weight is below this (of a full window's 1.0) give no SSIM value.
MIN_WINDOW_WEIGHT = 1e-3


def elevation_loss(pred: Tensor, gt: Tensor, valid: Tensor) -> Tensor:
    """Smooth-L1 (beta 1 cm) between pred and gt [B, 164, 64] cm, over the valid cells."""
    valid = valid.bool()
    if not valid.any():
        return pred.sum() * 0.0  # keeps the graph; nothing to learn from this batch
    return F.smooth_l1_loss(pred.float()[valid], gt.float()[valid], beta=SMOOTH_L1_BETA_CM)


def remove_error_plane(err: Tensor, valid: Tensor) -> Tensor:
    """Error maps [B, 164, 64] cm less their own least-squares plane a + b row + c col over
    each frame's valid cells (the plane ``metrics.geometry.plane_diagnostics`` removes).
    Differentiable: the plane is a linear function of the error. Cells outside ``valid``
    are returned as they came; a frame with fewer than 3 valid cells is left as it is."""
    B, H, W = err.shape
    rows, cols = torch.meshgrid(torch.linspace(-1, 1, H, device=err.device),
                                torch.linspace(-1, 1, W, device=err.device), indexing="ij")
    A = torch.stack([torch.ones_like(rows), rows, cols], -1).reshape(H * W, 3).double()  # centred: well conditioned
    w = valid.reshape(B, H * W).double()
    e = err.reshape(B, H * W).double()
    AtA = torch.einsum("bn,ni,nj->bij", w, A, A)
    enough = w.sum(1) >= 3
    AtA = torch.where(enough[:, None, None], AtA, torch.eye(3, dtype=AtA.dtype, device=AtA.device).expand(B, 3, 3))
    coef = torch.linalg.solve(AtA, torch.einsum("bn,ni,bn->bi", w, A, e)) * enough[:, None]
    return (e - coef @ A.T).reshape(B, H, W).to(err.dtype)


def shape_loss(pred: Tensor, gt: Tensor, valid: Tensor, beta: float = SHAPE_BETA_CM,
               relief_weight: float = 0.0) -> Tensor:
    """The road's shape alone: smooth-L1 (beta ``SHAPE_BETA_CM``) of the error left after
    removing each frame's error plane (``remove_error_plane``), over the valid cells.

    The car plane's per-frame offset and tilts (the suspension, the grade's change) are
    centimetres; the potholes, humps and ruts are millimetres over most of the grid. In
    ``elevation_loss`` the plane's error sets the sign of most cells' gradients; here it
    is gone, so the offsets H_off learn the shape whatever the plane's error. Its mean is
    the plane-free AAE of the metrics (within smooth-L1's millimetre).

    ``relief_weight`` w > 0 weighs each cell by 1 + w min(|GT relief| / 1 cm,
    ``RELIEF_WEIGHT_CAP_CM``), the GT's relief being the GT less its own plane: the few
    cells of a pothole or hump (6 % of the cells deviate from their frame's plane by more
    than 1 cm, and hold a third of the plane-free error) count by their depth, where the
    unweighted term is led by the flat majority. The weights are the GT's alone, so the
    gradient still has no plane component. 0 (the default) is the unweighted term."""
    valid = valid.bool()
    if not valid.any():
        return pred.sum() * 0.0
    resid = remove_error_plane(pred.float() - gt.float(), valid)
    per_cell = F.smooth_l1_loss(resid[valid], torch.zeros_like(resid[valid]), beta=beta, reduction="none")
    if relief_weight > 0:
        with torch.no_grad():
            depth = remove_error_plane(gt.float(), valid)[valid].abs().clamp(max=RELIEF_WEIGHT_CAP_CM)
        per_cell = per_cell * (1.0 + relief_weight * depth)
    return per_cell.mean()


def offset_bin_loss(logits: Tensor, target_offset: Tensor, valid: Tensor, centres: Tensor) -> Tensor:
    """Cross-entropy of the offset-bin distribution against the GT offset, the calibration
    term of the geometry loss: logits [B, N_b, 164, 64], target_offset [B, 164, 64] cm
    (GT minus the prior and the reference plane), bin centres [N_b] cm (equal widths).

    The target is split between its two nearest bins in proportion to its distance
    from their centres (so the distribution's mean can hit it exactly), which makes a
    spread that matches how far the prediction can be trusted. Cells whose target lies
    outside the bins' range are left out."""
    n = centres.numel()
    width = float(centres[1] - centres[0])
    pos = (target_offset.float() - float(centres[0])) / width  # bin-centre units
    use = valid.bool() & (pos >= -0.5) & (pos <= n - 0.5)
    if not use.any():
        return logits.sum() * 0.0
    pos = pos.clamp(0, n - 1)
    lo = pos.floor().clamp(max=n - 2)
    frac = (pos - lo).unsqueeze(1)
    logp = logits.float().log_softmax(dim=1)
    idx = lo.long().unsqueeze(1)
    ce = -((1 - frac) * logp.gather(1, idx) + frac * logp.gather(1, idx + 1)).squeeze(1)
    return ce[use].mean()


def to_chw(image: Tensor) -> Tensor:
    """[..., H, W, 3] (renderer layout) -> [..., 3, H, W]."""
    return image.movedim(-1, -3)


def splat_mask(alpha: Tensor, threshold: float = SPLAT_ALPHA) -> Tensor:
    """Rendered alpha [..., H, W] -> bool mask of splatted pixels (no gradient)."""
    return alpha.detach() >= threshold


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


def masked_l1(x: Tensor, y: Tensor, mask: Tensor | None = None) -> Tensor:
    """Mean |x - y| per image [B] over the masked pixels (NaN for an image with none)."""
    B, C, H, W = x.shape
    m = torch.ones(B, 1, H, W, device=x.device, dtype=x.dtype) if mask is None else \
        mask.to(x.dtype).reshape(B, 1, H, W)
    n = m.sum(dim=(1, 2, 3)) * C
    total = ((x - y).abs() * m).sum(dim=(1, 2, 3))
    return torch.where(n > 0, total / n.clamp_min(1), torch.full_like(total, float("nan")))


def colour_loss(pred: Tensor, target: Tensor, mask: Tensor, l1_weight: float = 0.5) -> tuple[Tensor, dict]:
    """lambda * L1 + (1 - lambda) * (1 - SSIM) over the masked pixels of ONE view.

    pred, target [B, 3, H, W]; mask [B, H, W]. Averaged over the images of the batch
    that have at least one masked pixel; a batch with none gives a zero loss that
    keeps the graph (so a step on an empty view still runs).
    Returns (scalar loss, {"l1": float, "ssim": float}).
    """
    l1 = masked_l1(pred, target, mask)
    ssim = masked_ssim(pred, target, mask)
    per = l1_weight * l1 + (1.0 - l1_weight) * (1.0 - ssim)
    ok = torch.isfinite(per)
    if not ok.any():
        return pred.sum() * 0.0, {"l1": float("nan"), "ssim": float("nan")}
    return per[ok].mean(), {"l1": float(l1[ok].detach().mean()), "ssim": float(ssim[ok].detach().mean())}

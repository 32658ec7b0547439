"""The training losses (docs/formulas.md): the geometry branch's smooth-L1 elevation loss,
and the texture branch's masked SSIM and colour loss (paper eq. 8).

    L_ele = smooth-L1 (beta 1 cm) of H - H_gt over the valid cells (docs/frames.md),
    L_rgb = sum over views of  lambda * L1 + (1 - lambda) * (1 - SSIM),   lambda = 0.5,

both colour terms over the SPLATTED pixels only: where the rendered alpha reaches
``SPLAT_ALPHA``. Pixels no Gaussian covers (sky, kerb, car bonnet) say nothing
about the road's texture and must not pull its colours.

SSIM here is the metric's masked SSIM (``bevgs.metrics.ssim``): an unsplatted pixel
never enters any statistic, so changing the target outside the mask leaves the loss
exactly unchanged.

Images are [B, 3, H, W] in [0, 1]; masks [B, H, W] (bool or float in [0, 1]).
The renderer returns channel-last images: ``to_chw`` converts.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .metrics.ssim import masked_ssim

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

"""Per-view exposure and white-balance correction, fitted in closed form.

The other stereo camera and the next frame are not exposed like the input image:
RSRD's two cameras auto-expose on their own, and the synthetic ``broad`` look gives
the right camera a gain of up to +-3 % and a colour cast of up to +-2 %, the next
frame an exposure ~3 % off. No model can predict that from the left image, so a
novel view is also scored after the best per-channel affine colour map of the
render onto the target over the splatted pixels (the render's own pixels only):

    gain_c, offset_c = argmin sum_{p in mask} (gain_c render_c(p) + offset_c - target_c(p))^2

per image and channel c, the ordinary least-squares line (float64; a channel with no
contrast in the mask keeps gain 1 and gets the mean difference as offset). Six
numbers per view: it corrects exposure and white balance, not texture. The paper's
metric is the uncorrected one; evaluations report both (``psnr`` and
``psnr_exposure_corrected``). Texture training fits it to the right view's render
before the colour loss (``TrainConfig.exposure_fit``), so the texture branch is not
taught the other camera's exposure.
"""

from __future__ import annotations

import torch
from torch import Tensor

#: Gains outside this range are clamped: a view this far off is not an exposure change.
GAIN_RANGE = (0.5, 2.0)
#: A channel whose variance over the mask is below this keeps gain 1.
MIN_VARIANCE = 1e-8


def fit_exposure(pred: Tensor, target: Tensor, mask: Tensor, offset: bool = True) -> tuple[Tensor, Tensor]:
    """Closed-form per-channel gain (and offset) mapping ``pred`` onto ``target``.

    pred, target [B, 3, H, W]; mask [B, H, W] bool (the pixels the fit sees).
    Returns (gain [B, 3], offset [B, 3]), no gradients. ``offset=False`` fits a
    gain only (offset 0). An empty mask gives gain 1, offset 0.
    """
    with torch.no_grad():
        p = pred.detach().double()
        t = target.detach().double()
        w = mask.detach().double()[:, None]  # [B, 1, H, W]
        n = w.sum(dim=(2, 3)).clamp_min(1.0)  # [B, 1]
        if offset:
            mp = (w * p).sum(dim=(2, 3)) / n
            mt = (w * t).sum(dim=(2, 3)) / n
            dp = p - mp[..., None, None]
            dt = t - mt[..., None, None]
            var = (w * dp * dp).sum(dim=(2, 3)) / n
            cov = (w * dp * dt).sum(dim=(2, 3)) / n
            flat = var < MIN_VARIANCE
            gain = torch.where(flat, torch.ones_like(var), cov / var.clamp_min(MIN_VARIANCE))
            gain = gain.clamp(*GAIN_RANGE)
            off = mt - gain * mp
        else:
            pp = (w * p * p).sum(dim=(2, 3))
            pt = (w * p * t).sum(dim=(2, 3))
            gain = torch.where(pp < MIN_VARIANCE, torch.ones_like(pp), pt / pp.clamp_min(MIN_VARIANCE))
            gain = gain.clamp(*GAIN_RANGE)
            off = torch.zeros_like(gain)
        empty = mask.reshape(mask.shape[0], -1).sum(dim=1) == 0
        gain = torch.where(empty[:, None], torch.ones_like(gain), gain)
        off = torch.where(empty[:, None], torch.zeros_like(off), off)
    return gain.to(pred.dtype), off.to(pred.dtype)


def apply_exposure(pred: Tensor, gain: Tensor, offset: Tensor) -> Tensor:
    """pred [B, 3, H, W] -> gain pred + offset per channel (differentiable in ``pred``)."""
    return pred * gain[..., None, None] + offset[..., None, None]


def exposure_corrected(pred: Tensor, target: Tensor, mask: Tensor, offset: bool = True) -> Tensor:
    """``pred`` after the closed-form exposure fit onto ``target`` over ``mask`` ([B, 3, H, W])."""
    gain, off = fit_exposure(pred, target, mask, offset)
    return apply_exposure(pred, gain, off)

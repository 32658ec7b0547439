"""What the no-learning sweep matches: the images less their slow brightness changes.

Vignetting, the sky's shading and the exposure's falloff are fixed in the image, not on the
road: matched as they are, they pull every window towards the hypothesis that keeps them in
place (zero parallax), most where the road itself has little texture. Subtracting a
Gaussian blur of ``sigma_px`` keeps the road's texture (aggregate, cracks, marking edges,
shadows' edges) and drops those. A network matches its own learned features instead.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

#: Gaussian sigma (px, at the image's own size) of the blur the high-pass subtracts.
DEFAULT_HIGHPASS_SIGMA_PX = 6.0


def gaussian_blur(image: torch.Tensor, sigma_px: float) -> torch.Tensor:
    """[B, C, H, W] -> the same, blurred by a separable Gaussian (truncated at 3 sigma, borders
    replicated)."""
    r = max(1, int(3 * sigma_px + 0.5))
    x = torch.arange(-r, r + 1, dtype=image.dtype, device=image.device)
    k = torch.exp(-x ** 2 / (2 * sigma_px ** 2))
    k = k / k.sum()
    C = image.shape[1]
    out = F.conv2d(F.pad(image, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    return F.conv2d(F.pad(out, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)


def highpass(image: torch.Tensor, sigma_px: float = DEFAULT_HIGHPASS_SIGMA_PX) -> torch.Tensor:
    """[B, C, H, W] image less its Gaussian blur of ``sigma_px``; ``sigma_px`` <= 0 leaves it."""
    if sigma_px <= 0:
        return image
    return image - gaussian_blur(image, sigma_px)

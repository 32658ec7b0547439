"""Photometric augmentation of training samples (``--augment``).

Applied by the training sample views (``bevgs.data.samples``) after their cache, so
every epoch sees fresh jitter; never in evaluation.
"""

from __future__ import annotations

import torch

#: The sample keys that hold images; every one gets the same jitter.
IMAGE_KEYS = ("image", "right_image", "next_image")

def photometric_augment(sample: dict, generator: torch.Generator | None = None) -> dict:
    """Jitter exposure, contrast, saturation, white balance and gamma, then add blur and
    noise, identically on every image of the sample (so stereo/next-frame colour
    targets stay consistent with the input). Geometry is untouched. In place."""

    def u(lo, hi, n=()):
        return lo + (hi - lo) * torch.rand(n, generator=generator)

    gain, contrast, sat, gamma = u(0.7, 1.3), u(0.75, 1.25), u(0.6, 1.4), u(0.8, 1.25)
    wb = u(0.9, 1.1, (3,)).view(3, 1, 1)
    noise_std = float(u(0.0, 0.02))
    blur = float(u(0.0, 1.0)) if float(u(0, 1)) < 0.3 else 0.0
    for key in IMAGE_KEYS:
        if key not in sample:
            continue
        img = sample[key]
        mean = img.mean()
        img = (img - mean) * contrast + mean
        grey = img.mean(dim=0, keepdim=True)
        img = (grey + (img - grey) * sat) * wb * gain
        img = img.clamp(0, 1) ** gamma
        if blur > 0.05:
            r = max(1, int(2.5 * blur + 0.5))
            x = torch.arange(-r, r + 1, dtype=img.dtype)
            k = torch.exp(-x ** 2 / (2 * blur ** 2))
            k = (k / k.sum())
            img = torch.nn.functional.conv2d(torch.nn.functional.pad(img[:, None], (r, r, r, r), mode="replicate"),
                                             (k[:, None] * k[None])[None, None])[:, 0]
        img = img + noise_std * torch.randn(img.shape, generator=generator)
        sample[key] = img.clamp(0, 1)
    return sample

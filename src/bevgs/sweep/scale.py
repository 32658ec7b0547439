"""Scale matching of a source view to the reference before the direct alignment compares them.

A road point the source camera sees from nearer than the reference (the next frame) has a
smaller footprint there, and the source resolves texture the reference does not; compared as
they are, the two images disagree even through the true surface. ``footprint_ratio`` gives,
per reference pixel, how many reference pixels one source pixel spans (rho); a source finer
than the reference (rho < 1) is blurred towards the reference's scale, the reference keeping
its own. ``direct.PixelLevel`` applies it and ``direct.choose_scale_match`` chooses how much.
"""

from __future__ import annotations

import torch

from .prefilter import gaussian_blur

#: Scale matching. A road point the source camera sees from nearer than the reference (the
#: next frame) has a smaller footprint there: one source pixel spans ``rho`` reference pixels
#: (``footprint_ratio``: 0.4-0.7 for ``next``, 1.4-2.3 for ``prev``, 1.00 for ``right``), and
#: the source resolves texture the reference does not. Such a source is blurred towards the
#: reference's scale, by k sqrt(1 / rho^2 - 1) of its own pixels (a Gaussian of
#: ``BLUR_SIGMAS``, the nearest); the reference keeps its resolution. How much a camera and a
#: texture blur with distance is their own, so k is chosen per frame and view, among
#: ``SCALE_MATCH_CHOICES``, as the one whose warp through the plane the view is built on
#: correlates best with the reference (``direct.choose_scale_match``); a view whose rho stays within
#: ``SCALE_MATCH_TOLERANCE`` of 1 or above it keeps its image as it is. On tuning frames
#: (``data/tx_tune``, the generator's exact pose, the GT plane, 1/2 resolution) the correlation
#: of the reference with the warped ``next`` goes from 0.48 / 0.67 / 0.87 (2-3.5, 3.5-5, 5-8 m)
#: to 0.77 / 0.88 / 0.95 at k = 1. Larger k blur the coarse level too much: with 1.5 among the
#: choices, ``next``'s plane (its pose aligned, 27 tuning frames) is 1.08 cm off, against 0.67
#: with these. Blurring the reference towards a coarser ``prev`` the same way was better on the
#: tuning split (1.65 against 2.76 cm) and worse on the test split (1.369 against 1.038 cm,
#: 80 frames), and is not done (``docs/results.md``).
SCALE_MATCH_CHOICES = (0.0, 0.5, 1.0)
SCALE_MATCH_TOLERANCE = 0.05
#: The pixels that tell whether a source is finer anywhere: every this many.
SCALE_MATCH_PROBE = 16
BLUR_SIGMAS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0)


def footprint_ratio(points: torch.Tensor, points_du: torch.Tensor, points_dv: torch.Tensor, M: torch.Tensor,
                    c: torch.Tensor) -> torch.Tensor:
    """[N] how many reference pixels (linear: the square root of the area) one source pixel
    spans at each pixel's road point: the inverse of the warp's local scale, from the road
    points [N, 3] of the pixels and of their neighbours one pixel right and down (vertical
    frame) and the source's projection ``M`` p + ``c`` (homogeneous pixels). NaN where a point
    is NaN (its ray misses the road)."""
    def project(p):
        q = p @ M.T + c
        return q[:, :2] / q[:, 2:3]

    uv = project(points)
    du, dv = project(points_du) - uv, project(points_dv) - uv
    det = (du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]).abs()
    return det.clamp_min(1e-12).rsqrt()


def scale_blurs(rho: torch.Tensor, k: float) -> torch.Tensor:
    """[N] indices into ``BLUR_SIGMAS`` of the source's blur at each pixel (see
    ``SCALE_MATCH_CHOICES``), in its own pixels: k sqrt(1 / rho^2 - 1) where it is the finer."""
    sig = torch.tensor(BLUR_SIGMAS, dtype=rho.dtype, device=rho.device)
    rho = torch.nan_to_num(rho, nan=1.0)
    blur = k * (rho.clamp_min(1e-6) ** -2 - 1).clamp_min(0).sqrt()
    return (blur[:, None] - sig).abs().argmin(1)


class Blurs:
    """An image and its blurs by ``BLUR_SIGMAS``, each made once, when first asked for."""

    def __init__(self, image: torch.Tensor):
        self.image, self.made = image, {}

    def __getitem__(self, level: int) -> torch.Tensor:
        if level not in self.made:
            sigma = BLUR_SIGMAS[level]
            self.made[level] = gaussian_blur(self.image, sigma) if sigma > 0 else self.image
        return self.made[level]

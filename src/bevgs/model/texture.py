"""The texture branch of BEV-GS (paper section 3.2, docs/formulas.md).

    image --E_t--> F_pv^t [C, H/4, W/4]        (an EfficientNet-Lite0 or MobileNetV3, separate from E_g)
          --elevation-guided query: one bilinear sample per texture cell, at the
            point (x, y(H_pred), z) on the PREDICTED surface--> F_bev^t [C, nz_t, nx_t]
          --D_t (MBConv blocks)--> --2x up-sampling--> SH [3 (L+1)^2, nz_g, nx_g]

With the colour skip (``skip="colour"``, the presets' choice) the image's own pixels
reach the Gaussians, which the 1/4-resolution features alone cannot carry:

    image RGB, k x k patch around the projection of every texture cell's surface point
          --> [3 k^2, nz_t, nx_t], concatenated to D_t's input
    image RGB, k x k patch P around the projection of every GAUSSIAN's centre
          --> [3 k^2, nz_g, nx_g]: the SH head's extra input, and the base colour
    c = sum_i w_i P_i,  w = delta (the centre pixel) + g kernel + g_m m(x)
    SH DC = (c - 0.5) / SH_C0 + residual DC,   SH degree 1 = predicted (view-dependent)

``kernel`` [k^2] is one learned resampling kernel shared by all Gaussians and m(x) its
per-Gaussian modulation from the head; g = ``KERNEL_GAIN`` and g_m = ``MODULATION_GAIN`` are
fixed reparameterisations (the shared kernel moves fast, the per-Gaussian one slowly). Why a kernel and not just the
centre pixel: opaque Gaussians are composited front to back, so a pixel shows mostly
the NEARER Gaussian that covers it, whose centre projects slightly below it, and
every Gaussian blurs over its footprint; the kernel learns the shift and the
sharpening that undo both. Kernel, modulation and residual all start at zero, so an
untrained branch renders the input image's colours at the Gaussians' projections;
Gaussians whose centre is outside the image get DC 0 (grey) as base. ``skip="none"``
is the paper's exact branch.

The texture grid is ``GEOMETRY_GRID.refined(texture_factor)`` and the Gaussian
grid ``.refined(texture_factor * gaussian_upsample)``; the predicted elevation
(on the 164 x 64 geometry grid) is up-sampled bilinearly, cell-centre aligned,
to each of them - the same resampling ``GridGaussians.from_elevation`` uses for
the Gaussian centres, so the features are read exactly where the Gaussians sit.

Two ablations of the paper are options of the same module:

* ``query="anchors"``: without elevation guidance - the features are sampled at
  the geometry branch's N_z height anchors of every texture cell and fused by
  the same softmax height fusion the geometry branch uses;
* ``encoder=None`` (``shared``): no E_t; the caller passes the geometry
  encoder's features (``BEVGS`` does this for the shared-backbone ablation).

SH layout: channel ``k * 3 + c`` of the decoder output is coefficient k (3DGS
order) of colour channel c; the renderer's colour is max(SH(dir) + 0.5, 0), so
zero coefficients are mid-grey.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import ModelConfig
from ..frames import GEOMETRY_GRID, anchor_ys, elevation_to_y
from ..render import SH_C0
from .backbones import FeatureEncoder
from .geometry import MBConv, HeightFusion, feature_intrinsics, sample_features

#: Texture query modes: the paper's elevation guidance, and the anchor ablation.
QUERIES = ("elevation", "anchors")
#: Colour skips: the image's RGB under every Gaussian plus a learned residual, or none (the paper).
SKIPS = ("colour", "none")
#: Fixed gains of the colour skip's shared resampling kernel and of its per-Gaussian
#: modulation (reparameterisations: the shared kernel moves fast, the modulation slowly).
KERNEL_GAIN = 10.0
MODULATION_GAIN = 0.1


def upsample_to(grid_map: torch.Tensor, shape: tuple[int, int]) -> torch.Tensor:
    """[B, nz, nx] map -> [B, *shape], bilinear and cell-centre aligned (identity if equal)."""
    if tuple(grid_map.shape[-2:]) == tuple(shape):
        return grid_map
    return F.interpolate(grid_map[:, None], size=shape, mode="bilinear", align_corners=False)[:, 0]


def surface_points(elevation_cm: torch.Tensor, grid) -> torch.Tensor:
    """Points on the predicted surface at the centres of ``grid``'s cells.

    elevation_cm [B, 164, 64] (or already on ``grid``) -> [B, nz, nx, 3] vertical frame (m).
    """
    h = upsample_to(elevation_cm.float(), grid.shape)
    x, z = (torch.as_tensor(a, dtype=h.dtype, device=h.device) for a in grid.centres())
    y = elevation_to_y(h)
    return torch.stack([x.expand_as(y), y, z.expand_as(y)], dim=-1)


def anchor_grid_points(grid, n_anchors: int) -> torch.Tensor:
    """[nz, nx, N_z, 3] height-anchor centres (the geometry branch's y levels) over ``grid``."""
    x, z = grid.centres()
    y = anchor_ys(n_anchors)
    pts = np.stack(np.broadcast_arrays(x[..., None], y[None, None, :], z[..., None]), axis=-1)
    return torch.from_numpy(pts.astype(np.float32))


def image_patches(image: torch.Tensor, k: int) -> torch.Tensor:
    """[B, 3, H, W] -> [B, 3 k^2, H, W]: every pixel's k x k neighbourhood (zero beyond the
    border), channel ``c * k^2 + i`` is colour c at offset i (row-major) of the patch."""
    if k <= 1:
        return image
    B, C, H, W = image.shape
    return F.unfold(image, k, padding=k // 2).reshape(B, C * k * k, H, W)


def colour_dc(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] -> the SH DC coefficient that renders it: (rgb - 0.5) / SH_C0."""
    return (rgb - 0.5) / SH_C0


class TextureDecoder(nn.Module):
    """D_t: MBConv blocks on the texture grid with one coarser level for context.

    [B, C + 1 + extra, nz_t, nx_t] (features + query validity + colour-skip patch) ->
    [B, C, nz_t, nx_t].
    """

    def __init__(self, channels: int, extra: int = 0):
        super().__init__()
        C = channels
        self.stem = nn.Sequential(nn.Conv2d(C + 1 + extra, C, 3, padding=1, bias=False), nn.BatchNorm2d(C),
                                  nn.SiLU(inplace=True))
        self.level0 = nn.Sequential(MBConv(C, C, expand=2), MBConv(C, C, expand=2))
        self.level1 = nn.Sequential(MBConv(C, 2 * C, stride=2, expand=2), MBConv(2 * C, 2 * C, expand=2))
        self.up = nn.Conv2d(2 * C, C, 1)
        self.out = MBConv(C, C, expand=2)

    def forward(self, x):
        x0 = self.level0(self.stem(x))
        x1 = self.level1(x0)
        y = x0 + self.up(F.interpolate(x1, size=x0.shape[-2:], mode="bilinear", align_corners=False))
        return self.out(y)


class SHHead(nn.Module):
    """Up-sampling layer + SH head: [B, C, nz_t, nx_t] -> [B, 3 (L+1)^2, u nz_t, u nx_t].

    Bilinear up-sampling by ``u`` then a 3x3 conv gives every Gaussian its own
    coefficients (not a copy of its texture cell's). ``extra`` channels on the Gaussian
    grid (the colour skip's RGB under every Gaussian) join after the up-sampling. The
    last layer starts near zero, so training starts from a mid-grey road (from the
    image's colours with the skip). The DC outputs are divided by the SH constant C0
    (a fixed reparameterisation): the network then predicts the view-independent
    colour offset directly, in image units, so colour is as easy to move as any other
    activation.
    """

    def __init__(self, channels: int, upsample: int, sh_degree: int, extra: int = 0, extra_out: int = 0):
        super().__init__()
        hidden = max(16, channels // 2)
        self.upsample = int(upsample)
        self.n_coeffs = (sh_degree + 1) ** 2
        self.extra_out = int(extra_out)
        self.conv = nn.Sequential(nn.Conv2d(channels + extra, hidden, 3, padding=1), nn.SiLU(inplace=True),
                                  nn.Conv2d(hidden, 3 * self.n_coeffs + self.extra_out, 1))
        nn.init.normal_(self.conv[-1].weight, std=1e-3)
        nn.init.zeros_(self.conv[-1].bias)

    def forward(self, x, extra=None):
        """-> SH coefficients [B, 3 (L+1)^2, ...], or (those, the ``extra_out`` channels) when it has any."""
        if self.upsample > 1:
            x = F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        if extra is not None:
            x = torch.cat([x, extra.to(x.dtype)], dim=1)
        out = self.conv(x)
        n = 3 * self.n_coeffs
        coeffs = torch.cat([out[:, :3] / SH_C0, out[:, 3:n]], dim=1)  # channels 0..2: coefficient 0 (DC)
        return (coeffs, out[:, n:]) if self.extra_out else coeffs


class TextureNet(nn.Module):
    """BEV-GS texture branch.

    ``forward(image [B, 3, H, W] in [0, 1], K [B, 3, 3] for that image, R_vert2cam
    [B, 3, 3], elevation [B, 164, 64] cm, features=None)`` returns a dict:

    * ``sh``          [B, N, (L+1)^2, 3] SH coefficients, N = nz_g * nx_g (row-major,
      row 0 the far edge: ``GridGaussians``' order)
    * ``query_valid`` [B, nz_t, nx_t] bool, texture cells whose query point is in the image
    * ``base_rgb``    [B, N, 3] (colour skip only) the image's RGB under every Gaussian,
      and ``base_valid`` [B, N] whether its centre projects into the image

    ``features`` [B, C, h, w] replaces E_t (shared-backbone ablation; required when
    the module was built with ``encoder=False``).
    """

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int], query: str = "elevation",
                 encoder: bool = True):
        super().__init__()
        if query not in QUERIES:
            raise ValueError(f"unknown texture query {query!r}; expected one of {QUERIES}")
        skip = getattr(cfg, "texture_skip", "none")
        if skip not in SKIPS:
            raise ValueError(f"unknown texture skip {skip!r}; expected one of {SKIPS}")
        C = cfg.channels
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        self.query_mode = query
        self.skip = skip
        self.patch = int(getattr(cfg, "texture_patch", 3)) if skip == "colour" else 0
        if skip == "colour" and (self.patch < 1 or self.patch % 2 == 0):
            raise ValueError(f"texture_patch must be an odd number of pixels >= 1, got {self.patch}")
        self.texture_grid = GEOMETRY_GRID.refined(cfg.texture_factor)
        self.gaussian_grid = cfg.gaussian_grid
        pretrained = bool(cfg.pretrained and cfg.texture_pretrained)
        self.encoder = FeatureEncoder(cfg.texture_backbone, C, pretrained) if encoder else None
        if query == "anchors":
            self.register_buffer("anchors", anchor_grid_points(self.texture_grid, cfg.n_anchors), persistent=False)
            self.fusion = HeightFusion(C)
        k2 = self.patch ** 2 if skip == "colour" else 0
        self.decoder = TextureDecoder(C, extra=3 * k2)
        self.head = SHHead(C, cfg.gaussian_upsample, cfg.sh_degree, extra=3 * k2, extra_out=k2)
        if skip == "colour":
            self.kernel = nn.Parameter(torch.zeros(k2))  # the shared resampling kernel minus the delta
            delta = torch.zeros(k2)
            delta[k2 // 2] = 1.0
            self.register_buffer("kernel_delta", delta, persistent=False)

    def query(self, feats, K, R_vert2cam, elevation):
        """Texture features on the texture grid -> (F_bev^t [B, C, nz_t, nx_t], valid [B, nz_t, nx_t])."""
        K_feat = feature_intrinsics(K.float(), self.image_size, feats.shape[-2:])
        R = R_vert2cam.float()
        if self.query_mode == "elevation":
            pts = surface_points(elevation, self.texture_grid)  # one point per cell
            return sample_features(feats, pts, K_feat, R)
        pts = self.anchors.expand(feats.shape[0], *self.anchors.shape)
        f_vox, valid = sample_features(feats, pts, K_feat, R)  # [B, C, nz, nx, N_z]
        f_bev, _ = self.fusion(f_vox, valid)
        return f_bev, valid.any(-1)

    def colour_skip(self, image, K, R_vert2cam, elevation):
        """The skip's inputs: (patch [B, 3 k^2, nz_t, nx_t] around every texture cell's surface
        point, patch [B, 3 k^2, nz_g, nx_g] around every Gaussian centre, valid [B, nz_g, nx_g]
        whether that centre projects into the image)."""
        K, R = K.float(), R_vert2cam.float()
        patches = image_patches(image.float(), self.patch)
        cells, _ = sample_features(patches, surface_points(elevation, self.texture_grid), K, R)
        gauss, valid = sample_features(patches, surface_points(elevation, self.gaussian_grid), K, R)
        return cells, gauss, valid

    def base_colour(self, patch, modulation):
        """RGB [B, 3, nz_g, nx_g] = sum_i w_i patch_i, w = delta + g (kernel + modulation)."""
        B, _, nz, nx = patch.shape
        k2 = self.patch ** 2
        w = self.kernel_delta[:, None, None] + KERNEL_GAIN * self.kernel[:, None, None] + MODULATION_GAIN * modulation
        return (patch.reshape(B, 3, k2, nz, nx) * w[:, None]).sum(dim=2)

    def image_features(self, image, features=None):
        """E_t's features [B, C, h, w] of ``image``, or ``features`` where the caller gives them."""
        if features is not None:
            return features
        if self.encoder is None:
            raise ValueError("this texture branch has no encoder of its own (shared backbone): pass features=")
        if tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"this model takes {self.image_size[0]}x{self.image_size[1]} images, "
                             f"got {image.shape[-2]}x{image.shape[-1]}")
        return self.encoder(image)

    def forward(self, image, K, R_vert2cam, elevation, features=None):
        features = self.image_features(image, features)
        f_bev, valid = self.query(features, K, R_vert2cam, elevation)
        parts = [f_bev, valid[:, None].to(f_bev.dtype)]
        base = None
        if self.skip == "colour":
            cells, gauss, base_valid = self.colour_skip(image, K, R_vert2cam, elevation)
            parts.append(cells.to(f_bev.dtype) - 0.5)
        x = self.decoder(torch.cat(parts, dim=1))
        if self.skip == "colour":
            coeffs, modulation = self.head(x, extra=gauss - 0.5)  # [B, 3 K, nz_g, nx_g], [B, k^2, nz_g, nx_g]
            # outside the image the base is grey (DC 0), inside it the resampled pixels
            rgb = self.base_colour(gauss, modulation)
            base = torch.where(base_valid[:, None], rgb, torch.full_like(rgb, 0.5))
            coeffs = torch.cat([coeffs[:, :3] + colour_dc(base).to(coeffs.dtype), coeffs[:, 3:]], dim=1)
        else:
            coeffs = self.head(x)  # [B, 3 K, nz_g, nx_g]
        B, _, nz, nx = coeffs.shape
        k = self.head.n_coeffs
        sh = coeffs.reshape(B, k, 3, nz, nx).permute(0, 3, 4, 1, 2).reshape(B, nz * nx, k, 3)
        out = {"sh": sh, "query_valid": valid}
        if base is not None:
            out["base_rgb"] = base.permute(0, 2, 3, 1).reshape(B, nz * nx, 3)
            out["base_valid"] = base_valid.reshape(B, nz * nx)
        return out

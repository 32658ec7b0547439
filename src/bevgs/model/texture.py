"""The texture branch of BEV-GS (paper section 3.2, docs/formulas.md).

    image --E_t--> F_pv^t [C, H/4, W/4]                       (MobileNetV3, separate from E_g)
          --elevation-guided query: one bilinear sample per texture cell, at the
            point (x, y(H_pred), z) on the PREDICTED surface--> F_bev^t [C, nz_t, nx_t]
          --D_t (MBConv blocks)--> --2x up-sampling--> SH [3 (L+1)^2, nz_g, nx_g]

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


class TextureDecoder(nn.Module):
    """D_t: MBConv blocks on the texture grid with one coarser level for context.

    [B, C + 1, nz_t, nx_t] (features + query validity) -> [B, C, nz_t, nx_t].
    """

    def __init__(self, channels: int):
        super().__init__()
        C = channels
        self.stem = nn.Sequential(nn.Conv2d(C + 1, C, 3, padding=1, bias=False), nn.BatchNorm2d(C),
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
    coefficients (not a copy of its texture cell's). The last layer starts near
    zero, so training starts from a mid-grey road. The DC outputs are divided by
    the SH constant C0 (a fixed reparameterisation): the network then predicts
    the view-independent colour offset from grey directly, in image units, so
    colour is as easy to move as any other activation.
    """

    def __init__(self, channels: int, upsample: int, sh_degree: int):
        super().__init__()
        hidden = max(16, channels // 2)
        self.upsample = int(upsample)
        self.n_coeffs = (sh_degree + 1) ** 2
        self.conv = nn.Sequential(nn.Conv2d(channels, hidden, 3, padding=1), nn.SiLU(inplace=True),
                                  nn.Conv2d(hidden, 3 * self.n_coeffs, 1))
        nn.init.normal_(self.conv[-1].weight, std=1e-3)
        nn.init.zeros_(self.conv[-1].bias)

    def forward(self, x):
        if self.upsample > 1:
            x = F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        out = self.conv(x)
        return torch.cat([out[:, :3] / SH_C0, out[:, 3:]], dim=1)  # channels 0..2: coefficient 0 (DC)


class TextureNet(nn.Module):
    """BEV-GS texture branch.

    ``forward(image [B, 3, H, W] in [0, 1], K [B, 3, 3] for that image, R_vert2cam
    [B, 3, 3], elevation [B, 164, 64] cm, features=None)`` returns a dict:

    * ``sh``          [B, N, (L+1)^2, 3] SH coefficients, N = nz_g * nx_g (row-major,
      row 0 the far edge: ``GridGaussians``' order)
    * ``query_valid`` [B, nz_t, nx_t] bool, texture cells whose query point is in the image

    ``features`` [B, C, h, w] replaces E_t (shared-backbone ablation; required when
    the module was built with ``encoder=False``).
    """

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int], query: str = "elevation",
                 encoder: bool = True):
        super().__init__()
        if query not in QUERIES:
            raise ValueError(f"unknown texture query {query!r}; expected one of {QUERIES}")
        C = cfg.channels
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        self.query_mode = query
        self.texture_grid = GEOMETRY_GRID.refined(cfg.texture_factor)
        self.gaussian_grid = GEOMETRY_GRID.refined(cfg.texture_factor * cfg.gaussian_upsample)
        pretrained = bool(cfg.pretrained and cfg.texture_pretrained)
        self.encoder = FeatureEncoder(cfg.texture_backbone, C, pretrained) if encoder else None
        if query == "anchors":
            self.register_buffer("anchors", anchor_grid_points(self.texture_grid, cfg.n_anchors), persistent=False)
            self.fusion = HeightFusion(C)
        self.decoder = TextureDecoder(C)
        self.head = SHHead(C, cfg.gaussian_upsample, cfg.sh_degree)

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

    def forward(self, image, K, R_vert2cam, elevation, features=None):
        if features is None:
            if self.encoder is None:
                raise ValueError("this texture branch has no encoder of its own (shared backbone): pass features=")
            if tuple(image.shape[-2:]) != self.image_size:
                raise ValueError(f"this model takes {self.image_size[0]}x{self.image_size[1]} images, "
                                 f"got {image.shape[-2]}x{image.shape[-1]}")
            features = self.encoder(image)
        f_bev, valid = self.query(features, K, R_vert2cam, elevation)
        x = self.decoder(torch.cat([f_bev, valid[:, None].to(f_bev.dtype)], dim=1))
        coeffs = self.head(x)  # [B, 3 K, nz_g, nx_g]
        B, _, nz, nx = coeffs.shape
        k = self.head.n_coeffs
        sh = coeffs.reshape(B, k, 3, nz, nx).permute(0, 3, 4, 1, 2).reshape(B, nz * nx, k, 3)
        return {"sh": sh, "query_valid": valid}

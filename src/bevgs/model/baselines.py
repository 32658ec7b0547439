"""Baselines for the geometry branch, run in the same harness as GeometryNet.

* ``FlatRoad``: H = 0 everywhere (the reference plane itself); no parameters.
* ``RoadBEVNet``: a RoadBEV-style (mono) head. The same encoder and view
  transform as GeometryNet, but the N_z height anchors are concatenated into
  channels (no softmax fusion) and the elevation is classified directly over
  80 bins of 0.5 cm spanning [-20, 20] cm (no reference plane).

Both return the same dict keys as ``GeometryNet`` where they apply
(``elevation``, ``uncertainty``, ``h_ref``).
"""

from __future__ import annotations

from torch import nn

from ..config import ModelConfig
from ..frames import ELEVATION_RANGE_CM, GEOMETRY_GRID
from .backbones import FeatureEncoder
from .geometry import BEVDecoder, anchor_points, bin_centres, feature_intrinsics, sample_features, soft_argmax

#: RoadBEV's elevation classes: 80 bins of 0.5 cm over [-20, 20] cm.
ROADBEV_BINS = 80


class FlatRoad(nn.Module):
    """The flat-road baseline: every cell at the reference plane (H = 0 cm)."""

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None):
        super().__init__()
        self.image_size = image_size

    def forward(self, image, K=None, R_vert2cam=None):
        B = image.shape[0]
        zeros = image.new_zeros((B, *GEOMETRY_GRID.shape))
        return {"elevation": zeros, "uncertainty": zeros.clone(), "h_ref": image.new_zeros(B)}


class RoadBEVNet(nn.Module):
    """RoadBEV-style head: anchors concatenated into channels, 80-class soft-argmax."""

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int], n_bins: int = ROADBEV_BINS):
        super().__init__()
        C = cfg.channels
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        self.encoder = FeatureEncoder(cfg.geometry_backbone, C, cfg.pretrained)
        self.register_buffer("anchors", anchor_points(cfg.n_anchors), persistent=False)
        self.reduce = nn.Sequential(nn.Conv2d(C * cfg.n_anchors, C, 1, bias=False), nn.BatchNorm2d(C),
                                    nn.ReLU(inplace=True))
        self.decoder = BEVDecoder(C)
        self.head = nn.Conv2d(C, n_bins, 1)
        lo, hi = ELEVATION_RANGE_CM
        self.register_buffer("bins", bin_centres(n_bins, lo, hi), persistent=False)

    def forward(self, image, K, R_vert2cam):
        if tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"this model takes {self.image_size[0]}x{self.image_size[1]} images (its preset), "
                             f"got {image.shape[-2]}x{image.shape[-1]}")
        B = image.shape[0]
        feats = self.encoder(image)
        K_feat = feature_intrinsics(K.float(), self.image_size, feats.shape[-2:])
        f_vox, valid = sample_features(feats, self.anchors.expand(B, *self.anchors.shape), K_feat, R_vert2cam.float())
        # [B, C, 164, 64, N_z] -> [B, C * N_z, 164, 64]: the anchors become channels.
        f = f_vox.permute(0, 1, 4, 2, 3).reshape(B, -1, *GEOMETRY_GRID.shape)
        x, _ = self.decoder(self.reduce(f))
        elevation, spread = soft_argmax(self.head(x), self.bins)
        return {"elevation": elevation, "uncertainty": spread, "h_ref": elevation.new_zeros(B),
                "visible": valid.any(-1)}

"""Baselines for the geometry branch, run in the same harness as GeometryNet.

Parameter-free references, computed from a dataset's own files only (the
calibration, the INS record and, for the oracle, the GT):

* ``FlatRoad`` (``flat``): H = 0 everywhere (the reference plane itself).
* ``CarPlaneRoad`` (``car-plane``): the plane the nominal camera height below the
  camera along the car's up axis (``bevgs.model.car_plane``): what a model scores
  if it trusts the INS and knows nothing of the road's shape.
* ``PlaneFitOracle`` (``plane-fit``): each frame's least-squares plane of its own
  valid GT cells. An oracle (it reads the GT), so not a method: it measures how
  much of an error is the road's shape rather than its plane.

``BASELINES`` names them. A baseline that reads more of the batch than the image,
K and R_vert2cam lists those keys in ``extra_inputs``; the evaluation loop passes
them as keyword arguments.

And a learned one, ``RoadBEVNet``: a RoadBEV-style (mono) head. The same encoder
and view transform as GeometryNet, but the N_z height anchors are concatenated
into channels (no softmax fusion) and the elevation is classified directly over
80 bins of 0.5 cm spanning [-20, 20] cm (no reference plane).

All return the same dict keys as ``GeometryNet`` where they apply
(``elevation``, ``uncertainty``, ``h_ref``).
"""

from __future__ import annotations

import torch
from torch import nn

from ..config import ModelConfig
from ..frames import ELEVATION_RANGE_CM, GEOMETRY_GRID, REF_PLANE_Y
from .backbones import FeatureEncoder
from .car_plane import car_plane_elevation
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


class CarPlaneRoad(nn.Module):
    """The car-plane baseline: the plane ``height`` (m) below the camera along the car's
    up axis, from the calibration's R (``R_l2c``) and the INS attitude (``R_vert2cam``),
    raised by ``prior_offset_cm`` [B] where a batch has it (as ``GeometryNet``'s prior)."""

    extra_inputs = ("R_l2c",)
    optional_inputs = ("prior_offset_cm",)

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None,
                 height: float = REF_PLANE_Y):
        super().__init__()
        self.image_size = image_size
        self.height = float(height)

    def forward(self, image, K=None, R_vert2cam=None, R_l2c=None, prior_offset_cm=None):
        if R_l2c is None or R_vert2cam is None:
            raise ValueError("the car-plane baseline needs R_vert2cam and R_l2c (the calibration's R) per sample")
        elevation = car_plane_elevation(R_l2c.double(), R_vert2cam.double(), self.height)
        if prior_offset_cm is not None:
            elevation = elevation + prior_offset_cm.to(elevation).reshape(-1, 1, 1)
        elevation = elevation.to(image.dtype)
        B = image.shape[0]
        return {"elevation": elevation, "uncertainty": torch.zeros_like(elevation), "h_ref": image.new_zeros(B)}


def fit_planes(ele_gt: torch.Tensor, valid: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] least-squares planes h = a + b x + c z of each map's valid cells
    (zeros for a map with fewer than 3 valid cells)."""
    x, z = (torch.as_tensor(v, dtype=torch.float64, device=ele_gt.device) for v in grid.centres())
    A = torch.stack([torch.ones_like(x), x, z], dim=-1).reshape(-1, 3)  # [nz*nx, 3]
    w = valid.reshape(valid.shape[0], -1, 1).double()
    h = ele_gt.reshape(ele_gt.shape[0], -1, 1).double()
    AtA = A.T @ (w * A)  # [B, 3, 3]
    Atb = A.T @ (w * h)  # [B, 3, 1]
    enough = valid.reshape(valid.shape[0], -1).sum(-1) >= 3
    eye = torch.eye(3, dtype=torch.float64, device=ele_gt.device)
    coef = torch.linalg.solve(torch.where(enough[:, None, None], AtA, eye), Atb)
    planes = (A @ coef).reshape(ele_gt.shape) * enough[:, None, None]
    return planes.to(ele_gt.dtype)


class PlaneFitOracle(nn.Module):
    """The plane-fit oracle: each frame's least-squares plane of its own valid GT cells."""

    extra_inputs = ("ele_gt", "valid")

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None):
        super().__init__()
        self.image_size = image_size

    def forward(self, image, K=None, R_vert2cam=None, ele_gt=None, valid=None):
        if ele_gt is None or valid is None:
            raise ValueError("the plane-fit oracle needs each sample's GT (ele_gt, valid)")
        elevation = fit_planes(ele_gt.float(), valid.bool()).to(image.dtype)
        B = image.shape[0]
        return {"elevation": elevation, "uncertainty": torch.zeros_like(elevation), "h_ref": image.new_zeros(B)}


#: name -> (class, label) of the parameter-free baselines ``bevgs eval --baseline`` runs.
BASELINES = {
    "flat": (FlatRoad, "flat road (H = 0)"),
    "car-plane": (CarPlaneRoad, "car plane (calibration + INS, nominal height)"),
    "plane-fit": (PlaneFitOracle, "plane fit to the frame's own GT (oracle)"),
}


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
        return {"elevation": elevation, "uncertainty": spread * self.cfg.spread_scale, "h_ref": elevation.new_zeros(B),
                "visible": valid.any(-1)}

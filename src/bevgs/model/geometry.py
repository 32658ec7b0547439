"""The geometry branch of BEV-GS (paper section 3.1, docs/formulas.md).

    image --E_g--> F_pv [C, H/4, W/4]
          --view transform (voxel anchors -> K, R_vert2cam -> bilinear)--> F_vox [C, 164, 64, N_z]
          --height fusion (3D convs -> softmax over anchors -> weighted sum)--> F_bev [C, 164, 64]
          --D_g (MBConv blocks)--> H_ref (pool -> MLP -> tanh) + H_off (N_b-bin soft-argmax)
          --> H = P + H_ref + H_off   [164, 64] cm

``P`` is the plane prior (``ModelConfig.geometry_prior``):

* ``car-plane`` (the presets' default): the car plane of ``bevgs.plane.car``,
  the road the calibration (``R_l2c``) and the INS attitude (``R_vert2cam``) place
  under the car. The anchors follow it (they span ``PRIOR_ANCHOR_SPAN`` around P,
  so the 3D convolutions spend them where the road is), and H_ref is a per-frame
  plane correction a + b x + c z (an offset and two tilts) rather than an offset.
  Without ``R_l2c`` the car is taken as level (its up axis vertical), as for a
  camera file.
* ``none``: the paper's exact head: P = 0, anchors at fixed heights
  (``frames.ANCHOR_Y_RANGE``), scalar H_ref.

BEV maps are kept in the elevation map's layout, rows = z (row 0 the far edge),
cols = x, so no transpose is ever needed between the network and the labels.
The grid, the anchors and the camera conventions all come from ``bevgs.frames``.

``sample_features`` (the view transform) is public: the texture branch samples
its own features with it at the predicted elevation.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import GEOMETRY_PRIORS, ModelConfig
from ..frames import (GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y, anchor_ys, elevation_to_y,
                      scale_intrinsics)
from ..plane.car import car_plane_elevation, project_points
from .backbones import FeatureEncoder

#: Points closer than this to the camera plane (m) are never projected.
MIN_DEPTH = 0.1
#: Vertical span (m) of the voxel anchors around the plane prior (``car-plane``): the
#: road's shape departs from the car plane by potholes, humps and the grade's change.
PRIOR_ANCHOR_SPAN = 0.24
#: Bound (cm per m) of the two tilts of the per-frame plane correction H_ref (``car-plane``):
#: the suspension's tenths of a degree and the grade's change ahead of the car.
PLANE_TILT_RANGE = 3.0

# ------------------------------------------------------------ view transform


def feature_intrinsics(K: torch.Tensor, image_size: tuple[int, int], feature_size: tuple[int, int]) -> torch.Tensor:
    """K [B, 3, 3] of an image of ``image_size`` -> K of its feature map of ``feature_size``.

    The feature map is the image resized by s = w_feat / W (edge to edge), so
    K_feat = S K with S = ``frames.scale_intrinsics(I, s)``: fx s, (cx + 0.5) s - 0.5.
    """
    H, W = image_size
    h, w = feature_size
    s = w / W
    if abs(h - H * s) > 1.0:
        raise ValueError(f"feature map {h}x{w} is not a uniform resize of the {H}x{W} image")
    S = torch.as_tensor(scale_intrinsics(np.eye(3), s), dtype=K.dtype, device=K.device)
    return S @ K


def sample_features(
    features: torch.Tensor,  # [B, C, h, w]
    points_vert: torch.Tensor,  # [B, *P, 3], m (``expand`` a shared set: it costs nothing)
    K_feat: torch.Tensor,  # [B, 3, 3], intrinsics of the feature map (feature_intrinsics)
    R_vert2cam: torch.Tensor,  # [B, 3, 3]
    min_depth: float = MIN_DEPTH,
):
    """Bilinearly sample ``features`` where vertical-frame points project.

    Returns (values [B, C, *P], valid [B, *P]). A point is valid when it lies at
    least ``min_depth`` in front of the camera and inside the feature map
    (pixel centres at integers, so the map covers u in [-0.5, w - 0.5]). Invalid
    points get exactly zero features, never a clamped border value; inside the
    half-pixel margin the border value is used (``padding_mode='border'``).
    """
    B, C, h, w = features.shape
    if points_vert.dim() < 3 or points_vert.shape[0] != B or points_vert.shape[-1] != 3:
        raise ValueError(f"points must be [B={B}, ..., 3], got {tuple(points_vert.shape)}")
    pts = points_vert
    batch_shape = pts.shape[1:-1]
    pts = pts.reshape(B, -1, 3).to(torch.float64 if features.dtype == torch.float64 else torch.float32)
    uv, depth = project_points(pts, K_feat.to(pts.dtype), R_vert2cam.to(pts.dtype))
    u, v = uv[..., 0], uv[..., 1]
    valid = (depth > min_depth) & (u >= -0.5) & (u <= w - 0.5) & (v >= -0.5) & (v <= h - 0.5)
    # grid_sample, align_corners=False: pixel centre u maps to (2u + 1) / w - 1.
    grid = torch.stack([(2 * u + 1) / w - 1, (2 * v + 1) / h - 1], dim=-1)
    grid = torch.where(valid[..., None], grid, torch.zeros_like(grid))  # keep NaN/inf out
    out = F.grid_sample(features, grid.unsqueeze(1).to(features.dtype), mode="bilinear",
                        padding_mode="border", align_corners=False)  # [B, C, 1, N]
    out = out.squeeze(2) * valid.unsqueeze(1).to(out.dtype)
    return out.reshape(B, C, *batch_shape), valid.reshape(B, *batch_shape)


def anchor_points(n_anchors: int) -> torch.Tensor:
    """[164, 64, N_z, 3] vertical-frame centres of the geometry voxel anchors (m)."""
    x, z = GEOMETRY_GRID.centres()
    y = anchor_ys(n_anchors)
    nz, nx = GEOMETRY_GRID.shape
    pts = np.stack(np.broadcast_arrays(x[..., None], y[None, None, :], z[..., None]), axis=-1)
    assert pts.shape == (nz, nx, n_anchors, 3)
    return torch.from_numpy(pts.astype(np.float32))


def prior_anchor_offsets(n_anchors: int, span: float = PRIOR_ANCHOR_SPAN) -> torch.Tensor:
    """[N_z] vertical offsets (m, y down) of the anchors from the prior, top (up) first,
    equally spaced cell centres over ``span``."""
    return -span / 2 + (torch.arange(n_anchors, dtype=torch.float32) + 0.5) * span / n_anchors


def prior_anchor_points(prior_cm: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
    """Anchors that follow a prior: prior elevation [B, 164, 64] cm and offsets [N_z] m ->
    [B, 164, 64, N_z, 3] vertical-frame points, y = y(prior) + offset."""
    x, z = (torch.as_tensor(v, dtype=prior_cm.dtype, device=prior_cm.device) for v in GEOMETRY_GRID.centres())
    y = elevation_to_y(prior_cm)[..., None] + offsets.to(prior_cm)  # [B, 164, 64, N_z]
    B, n = prior_cm.shape[0], offsets.numel()
    return torch.stack([x[None, ..., None].expand(B, -1, -1, n), y, z[None, ..., None].expand(B, -1, -1, n)], dim=-1)


def plane_prior(R_vert2cam: torch.Tensor, R_l2c: torch.Tensor | None,
                offset_cm: torch.Tensor | None = None) -> torch.Tensor:
    """[B, 164, 64] cm: the car-plane prior of each frame (a level car without R_l2c), raised
    by ``offset_cm`` [B] where given (the road's height above the car plane at the camera's foot)."""
    R = R_vert2cam.double()
    if R_l2c is None:
        R_l2c = R @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=R.dtype, device=R.device)
    prior = car_plane_elevation(R_l2c.double(), R, REF_PLANE_Y)
    if offset_cm is not None:
        prior = prior + offset_cm.to(prior).reshape(-1, 1, 1)
    return prior.float()


def bin_centres(n_bins: int, lo: float, hi: float) -> torch.Tensor:
    """[n_bins] centres of equal bins splitting [lo, hi] (cm)."""
    return lo + (torch.arange(n_bins, dtype=torch.float32) + 0.5) * (hi - lo) / n_bins


def soft_argmax(logits: torch.Tensor, centres: torch.Tensor):
    """Logits [B, N_b, ...] over bins -> (expected value [B, ...], spread (std) [B, ...])."""
    p = logits.float().softmax(dim=1)
    c = centres.view(1, -1, *([1] * (logits.dim() - 2)))
    mean = (p * c).sum(1)
    var = (p * (c - mean.unsqueeze(1)) ** 2).sum(1)
    return mean, var.clamp_min(1e-12).sqrt()


# ---------------------------------------------------------------- blocks


def norm_layer(kind: str, channels: int) -> nn.Module:
    """``batch``: BatchNorm (RoadBEV's choice); ``group``: GroupNorm with up to 8
    groups, independent of the other frames in the batch. BEV-GS uses ``group``:
    with batches of 4, BatchNorm's batch statistics leak the batch's average
    elevation into the global reference plane H_ref, which then differs between
    training and evaluation (measured: H_ref off by several cm in eval mode)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "group":
        g = max(d for d in range(1, 9) if channels % d == 0)
        return nn.GroupNorm(g, channels)
    raise ValueError(f"unknown norm {kind!r}")


def norm_layer3d(kind: str, channels: int) -> nn.Module:
    return nn.BatchNorm3d(channels) if kind == "batch" else norm_layer(kind, channels)  # GroupNorm takes 5-D


class MBConv(nn.Module):
    """EfficientNet inverted-residual block: 1x1 expand, 3x3 depthwise, SE, 1x1 project."""

    def __init__(self, cin: int, cout: int, stride: int = 1, expand: int = 4, se_ratio: float = 0.25,
                 norm: str = "batch"):
        super().__init__()
        mid = cin * expand
        se = max(1, int(cin * se_ratio))
        self.expand = nn.Sequential(nn.Conv2d(cin, mid, 1, bias=False), norm_layer(norm, mid), nn.SiLU(inplace=True))
        self.dw = nn.Sequential(nn.Conv2d(mid, mid, 3, stride, 1, groups=mid, bias=False), norm_layer(norm, mid),
                                nn.SiLU(inplace=True))
        self.se = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(mid, se, 1), nn.SiLU(inplace=True),
                                nn.Conv2d(se, mid, 1), nn.Sigmoid())
        self.project = nn.Sequential(nn.Conv2d(mid, cout, 1, bias=False), norm_layer(norm, cout))
        self.residual = stride == 1 and cin == cout

    def forward(self, x):
        y = self.dw(self.expand(x))
        y = self.project(y * self.se(y))
        return x + y if self.residual else y


class BEVDecoder(nn.Module):
    """D_g: MBConv blocks on the BEV map at 1, 1/2 and 1/4 resolution with a
    top-down path back to full resolution (the coarse levels widen the receptive
    field to the whole 1.9 m x 5 m patch).

    [B, C, 164, 64] -> (full-resolution features [B, C, 164, 64], deepest [B, 2C, 41, 16]).
    """

    def __init__(self, channels: int, norm: str = "batch"):
        super().__init__()
        C = channels
        n = {"norm": norm}
        # Full resolution (10k cells) is where the time goes: narrower expansion there.
        self.level0 = nn.Sequential(MBConv(C, C, expand=2, **n), MBConv(C, C, expand=2, **n))
        self.level1 = nn.Sequential(MBConv(C, 2 * C, stride=2, **n), MBConv(2 * C, 2 * C, **n))
        self.level2 = nn.Sequential(MBConv(2 * C, 2 * C, stride=2, **n), MBConv(2 * C, 2 * C, **n))
        self.up1 = nn.Conv2d(2 * C, 2 * C, 1)
        self.up0 = nn.Conv2d(2 * C, C, 1)
        self.out = MBConv(C, C, expand=2, **n)

    def forward(self, x):
        x0 = self.level0(x)
        x1 = self.level1(x0)
        x2 = self.level2(x1)
        y1 = x1 + self.up1(F.interpolate(x2, size=x1.shape[-2:], mode="bilinear", align_corners=False))
        y0 = x0 + self.up0(F.interpolate(y1, size=x0.shape[-2:], mode="bilinear", align_corners=False))
        return self.out(y0), x2


class HeightFusion(nn.Module):
    """Stacked 3D convolutions -> one score per anchor -> softmax over the anchors ->
    weighted sum. Anchors outside the image get no weight (score -inf).

    F_vox [B, C, 164, 64, N_z], valid [B, 164, 64, N_z] -> (F_bev [B, C, 164, 64], weights [B, 164, 64, N_z]).
    """

    def __init__(self, channels: int, norm: str = "batch"):
        super().__init__()
        hidden = max(8, channels // 4)
        # A 1x1x1 reduction first: 3x3x3 kernels on all C channels of 100k+ voxels
        # would dominate the whole network's cost.
        self.score = nn.Sequential(
            nn.Conv3d(channels, hidden, 1, bias=False), norm_layer3d(norm, hidden), nn.ReLU(inplace=True),
            nn.Conv3d(hidden, hidden, 3, padding=1, bias=False), norm_layer3d(norm, hidden), nn.ReLU(inplace=True),
            nn.Conv3d(hidden, hidden, 3, padding=1, bias=False), norm_layer3d(norm, hidden), nn.ReLU(inplace=True),
            nn.Conv3d(hidden, 1, 1),
        )

    @staticmethod
    def anchor_weights(score: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Scores [B, 164, 64, N_z] -> softmax weights over each cell's visible anchors."""
        score = score.float().masked_fill(~valid, float("-inf"))
        # A cell with no visible anchor has all-zero features: give it uniform weights
        # rather than the NaN of a softmax over nothing.
        none = ~valid.any(-1, keepdim=True)
        score = torch.where(none, torch.zeros_like(score), score)
        return score.softmax(dim=-1)

    def forward(self, f_vox, valid):
        weights = self.anchor_weights(self.score(f_vox).squeeze(1), valid)
        return (f_vox * weights.unsqueeze(1).to(f_vox.dtype)).sum(-1), weights


# ------------------------------------------------------------------ network


class GeometryNet(nn.Module):
    """BEV-GS geometry branch.

    ``forward(image [B, 3, H, W] in [0, 1], K [B, 3, 3] for that image,
    R_vert2cam [B, 3, 3], R_l2c [B, 3, 3] or None, prior_offset_cm [B] or None)`` returns a dict:

    * ``elevation``   [B, 164, 64] cm, H = P + H_ref + H_off (row 0 the far edge)
    * ``uncertainty`` [B, 164, 64] cm, std of each cell's offset-bin distribution, times
      ``cfg.spread_scale`` (``bevgs calibrate``)
    * ``prior``       [B, 164, 64] cm, the plane prior P (zeros for ``none``)
    * ``h_ref``       [B] cm, the reference plane's offset, in [-r, r]
    * ``h_ref_map``   [B, 164, 64] cm, H_ref over the grid (``car-plane``: a + b x + c z,
      tilts within +-PLANE_TILT_RANGE cm/m)
    * ``h_off``       [B, 164, 64] cm, the per-cell offset, in [-r, r]
    * ``offset_logits`` [B, N_b, 164, 64]
    * ``anchor_weights`` [B, 164, 64, N_z], the height-fusion softmax
    * ``visible``     [B, 164, 64] bool, cells with at least one anchor in the image

    Each frame of a batch may have its own K, R_vert2cam and R_l2c. ``extra_inputs``
    names what the model reads from a batch beyond the image, K and R_vert2cam;
    ``optional_inputs`` what it reads where a batch has it: ``prior_offset_cm``, the car
    plane's error at the camera's foot where something measured it (``bevgs.plane.track``),
    which raises the prior (default 0).
    """

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int]):
        super().__init__()
        C = cfg.channels
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        if cfg.geometry_prior not in GEOMETRY_PRIORS:
            raise ValueError(f"unknown geometry prior {cfg.geometry_prior!r}; expected one of {GEOMETRY_PRIORS}")
        self.prior = cfg.geometry_prior
        self.extra_inputs = ("R_l2c",) if self.prior == "car-plane" else ()
        self.optional_inputs = ("prior_offset_cm",) if self.prior == "car-plane" else ()
        self.encoder = FeatureEncoder(cfg.geometry_backbone, C, cfg.pretrained)
        self.register_buffer("anchors", anchor_points(cfg.n_anchors), persistent=False)
        self.register_buffer("anchor_offsets", prior_anchor_offsets(cfg.n_anchors), persistent=False)
        self.fusion = HeightFusion(C, norm="group")
        self.decoder = BEVDecoder(C, norm="group")
        r = cfg.offset_range_cm
        # H_ref: an offset (paper), or an offset and two tilts (car-plane prior)
        self.ref_head = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(2 * C, C), nn.ReLU(inplace=True),
                                      nn.Linear(C, 3 if self.prior == "car-plane" else 1), nn.Tanh())
        x, z = GEOMETRY_GRID.centres()
        # centred cell coordinates (m): the plane correction's offset is its mean over the grid
        self.register_buffer("plane_coords", torch.tensor(np.stack([x - x.mean(), z - z.mean()]),
                                                          dtype=torch.float32), persistent=False)
        self.offset_head = nn.Conv2d(C, cfg.offset_bins, 1)
        self.register_buffer("bins", bin_centres(cfg.offset_bins, -r, r), persistent=False)

    def _check_inputs(self, image, K, R):
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"image must be [B, 3, H, W], got {tuple(image.shape)}")
        if tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"this model takes {self.image_size[0]}x{self.image_size[1]} images (its preset), "
                             f"got {image.shape[-2]}x{image.shape[-1]}")
        B = image.shape[0]
        if K.shape != (B, 3, 3) or R.shape != (B, 3, 3):
            raise ValueError(f"K and R_vert2cam must be [B, 3, 3] with B = {B}, got {tuple(K.shape)}, {tuple(R.shape)}")

    def voxel_anchors(self, prior: torch.Tensor | None, batch: int) -> torch.Tensor:
        """[B, 164, 64, N_z, 3] anchor centres: around the prior [B, 164, 64] cm, or fixed."""
        if prior is None:
            return self.anchors.expand(batch, *self.anchors.shape)
        return prior_anchor_points(prior, self.anchor_offsets)

    def lift(self, image, K, R_vert2cam, prior: torch.Tensor | None = None):
        """Encoder + view transform + height fusion -> (F_bev [B, C, 164, 64], weights, valid)."""
        self._check_inputs(image, K, R_vert2cam)
        feats = self.encoder(image)
        K_feat = feature_intrinsics(K.float(), self.image_size, feats.shape[-2:])
        f_vox, valid = sample_features(feats, self.voxel_anchors(prior, image.shape[0]), K_feat, R_vert2cam.float())
        f_bev, weights = self.fusion(f_vox, valid)
        return f_bev, weights, valid

    def reference_plane(self, deep: torch.Tensor) -> torch.Tensor:
        """H_ref [B, 164, 64] cm from the deepest BEV features [B, 2C, 41, 16]."""
        out = self.ref_head(deep).float()
        h = out[:, :1, None] * self.cfg.offset_range_cm  # [B, 1, 1]
        if self.prior != "car-plane":
            return h.expand(-1, *GEOMETRY_GRID.shape)
        tilts = out[:, 1:] * PLANE_TILT_RANGE  # [B, 2] cm per m along x and z
        return h + torch.einsum("bk,khw->bhw", tilts, self.plane_coords)

    def forward(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None):
        prior = plane_prior(R_vert2cam, R_l2c, prior_offset_cm) if self.prior == "car-plane" else None
        f_bev, weights, valid = self.lift(image, K, R_vert2cam, prior)
        x, deep = self.decoder(f_bev)
        h_ref = self.reference_plane(deep)
        logits = self.offset_head(x)
        h_off, spread = soft_argmax(logits, self.bins)
        base = h_ref if prior is None else prior + h_ref
        return {
            "elevation": base + h_off,
            "uncertainty": spread * self.cfg.spread_scale,
            "prior": torch.zeros_like(h_off) if prior is None else prior,
            "h_ref": h_ref.mean(dim=(1, 2)),
            "h_ref_map": h_ref,
            "h_off": h_off,
            "offset_logits": logits,
            "anchor_weights": weights,
            "visible": valid.any(-1),
        }


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())

"""The car-plane warp baseline (``bevgs eval --baseline warp``): novel views with no learning.

Each target pixel's ray is cut with the car plane (``bevgs.plane.car``) and the left image
is sampled where the hit projects::

    target pixel (u, v) --K^-1, viewmat^-1--> ray in vertical frame
        --n . p = -height--> hit P [3] (kept if in front, inside the ROI)
        --R_vert2cam, K--> left pixel --bilinear--> colour

``warp_through_plane`` warps through any plane; ``warp_views`` warps a dataset batch's left
images into its right and next views through each frame's car plane. A model that learns
the road's texture must beat it on the pixels it reaches.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, REF_PLANE_Y, Grid, StereoCamera
from ..plane.car import CarPlane, car_plane_normal, check_plane_heights, check_plane_normals

__all__ = ["warp_through_plane", "warp_views"]


def _batched(t: torch.Tensor, dims: int, B: int, name: str) -> torch.Tensor:
    """``t`` with a leading batch dimension of size B (an unbatched ``t`` is broadcast)."""
    t = torch.as_tensor(t)
    if t.dim() == dims:
        t = t[None]
    if t.dim() != dims + 1 or t.shape[0] not in (1, B):
        raise ValueError(f"{name} must have {dims} dims or a batch of {B}, got shape {tuple(t.shape)}")
    return t.expand(B, *t.shape[1:])


def _plane_tensors(plane, B: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """(normals [B, 3], heights [B]) float64 from a CarPlane or a (normals, heights) pair."""
    if isinstance(plane, CarPlane):
        n, h = torch.tensor(plane.n.copy()), torch.tensor(plane.height)
    else:
        n, h = plane
    n = _batched(torch.as_tensor(n, dtype=torch.float64, device=device), 1, B, "plane normals")
    h = torch.as_tensor(h, dtype=torch.float64, device=device)
    h = h.expand(B) if h.dim() == 0 else _batched(h, 0, B, "plane heights")
    check_plane_normals(n)
    check_plane_heights(h)
    return n, h


def _target_rays(K: torch.Tensor, viewmat: torch.Tensor, H: int, W: int):
    """Target-camera rays in the vertical frame: (centres [B, 1, 3], directions [B, H*W, 3]).

    Directions have unit target-camera z, so the ray parameter is the target depth.
    """
    v, u = torch.meshgrid(torch.arange(H, dtype=K.dtype, device=K.device),
                          torch.arange(W, dtype=K.dtype, device=K.device), indexing="ij")
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, -1, 3)  # [1, HW, 3]
    d_cam = pix @ torch.linalg.inv(K).transpose(-1, -2)  # [B, HW, 3], z = 1
    R, t = viewmat[:, :3, :3], viewmat[:, :3, 3]
    centre = -(R.transpose(-1, -2) @ t[..., None])[..., 0]  # [B, 3]
    return centre[:, None], d_cam @ R  # row form of R^T d


def _left_pixels(P: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor):
    """Vertical-frame points P [B, N, 3] -> (left pixel uv [B, N, 2], depth [B, N])."""
    p = P @ R_vert2cam.transpose(-1, -2)
    z = p[..., 2]
    zs = torch.where(z > 0, z, torch.ones_like(z))
    x, y = p[..., 0] / zs, p[..., 1] / zs
    u = K[:, None, 0, 0] * x + K[:, None, 0, 1] * y + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * y + K[:, None, 1, 2]
    return torch.stack([u, v], dim=-1), z


def warp_through_plane(left: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor,
                       target_viewmat: torch.Tensor, plane, roi: Grid = GEOMETRY_GRID):
    """Predict a target camera's image by warping the left image through a plane.

    Args:
        left: [3, H, W] or [B, 3, H, W] float image in [0, 1] (the source).
        K: [3, 3] or [B, 3, 3] intrinsics of both images (OpenCV convention, pixel
            centres at integer coordinates).
        R_vert2cam: [3, 3] or [B, 3, 3] vertical frame -> left camera.
        target_viewmat: [4, 4] or [B, 4, 4] vertical frame -> target camera
            (``StereoCamera.viewmat_right()``, ``viewmat_other(R_rel, T_rel)``).
        plane: a ``CarPlane``, or (normals [B, 3], heights [B] or float) in the
            vertical frame.
        roi: only plane points with x in [roi.x_min, roi.x_max] and z in
            [roi.z_min, roi.z_max] (vertical frame) are used.

    Returns:
        (image [.., 3, H, W] in ``left``'s dtype, valid [.., H, W] bool): a pixel is
        valid when its ray hits the plane in front of the target camera, inside the
        ROI, at a point that projects into the left image; invalid pixels are 0.
    """
    unbatched = left.dim() == 3
    img = left[None] if unbatched else left
    if img.dim() != 4 or img.shape[1] != 3:
        raise ValueError(f"left must be [3, H, W] or [B, 3, H, W], got shape {tuple(left.shape)}")
    B, _, H, W = img.shape
    f64 = dict(dtype=torch.float64, device=img.device)
    K = _batched(K, 2, B, "K").to(**f64)
    R_v2c = _batched(R_vert2cam, 2, B, "R_vert2cam").to(**f64)
    V = _batched(target_viewmat, 2, B, "target_viewmat").to(**f64)
    n, h = _plane_tensors(plane, B, img.device)

    centre, dirs = _target_rays(K, V, H, W)
    denom = (dirs * n[:, None]).sum(-1)  # [B, HW]
    hits = denom.abs() > 1e-12
    depth = (-h[:, None] - (centre * n[:, None]).sum(-1)) / torch.where(hits, denom, torch.ones_like(denom))
    P = centre + depth[..., None] * dirs  # [B, HW, 3]
    x, z = P[..., 0], P[..., 2]
    in_roi = (x >= roi.x_min) & (x <= roi.x_max) & (z >= roi.z_min) & (z <= roi.z_max)
    uv, z_left = _left_pixels(P, K, R_v2c)
    in_left = (z_left > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= W - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= H - 1)
    valid = (hits & (depth > 0) & in_roi & in_left).reshape(B, H, W)

    # align_corners=True: normalised -1 / +1 are the centres of the first / last pixels
    scale = torch.tensor([2.0 / max(W - 1, 1), 2.0 / max(H - 1, 1)], **f64)
    grid = (uv * scale - 1.0).reshape(B, H, W, 2)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))  # off-image: no NaNs
    out = F.grid_sample(img, grid.to(img.dtype), mode="bilinear", padding_mode="zeros", align_corners=True)
    out = out * valid[:, None].to(out.dtype)
    return (out[0], valid[0]) if unbatched else (out, valid)


def _view_matrices(batch: dict, views) -> torch.Tensor:
    """[B, V, 4, 4] float64 vertical frame -> camera matrices of each sample's ``views``."""
    B, _, H, W = batch["image"].shape
    as_np = lambda k, i: batch[k][i].detach().double().cpu().numpy()  # noqa: E731
    mats = []
    for i in range(B):
        cam = StereoCamera(as_np("K", i), as_np("R_vert2cam", i), float(batch["baseline"][i]), int(W), int(H))
        row = {"left": cam.viewmat_left, "right": cam.viewmat_right,
               "next": lambda: cam.viewmat_other(as_np("next_R", i), as_np("next_T", i))}  # noqa: B023
        for v in views:
            if v not in row:
                raise ValueError(f"unknown view {v!r}; expected left, right or next")
        mats.append(np.stack([row[v]() for v in views]))
    return torch.as_tensor(np.stack(mats), dtype=torch.float64)


def warp_views(batch: dict, views=("right", "next"), height=REF_PLANE_Y):
    """Car-plane warps of a dataset batch's left images into ``views``.

    ``batch``: ``image`` [B, 3, H, W], ``K``, ``R_vert2cam``, ``R_l2c`` [B, 3, 3],
    ``baseline`` [B] (m), ``next_R`` [B, 3, 3], ``next_T`` [B, 3]. ``height``: float
    or Tensor [B] (m). Returns (rgb [B, V, 3, H, W], valid [B, V, H, W] bool).
    """
    if "R_l2c" not in batch:
        raise KeyError("warp_views needs batch['R_l2c'] [B, 3, 3], the calibration rotation LiDAR -> left camera")
    image = batch["image"]
    B, _, H, W = image.shape
    nv = len(views)
    dev = image.device
    Vm = _view_matrices(batch, views).to(dev).reshape(B * nv, 4, 4)
    n = car_plane_normal(batch["R_l2c"].to(dev, torch.float64), batch["R_vert2cam"].to(dev, torch.float64))
    h = torch.as_tensor(height, dtype=torch.float64, device=dev).expand(B)
    rep = lambda t: t[:, None].expand(B, nv, *t.shape[1:]).reshape(B * nv, *t.shape[1:])  # noqa: E731
    rgb, valid = warp_through_plane(rep(image), rep(batch["K"].to(dev)), rep(batch["R_vert2cam"].to(dev)),
                                    Vm, (rep(n), rep(h)))
    return rgb.reshape(B, nv, 3, H, W), valid.reshape(B, nv, H, W)

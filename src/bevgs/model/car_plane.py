"""The car plane: the road a camera knows from its calibration and INS alone.

The cameras are bolted to a car whose wheels rest on the road, so the calibration
(``R``: LiDAR/body frame -> left camera) and the INS attitude already say where the
road under the car is: the plane ``height`` (nominal camera height, 1.1 m) below the
camera along the car's up axis. In the vertical frame (x right, y down, z forward,
see ``bevgs.frames``) that axis is ``n = R_vert2cam^T R e_z`` and the plane is

    {p : n . p = -height},    n unit, pointing up (n_y < 0).

On a level car n = (0, -1, 0) and the plane is the reference plane y = 1.1 m
(elevation 0 everywhere); on a graded road the car pitches with the grade and the
plane is a ramp in the gravity-aligned vertical frame. Two baselines follow:

* ``CarPlane.elevation_map`` / ``car_plane_elevation``: the elevation map of a model
  that trusts the INS and knows nothing of the road's shape. A model that learns
  the road must beat it.
* ``warp_through_plane`` / ``warp_views``: the no-learning novel-view baseline. Each
  target pixel's ray is cut with the car plane and the left image is sampled where
  the hit projects::

      target pixel (u, v) --K^-1, viewmat^-1--> ray in vertical frame
          --n . p = -height--> hit P [3] (kept if in front, inside the ROI)
          --R_vert2cam, K--> left pixel --bilinear--> colour

NumPy (``CarPlane``) is the plain float64 reference; the torch functions are the
batched versions and the tests hold the two together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, REF_PLANE_Y, Grid, StereoCamera, rot_x

#: A normal whose length differs from 1 by more than this is refused.
UNIT_TOLERANCE = 1e-6
#: Rotation columns may be this far from unit length (rounded calibration files);
#: ``from_calibration`` normalises the up axis and refuses anything worse.
ROTATION_TOLERANCE = 1e-3

__all__ = ["CarPlane", "car_plane_normal", "car_plane_elevation", "plane_elevation", "tilted_mount",
           "warp_through_plane", "warp_views"]


# ------------------------------------------------------------------ validation


def _check_normal(n: np.ndarray) -> None:
    if n.shape != (3,):
        raise ValueError(f"car plane normal must have shape (3,), got {n.shape}")
    if not np.all(np.isfinite(n)):
        raise ValueError(f"car plane normal {n.tolist()} is not finite")
    norm = float(np.linalg.norm(n))
    if abs(norm - 1.0) > UNIT_TOLERANCE:
        raise ValueError(f"car plane normal {n.tolist()} has length {norm:.9f}; it must be a unit vector")
    if n[1] >= 0:
        raise ValueError(f"car plane normal {n.tolist()} does not point up (its y must be negative "
                         "in the vertical frame, whose y points down)")


def _check_height(height: float) -> None:
    if not np.isfinite(height) or height <= 0:
        raise ValueError(f"car plane height must be a finite positive distance (m), got {height}")


def _check_normals_t(n: torch.Tensor) -> None:
    """Batched ``_check_normal`` for torch normals [..., 3]."""
    if n.shape[-1:] != (3,):
        raise ValueError(f"car plane normals must have shape [..., 3], got {tuple(n.shape)}")
    if not bool(torch.isfinite(n).all()):
        raise ValueError("car plane normals are not all finite")
    worst = float((n.double().norm(dim=-1) - 1.0).abs().max()) if n.numel() else 0.0
    if worst > UNIT_TOLERANCE:
        raise ValueError(f"car plane normals must be unit vectors (worst length error {worst:.3g})")
    if not bool((n[..., 1] < 0).all()):
        raise ValueError("car plane normals must point up (negative y in the vertical frame)")


def _check_heights_t(h: torch.Tensor) -> None:
    if not bool((torch.isfinite(h) & (h > 0)).all()):
        raise ValueError("car plane heights must be finite positive distances (m)")


def _check_rotation(R: np.ndarray, name: str) -> None:
    if R.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 rotation, got shape {R.shape}")
    if not np.all(np.isfinite(R)):
        raise ValueError(f"{name} is not finite")


# ---------------------------------------------------------- the plane (NumPy)


@dataclass(frozen=True, eq=False)
class CarPlane:
    """The plane ``{p : n . p = -height}`` of the vertical frame.

    ``n`` [3]: unit up-normal (n[1] < 0), vertical frame; ``height`` (m): distance
    of the left camera above the plane.
    """

    n: np.ndarray  # [3]
    height: float = REF_PLANE_Y

    def __post_init__(self):
        n = np.array(self.n, dtype=np.float64)
        _check_normal(n)
        _check_height(float(self.height))
        n.setflags(write=False)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "height", float(self.height))

    @classmethod
    def from_calibration(cls, R_l2c, R_vert2cam, height: float = REF_PLANE_Y) -> "CarPlane":
        """The plane ``height`` below the camera along the car's up axis.

        ``R_l2c`` [3, 3]: calibration rotation LiDAR/body -> left camera; the car's
        up (LiDAR z) is ``R_l2c[:, 2]`` in the camera. ``R_vert2cam`` [3, 3]: vertical
        frame -> left camera (``frames.ins_pose``).
        """
        R_l2c = np.asarray(R_l2c, dtype=np.float64)
        R_vert2cam = np.asarray(R_vert2cam, dtype=np.float64)
        _check_rotation(R_l2c, "R_l2c")
        _check_rotation(R_vert2cam, "R_vert2cam")
        up = R_vert2cam.T @ R_l2c[:, 2]
        norm = float(np.linalg.norm(up))
        if abs(norm - 1.0) > ROTATION_TOLERANCE:
            raise ValueError(f"R_vert2cam^T R_l2c e_z has length {norm:.6f}; are both matrices rotations?")
        return cls(up / norm, height)

    def y_at(self, x, z) -> np.ndarray:
        """Vertical-frame y (m, down) of the plane under points (x, z) (m, any shape)."""
        x = np.asarray(x, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        n = self.n
        return -(self.height + n[0] * x + n[2] * z) / n[1]

    def elevation_map(self, grid: Grid = GEOMETRY_GRID) -> np.ndarray:
        """[nz, nx] float32 elevation (cm, up) of the plane at ``grid``'s cell centres."""
        x, z = grid.centres()
        # 100 (1.1 - y) rather than 110 - 100 y: exactly 0 on the reference plane
        return (100.0 * (REF_PLANE_Y - self.y_at(x, z))).astype(np.float32)


# ---------------------------------------------------------- the plane (torch)


def car_plane_normal(R_l2c: torch.Tensor, R_vert2cam: torch.Tensor) -> torch.Tensor:
    """[..., 3] unit up-normals ``R_vert2cam^T R_l2c e_z`` from R_l2c, R_vert2cam [..., 3, 3]."""
    up = (R_vert2cam.transpose(-1, -2) @ R_l2c[..., :, 2:3])[..., 0]
    return up / up.norm(dim=-1, keepdim=True)


def plane_elevation(n: torch.Tensor, height, grid: Grid = GEOMETRY_GRID) -> torch.Tensor:
    """[..., nz, nx] elevation (cm) of planes ``n . p = -height`` at ``grid``'s cell centres.

    ``n`` [..., 3] unit up-normals (vertical frame); ``height`` float or Tensor [...] (m).
    """
    _check_normals_t(n)
    h = torch.as_tensor(height, dtype=n.dtype, device=n.device).expand(n.shape[:-1])
    _check_heights_t(h)
    x, z = (torch.as_tensor(c, dtype=n.dtype, device=n.device) for c in grid.centres())  # [nz, nx]
    nx, ny, nz = (n[..., k, None, None] for k in range(3))
    y = -(h[..., None, None] + nx * x + nz * z) / ny
    return 100.0 * (REF_PLANE_Y - y)


def car_plane_elevation(R_l2c: torch.Tensor, R_vert2cam: torch.Tensor, height=REF_PLANE_Y,
                        grid: Grid = GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] car-plane elevation maps (cm) from R_l2c, R_vert2cam [B, 3, 3].

    ``height``: float or Tensor [B] (m). Same dtype/device as the inputs.
    """
    return plane_elevation(car_plane_normal(R_l2c, R_vert2cam), height, grid)


def car_plane_prior(R_l2c: torch.Tensor, R_vert2cam: torch.Tensor, height=REF_PLANE_Y,
                    prior_offset_cm: torch.Tensor | None = None) -> torch.Tensor:
    """[B, 164, 64] float64 cm: ``car_plane_elevation`` raised by ``prior_offset_cm`` [B] where
    given (the track plane's offset): the prior of the car-plane baseline and of the sweeps."""
    prior = car_plane_elevation(R_l2c.double(), R_vert2cam.double(), height)
    if prior_offset_cm is not None:
        prior = prior + prior_offset_cm.to(prior).reshape(-1, 1, 1)
    return prior


def tilted_mount(R_l2c: torch.Tensor, tilt_cm_per_m: float) -> torch.Tensor:
    """``R_l2c`` [3, 3] turned about the camera's x axis so that the car plane it gives rises
    by ``tilt_cm_per_m`` per m of distance (to 2e-3 cm over the grid at 0.5 cm/m): the mount
    to give a car-plane model, whose prior, anchors and Gaussians then follow."""
    turn = rot_x(math.atan(tilt_cm_per_m / 100.0))
    return torch.as_tensor(turn, dtype=R_l2c.dtype, device=R_l2c.device) @ R_l2c


# ------------------------------------------------------------------ the warp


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
    _check_normals_t(n)
    _check_heights_t(h)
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

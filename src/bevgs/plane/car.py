"""The car plane: the road a camera knows from its calibration and INS alone.

The cameras are bolted to a car whose wheels rest on the road, so the calibration
(``R``: LiDAR/body frame -> left camera) and the INS attitude already say where the
road under the car is: the plane ``height`` (nominal camera height, 1.1 m) below the
camera along the car's up axis. In the vertical frame (x right, y down, z forward,
see ``bevgs.frames``) that axis is ``n = R_vert2cam^T R e_z`` and the plane is

    {p : n . p = -height},    n unit, pointing up (n_y < 0).

On a level car n = (0, -1, 0) and the plane is the reference plane y = 1.1 m
(elevation 0 everywhere); on a graded road the car pitches with the grade and the
plane is a ramp in the gravity-aligned vertical frame.

``CarPlane.elevation_map`` / ``car_plane_elevation`` is the elevation map of a model that
trusts the INS and knows nothing of the road's shape (the ``car-plane`` baseline); a model
that learns the road must beat it. ``car_plane_prior`` is the prior of that baseline, of the
sweeps and of the geometry head; ``tilted_mount`` turns a mount so that the plane it gives
rises by a tilt (what the lane and track planes give a model); ``project_points`` is the
camera's view of vertical-frame points (the model's view transform and the lane markings'
bird's-eye view read it). The warp baseline, which samples the left image through this
plane, is ``bevgs.model.warp``.

NumPy (``CarPlane``) is the plain float64 reference; the torch functions are the
batched versions and the tests hold the two together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..frames import GEOMETRY_GRID, REF_PLANE_Y, Grid, rot_x

#: A normal whose length differs from 1 by more than this is refused.
UNIT_TOLERANCE = 1e-6
#: Rotation columns may be this far from unit length (rounded calibration files);
#: ``from_calibration`` normalises the up axis and refuses anything worse.
ROTATION_TOLERANCE = 1e-3

__all__ = ["CarPlane", "car_plane_normal", "car_plane_elevation", "car_plane_prior", "plane_elevation",
           "tilted_mount", "project_points", "check_plane_normals", "check_plane_heights"]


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


def check_plane_normals(n: torch.Tensor) -> None:
    """Batched ``_check_normal`` for torch normals [..., 3] (ValueError where one is not a unit up-normal)."""
    if n.shape[-1:] != (3,):
        raise ValueError(f"car plane normals must have shape [..., 3], got {tuple(n.shape)}")
    if not bool(torch.isfinite(n).all()):
        raise ValueError("car plane normals are not all finite")
    worst = float((n.double().norm(dim=-1) - 1.0).abs().max()) if n.numel() else 0.0
    if worst > UNIT_TOLERANCE:
        raise ValueError(f"car plane normals must be unit vectors (worst length error {worst:.3g})")
    if not bool((n[..., 1] < 0).all()):
        raise ValueError("car plane normals must point up (negative y in the vertical frame)")


def check_plane_heights(h: torch.Tensor) -> None:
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
    check_plane_normals(n)
    h = torch.as_tensor(height, dtype=n.dtype, device=n.device).expand(n.shape[:-1])
    check_plane_heights(h)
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


# ------------------------------------------------------------ the camera's view


def project_points(points_vert: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor):
    """Vertical-frame points [B, N, 3] -> (uv [B, N, 2] px, depth [B, N] m).

    p_cam = R_vert2cam p (same origin); u = (fx x + s y) / z + cx, v = fy y / z + cy.
    """
    p = torch.einsum("bij,bnj->bni", R_vert2cam, points_vert)
    z = p[..., 2]
    zs = torch.where(z.abs() < 1e-6, torch.full_like(z, 1e-6), z)
    u = (K[:, 0, 0, None] * p[..., 0] + K[:, 0, 1, None] * p[..., 1]) / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * p[..., 1] / zs + K[:, 1, 2, None]
    return torch.stack([u, v], dim=-1), z

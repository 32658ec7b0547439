"""A frame's shape fused with its drive's later frames' on its own grid (``bevgs eval
--later-frames``).

A frame sees the far rows of its grid at 5-7 m, where one stereo pair or one image measures
little of the road's shape; the drive's next frames see the same cells from nearer. For a
recorded drive, each frame's shape (its heights less its own least-squares plane,
``metrics.geometry.relief``) is fused with the shapes of up to N frames after it:

1. ``carry``: each cell's road point (the frame's own height there) is taken through the
   two frames' INS records (``frames.frame_relative_pose``) into the later frame's vertical
   frame, and the later frame's shape and uncertainty are read there (bilinear).
2. ``level``: the carried shape less the weighted least-squares plane of its difference from
   the frame's own shape over the cells both see (``fusion.levelling_plane``). Neither the
   records' few millimetres of relative height and tilt error nor the two frames' different
   planes reach the result.
3. The shapes' weighted mean, with the map's weights (``fusion``): w1 = (z_min / z)^p /
   (sigma^2 + sigma_0^2), z the distance ahead at which each frame saw the cell. The
   frame keeps its own plane. Its uncertainty: a share of its own variance stays, that of its
   plane (``PLANE_VARIANCE_SHARE``); the rest becomes the shapes' weighted mean's.

A cell no later frame sees keeps the frame's own height; so does a frame with no later
frame (a drive's last), and each frame says which later frames it took.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..frames import GEOMETRY_GRID, elevation_to_y, frame_relative_pose, ins_pose
from ..metrics.geometry import relief
from .fusion import DISTANCE_POWER, MIN_SHARED_CELLS, SIGMA_FLOOR_CM, distance_factor, levelling_plane, plane_at

#: The share of a frame's variance (its uncertainty squared) that is its plane's, which the later
#: frames do not reduce: the fused variance is this share of the frame's own plus the rest of
#: the shapes' weighted mean's. Chosen on the tuning split (``data/tx_tune``, `right` and
#: `right,prev,next` with the relief read-out; ``studies/later_frames.py``): Spearman rho 0.519 /
#: 0.538 against 0.486 / 0.501 with the weighted mean's variance alone (docs/results.md, "A
#: recorded drive's later frames").
PLANE_VARIANCE_SHARE = 0.3


@dataclass
class PlacedFrame:
    """One frame's prediction on the geometry grid and where it was taken."""

    elevation: np.ndarray  # [164, 64] cm (the elevation of the dataset: up from y = REF_PLANE_Y)
    uncertainty: np.ndarray  # [164, 64] cm
    record: dict  # its INS record
    R_l2c: np.ndarray  # the rig's LiDAR/INS -> left camera rotation and translation
    T_l2c: np.ndarray

    @property
    def R_vert2cam(self) -> np.ndarray:
        return ins_pose(self.record, self.R_l2c)[2]


@dataclass
class Carried:
    """A later frame's shape read on a frame's grid (NaN where it does not see the cell)."""

    shape: np.ndarray  # [164, 64] cm
    uncertainty: np.ndarray  # [164, 64] cm
    z: np.ndarray  # [164, 64] m, the cell's distance ahead of the later frame's camera

    @property
    def seen(self) -> np.ndarray:
        return np.isfinite(self.shape)


@dataclass
class FusedFrame:
    elevation: np.ndarray  # [164, 64] cm
    uncertainty: np.ndarray  # [164, 64] cm
    later: list[dict] = field(default_factory=list)  # per later frame taken: its time and shared cells


def bilinear(a: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """``a`` [R, C] read at fractional (row, col) positions of its cell centres; NaN outside."""
    r0, c0 = np.floor(rows).astype(np.int64), np.floor(cols).astype(np.int64)
    inside = (r0 >= 0) & (c0 >= 0) & (r0 + 1 < a.shape[0]) & (c0 + 1 < a.shape[1])
    r0, c0 = np.clip(r0, 0, a.shape[0] - 2), np.clip(c0, 0, a.shape[1] - 2)
    fr, fc = rows - r0, cols - c0
    v = ((a[r0, c0] * (1 - fc) + a[r0, c0 + 1] * fc) * (1 - fr)
         + (a[r0 + 1, c0] * (1 - fc) + a[r0 + 1, c0 + 1] * fc) * fr)
    return np.where(inside, v, np.nan)


def carry(frame: PlacedFrame, later: PlacedFrame, later_shape: np.ndarray) -> Carried:
    """``later_shape`` ([164, 64] cm, the later frame's) read where ``frame``'s cells' road
    points lie in the later frame's vertical frame."""
    g = GEOMETRY_GRID
    x, z = g.centres()
    p = np.stack([x, elevation_to_y(frame.elevation.astype(np.float64)), z], -1).reshape(-1, 3)
    R, T = frame_relative_pose(frame.record, later.record, frame.R_l2c, frame.T_l2c)  # cam -> later cam
    q = ((p @ frame.R_vert2cam.T) @ R.T + T) @ later.R_vert2cam  # -> the later frame's vertical frame
    rows = (g.z_max - q[:, 2]) / g.cell - 0.5
    cols = (q[:, 0] - g.x_min) / g.cell - 0.5
    shape = bilinear(later_shape, rows, cols).reshape(g.shape)
    unc = bilinear(later.uncertainty.astype(np.float64), rows, cols).reshape(g.shape)
    return Carried(shape, unc, q[:, 2].reshape(g.shape))


def level(carried: Carried, own_shape: np.ndarray, w_own: np.ndarray, w_carried: np.ndarray) -> np.ndarray:
    """The carried shape less the least-squares plane of its difference from ``own_shape``
    over the cells both see, each weighted by w_own w_carried / (w_own + w_carried): the
    uncertainty weights w0, without the distance factor, which would put the plane's weight
    on the few rows of the overlap nearest the frame (measured on the tuning split: 0.2281 cm
    against 0.2291 with it, 0.2335 with equal weights)."""
    x, z = GEOMETRY_GRID.centres()
    seen = carried.seen
    w = (w_own * w_carried / (w_own + w_carried))[seen]
    coef = levelling_plane((carried.shape - own_shape)[seen], w, x[seen], z[seen])
    return carried.shape - plane_at(coef, x, z)


def fuse_later_frames(frames: list[PlacedFrame], later: int, power: float = DISTANCE_POWER,
                      sigma_floor: float = SIGMA_FLOOR_CM, times: list[str] | None = None) -> list[FusedFrame]:
    """Each of a drive's ``frames`` (in time order) fused with up to ``later`` frames after it."""
    if later < 0:
        raise ValueError(f"later frames: a count of 0 or more, got {later}")
    _, z = GEOMETRY_GRID.centres()
    shapes = [relief(f.elevation, np.isfinite(f.elevation)) for f in frames]
    out = []
    for i, f in enumerate(frames):
        own = shapes[i]
        u_own = 1.0 / (f.uncertainty.astype(np.float64) ** 2 + sigma_floor ** 2)  # the uncertainty weights w0
        w_own = distance_factor(z, power) * u_own
        num, den = w_own * own, w_own.copy()
        var = w_own ** 2 * f.uncertainty.astype(np.float64) ** 2
        taken = []
        for j in range(i + 1, min(i + 1 + later, len(frames))):
            c = carry(f, frames[j], shapes[j])
            seen = c.seen & np.isfinite(c.uncertainty) & np.isfinite(own)
            if seen.sum() < MIN_SHARED_CELLS:
                continue
            c = Carried(np.where(seen, c.shape, np.nan), c.uncertainty, c.z)
            u = np.where(seen, 1.0 / (np.nan_to_num(c.uncertainty) ** 2 + sigma_floor ** 2), 0.0)
            w = distance_factor(c.z, power) * u
            shape = np.nan_to_num(level(c, own, u_own, u))
            num += w * shape
            den += w
            var += w ** 2 * np.nan_to_num(c.uncertainty) ** 2
            taken.append({"time": times[j] if times else j, "shared_cells": int(seen.sum())})
        fused = f.elevation.astype(np.float64) - own + num / den if taken else f.elevation.astype(np.float64)
        own_var = f.uncertainty.astype(np.float64) ** 2
        unc = np.sqrt(PLANE_VARIANCE_SHARE * own_var + (1 - PLANE_VARIANCE_SHARE) * var / den ** 2)
        out.append(FusedFrame(np.where(np.isfinite(own), fused, f.elevation).astype(np.float32),
                              np.where(np.isfinite(own), unc, f.uncertainty).astype(np.float32), taken))
    return out

"""Where a frame lies on the map: its vertical frame placed in local ENU by its INS record.

The chain (docs/formulas.md): a vertical-frame point p goes to the camera by R_vert2cam p,
to the LiDAR/INS frame by R_l2c^T (p_cam - T_l2c), to ENU by R_cur2enu p_ins + enu(record),
with enu(record) = lla_to_enu of the record's position from the map's origin (altitudes in
the record are in mm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..frames import ins_pose, lla_to_enu


def apply_rotation(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """M p for points [..., 3], written out: a [N, 3] x [3, 3] BLAS call is slow on a busy machine."""
    return p[..., 0, None] * M[:, 0] + p[..., 1, None] * M[:, 1] + p[..., 2, None] * M[:, 2]


@dataclass
class FramePlacement:
    """Where one frame's vertical frame lies: p_enu = A p_vert + t (m), from its INS record."""

    A: np.ndarray  # [3, 3] vertical frame -> ENU
    t: np.ndarray  # [3] the vertical frame's origin (the left camera) in ENU, m from the map origin
    R_vert2cam: np.ndarray
    pitch: float
    roll: float

    @classmethod
    def of(cls, record: dict, R_l2c, T_l2c, origin_lla) -> "FramePlacement":
        pitch, roll, R_vert2cam, R_cur2enu = ins_pose(record, R_l2c)
        enu = lla_to_enu(record["lon"], record["lat"], record["alt"] / 1000.0, *origin_lla)
        M = R_cur2enu @ np.asarray(R_l2c).T  # camera -> ENU
        return cls(M @ R_vert2cam, enu - M @ np.asarray(T_l2c, float).reshape(3), R_vert2cam, pitch, roll)

    def to_enu(self, p_vert: np.ndarray) -> np.ndarray:
        return apply_rotation(self.A, p_vert) + self.t


def camera_poses(grid, drive, rows: list[dict]) -> list[dict]:
    """Per frame of ``drive`` (a ``data.drive.Drive``) that ``rows`` covers: the left camera's
    centre and camera -> map rotation (OpenCV axes) in the frame of ``grid`` (a ``MapGrid``)."""
    out = []
    for frame, row in zip(drive.frames, rows):
        pl = FramePlacement.of(frame.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
        R_cam2map = grid.R_enu2map @ pl.A @ pl.R_vert2cam.T
        out.append({"time": frame.time, "position": grid.to_map(pl.t).tolist(), "R_cam2map": R_cam2map.tolist()})
    return out

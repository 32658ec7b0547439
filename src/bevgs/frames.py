"""Frames, grids and cameras: the one definition every part of bevgs derives from.

Conventions (RSRD / RoadBEV, see docs/frames.md):

* Camera frame: x right, y down, z forward, metres. Pinhole K, rectified images,
  OpenCV pixel convention (pixel centres at integer coordinates).
* Vertical frame: same origin as the left camera, pitch and roll removed (no yaw
  change): x right, y down, z forward. The reference road plane is y = 1.1 m.
  Elevation h (cm, positive up) of a point is ``110 - 100 * y``.
* Region of interest (ROI) in the vertical frame: x in [-1.00, 0.92] m, z in
  [2.16, 7.08] m, 3 cm cells -> elevation maps of shape [164, 64] (rows = z,
  cols = x). Row 0 is the FAR edge.

Rotations are the ordinary right-handed ones. All functions here are NumPy,
float64; the models convert what they need to torch once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# --------------------------------------------------------------------------- ROI

#: Lateral extent of the ROI in the vertical frame (m).
ROI_X = (-1.00, 0.92)
#: Longitudinal extent of the ROI in the vertical frame (m).
ROI_Z = (2.16, 7.08)
#: Geometry grid cell size (m).
CELL = 0.03
#: Height of the camera above the reference road plane (m): the plane y = 1.1.
REF_PLANE_Y = 1.1
#: Elevations outside this open interval (cm) are not valid labels.
ELEVATION_RANGE_CM = (-20.0, 20.0)
#: Vertical span of the geometry voxel anchors (m, vertical-frame y).
ANCHOR_Y_RANGE = (0.9, 1.3)


def elevation_to_y(h_cm):
    """Elevation (cm, up) -> vertical-frame y (m, down)."""
    return (100.0 * REF_PLANE_Y - h_cm) / 100.0


def y_to_elevation(y):
    """Vertical-frame y (m, down) -> elevation (cm, up)."""
    return 100.0 * REF_PLANE_Y - 100.0 * y


@dataclass(frozen=True)
class Grid:
    """A regular BEV grid over the ROI. Row 0 is the far edge (largest z).

    ``refined(f)`` gives the grid with ``f`` times more cells per axis over the
    same area (texture grid: 4x, Gaussian grid: 8x the geometry grid).
    """

    x_min: float
    z_min: float
    cell: float
    nx: int  # columns (x)
    nz: int  # rows (z)

    @property
    def shape(self) -> tuple[int, int]:
        """Array shape (rows, cols) = (nz, nx)."""
        return (self.nz, self.nx)

    @property
    def x_max(self) -> float:
        return self.x_min + self.nx * self.cell

    @property
    def z_max(self) -> float:
        return self.z_min + self.nz * self.cell

    def refined(self, factor: int) -> "Grid":
        return Grid(self.x_min, self.z_min, self.cell / factor, self.nx * factor, self.nz * factor)

    def scaled(self, factor: float) -> "Grid":
        """The same cells in a world ``factor`` times larger about the camera."""
        return Grid(self.x_min * factor, self.z_min * factor, self.cell * factor, self.nx, self.nz)

    def x_centres(self) -> np.ndarray:
        """[nx] cell-centre x (m), column 0 leftmost."""
        return self.x_min + (np.arange(self.nx) + 0.5) * self.cell

    def z_centres(self) -> np.ndarray:
        """[nz] cell-centre z (m), row 0 farthest."""
        return self.z_max - (np.arange(self.nz) + 0.5) * self.cell

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x [nz, nx], z [nz, nx]) cell centres in the vertical frame."""
        z, x = np.meshgrid(self.z_centres(), self.x_centres(), indexing="ij")
        return x, z

    def cell_index(self, x, z):
        """(row, col, inside) of points; ``inside`` says the point lies in the grid.

        This is the binning of docs/rsrd_layout.md: col = floor((x - x_min) / cell),
        row = nz - 1 - floor((z - z_min) / cell).
        """
        x = np.asarray(x, dtype=np.float64)
        z = np.asarray(z, dtype=np.float64)
        col = np.floor((x - self.x_min) / self.cell).astype(np.int64)
        row = self.nz - 1 - np.floor((z - self.z_min) / self.cell).astype(np.int64)
        inside = (col >= 0) & (col < self.nx) & (row >= 0) & (row < self.nz)
        return row, col, inside


#: The geometry grid: 164 x 64 cells of 3 cm.
GEOMETRY_GRID = Grid(ROI_X[0], ROI_Z[0], CELL, round((ROI_X[1] - ROI_X[0]) / CELL),
                     round((ROI_Z[1] - ROI_Z[0]) / CELL))
assert GEOMETRY_GRID.shape == (164, 64)


def anchor_ys(n: int) -> np.ndarray:
    """[n] vertical-frame y (m) of the voxel anchor centres, top (small y) first."""
    lo, hi = ANCHOR_Y_RANGE
    return lo + (np.arange(n) + 0.5) * (hi - lo) / n


def valid_elevation_mask(ele_gt, ele_mask):
    """Cells used for the loss and the metrics: mask and -20 < h < 20 cm."""
    lo, hi = ELEVATION_RANGE_CM
    return ele_mask & (ele_gt > lo) & (ele_gt < hi)


# ---------------------------------------------------------------------- cameras


def scale_intrinsics(K: np.ndarray, s: float) -> np.ndarray:
    """K for an image resized by factor ``s`` (OpenCV convention, centres at integers).

    A pixel edge-to-edge resize maps u -> (u + 0.5) s - 0.5, so the principal point
    moves by the half-pixel shift as well as the scale. Cropping the top rows of
    an image (as RSRD does) leaves K unchanged.
    """
    K = np.array(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] *= s
    out[1, 1] *= s
    out[0, 1] *= s
    out[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    return out


def project(K: np.ndarray, points_cam: np.ndarray):
    """Pinhole projection of camera-frame points [..., 3] -> (uv [..., 2] px, depth [...])."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * p[..., 0] / z + K[0, 1] * p[..., 1] / z + K[0, 2]
        v = K[1, 1] * p[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1), z


def backproject(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Pixel coordinates [..., 2] -> camera-frame ray directions [..., 3] with z = 1."""
    uv = np.asarray(uv, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def rigid(R: np.ndarray, T=None) -> np.ndarray:
    """4x4 matrix of ``p -> R p + T``."""
    M = np.eye(4)
    M[:3, :3] = R
    if T is not None:
        M[:3, 3] = np.asarray(T).reshape(3)
    return M


def transform(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to points [..., 3]."""
    p = np.asarray(points, dtype=np.float64)
    return p @ M[:3, :3].T + M[:3, 3]


@dataclass
class StereoCamera:
    """The cameras of one RSRD frame, as seen from its vertical frame.

    ``K`` is for the image as the user holds it (cropped/scaled), ``baseline`` in
    metres; the right camera is the left one shifted by +baseline along camera x.
    """

    K: np.ndarray  # [3, 3]
    R_vert2cam: np.ndarray  # [3, 3]
    baseline: float  # m
    width: int
    height: int

    def viewmat_left(self) -> np.ndarray:
        """[4, 4] vertical frame -> left camera (world-to-camera)."""
        return rigid(self.R_vert2cam)

    def viewmat_right(self) -> np.ndarray:
        """[4, 4] vertical frame -> right camera."""
        return rigid(np.eye(3), [-self.baseline, 0.0, 0.0]) @ self.viewmat_left()

    def viewmat_other(self, R_rel: np.ndarray, T_rel: np.ndarray) -> np.ndarray:
        """[4, 4] vertical frame -> another camera, given the pose that maps a point in
        this left camera frame to that camera frame (``p' = R_rel p + T_rel``)."""
        return rigid(R_rel, T_rel) @ self.viewmat_left()

    def project_vertical(self, points_vert: np.ndarray, right: bool = False):
        """Project vertical-frame points [..., 3] -> (uv [..., 2], depth [...])."""
        V = self.viewmat_right() if right else self.viewmat_left()
        return project(self.K, transform(V, points_vert))


# -------------------------------------------------------------------- rotations


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: R_l2c of a level car (its up axis the vertical) seen from the vertical frame, as
#: ``R_vert2cam @ LEVEL_CAR_FROM_VERTICAL``: the car-plane prior of a frame without a
#: calibration is then the reference plane.
LEVEL_CAR_FROM_VERTICAL = rot_x(np.pi / 2)

HALF_PI = 1.5708  # RSRD's value in "pitch = a - 1.5708"; kept so GT built from RSRD matches
#: RSRD's degree -> radian factor (docs/formulas.md). Used in both directions, so
#: records written by bevgs round-trip exactly.
RSRD_DEG2RAD = 0.017453


# ------------------------------------------------------- INS record -> camera pose


def ins_radians(yaw_deg: float, pitch_deg: float, roll_deg: float):
    """INS angles (deg) -> radians as RSRD converts them; yaw in [pi, 2pi] is shifted by -2pi."""
    yaw = yaw_deg * RSRD_DEG2RAD
    if np.pi <= yaw <= 2 * np.pi:
        yaw -= 2 * np.pi
    return yaw, pitch_deg * RSRD_DEG2RAD, roll_deg * RSRD_DEG2RAD


def ins_rotation(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """R_cur2enu = Rz(yaw) Rx(pitch) Ry(roll): LiDAR/INS frame -> local ENU."""
    yaw, pitch, roll = ins_radians(yaw_deg, pitch_deg, roll_deg)
    return rot_z(yaw) @ rot_x(pitch) @ rot_y(roll)


def camera_pitch_roll(R_l2c: np.ndarray, R_cur2enu: np.ndarray) -> tuple[float, float]:
    """Camera pitch and roll (rad) from the calibration and the INS attitude.

    M = R_l2c inv(R_cur2enu) = Rx(a) Ry(b) Rz(c); pitch = a - 1.5708, roll = b.
    Positive pitch tilts the camera down towards the road.
    """
    M = R_l2c @ np.linalg.inv(R_cur2enu)
    b = np.arcsin(np.clip(M[0, 2], -1.0, 1.0))
    a = np.arctan2(-M[1, 2], M[2, 2])
    return float(a - HALF_PI), float(b)


def cam2vert(pitch: float, roll: float) -> np.ndarray:
    """R_cam2vert = Rx(pitch)^T Rz(roll)^T."""
    return rot_x(pitch).T @ rot_z(roll).T


def vert2cam(pitch: float, roll: float) -> np.ndarray:
    """R_vert2cam = inv(R_cam2vert) = Rz(roll) Rx(pitch)."""
    return rot_z(roll) @ rot_x(pitch)


def ins_pose(record: dict, R_l2c: np.ndarray):
    """(pitch, roll, R_vert2cam, R_cur2enu) of one INS record (docs/formulas.md)."""
    R_cur2enu = ins_rotation(record["yaw"], record["pitch"], record["roll"])
    pitch, roll = camera_pitch_roll(R_l2c, R_cur2enu)
    return pitch, roll, vert2cam(pitch, roll), R_cur2enu


def decompose_zxy(R: np.ndarray) -> tuple[float, float, float]:
    """(z, x, y) angles (rad) with R = Rz(z) Rx(x) Ry(y); the inverse of ``ins_rotation``."""
    x = np.arcsin(np.clip(R[2, 1], -1.0, 1.0))
    y = np.arctan2(-R[2, 0], R[2, 2])
    z = np.arctan2(-R[0, 1], R[1, 1])
    return float(z), float(x), float(y)


def decompose_xyz(R: np.ndarray) -> tuple[float, float, float]:
    """(a, b, c) angles (rad) with R = Rx(a) Ry(b) Rz(c), b in [-pi/2, pi/2]: the
    decomposition of ``camera_pitch_roll`` (pitch = a - 1.5708, roll = b, heading c)."""
    b = np.arcsin(np.clip(R[0, 2], -1.0, 1.0))
    a = np.arctan2(-R[1, 2], R[2, 2])
    c = np.arctan2(-R[0, 1], R[0, 0])
    return float(a), float(b), float(c)


def ins_angles_for_camera(pitch: float, roll: float, heading: float, R_l2c: np.ndarray):
    """INS (yaw, pitch, roll) in degrees for which ``camera_pitch_roll`` returns
    (pitch, roll); ``heading`` (rad) is the free third angle c of M = Rx(a) Ry(b) Rz(c).

    Used by the synthetic generator to write INS records like RSRD's.
    """
    M = rot_x(pitch + HALF_PI) @ rot_y(roll) @ rot_z(heading)
    return ins_angles(M.T @ R_l2c)  # M = R_l2c R_cur2enu^T


def ins_angles(R_cur2enu: np.ndarray) -> tuple[float, float, float]:
    """INS record angles (yaw, pitch, roll) in degrees of an attitude R_cur2enu
    (LiDAR/INS frame -> ENU): the inverse of ``ins_rotation``, yaw in [0, 2 pi) rad."""
    z, x, y = decompose_zxy(R_cur2enu)
    yaw_deg = (z / RSRD_DEG2RAD) % (2 * np.pi / RSRD_DEG2RAD)
    return float(yaw_deg), float(x / RSRD_DEG2RAD), float(y / RSRD_DEG2RAD)


def camera_from_enu(record: dict, R_l2c: np.ndarray) -> np.ndarray:
    """M = R_l2c R_cur2enu^T: rotation ENU -> camera of one INS record."""
    return R_l2c @ ins_rotation(record["yaw"], record["pitch"], record["roll"]).T


# ------------------------------------------------------------------ LLA <-> ENU

WGS84_A = 6378137.0
WGS84_B = 6356752.3142


def _earth_radius(lat_rad, alt_m):
    return WGS84_A * (1.0 - (WGS84_A - WGS84_B) / WGS84_A * np.sin(lat_rad) ** 2) + alt_m


def lla_to_enu(lon, lat, alt, lon_ref, lat_ref, alt_ref) -> np.ndarray:
    """ENU offset (m) of a point from a reference point (docs/formulas.md).

    lon/lat in degrees, alt in metres. Ec is evaluated at the current point.
    """
    lat_r = np.deg2rad(lat)
    Ec = _earth_radius(lat_r, alt)
    e = np.deg2rad(lon - lon_ref) * Ec * np.cos(lat_r)
    n = np.deg2rad(lat - lat_ref) * Ec
    u = alt - alt_ref
    return np.array([e, n, u], dtype=np.float64)


def enu_to_lla(enu, lon_ref, lat_ref, alt_ref, iterations: int = 8):
    """Inverse of ``lla_to_enu``: (lon, lat, alt) of the point at ``enu`` from the reference.

    Ec depends on the unknown latitude, so it is solved by fixed-point iteration;
    it converges to machine precision in a few steps (Ec varies by ~1e-7 per metre).
    """
    e, n, u = (float(v) for v in enu)
    alt = alt_ref + u
    lat = lat_ref
    for _ in range(iterations):
        lat = lat_ref + np.rad2deg(n / _earth_radius(np.deg2rad(lat), alt))
    lat_r = np.deg2rad(lat)
    lon = lon_ref + np.rad2deg(e / (_earth_radius(lat_r, alt) * np.cos(lat_r)))
    return float(lon), float(lat), float(alt)


def relative_pose(R_l2c, T_l2c, R_ref2enu, R_cur2enu, enu_offset):
    """Pose of the current camera in the reference camera frame: p_ref = R p_cur + T.

    R = R_l2c R_ref2enu^T R_cur2enu R_l2c^-1,
    T = T_l2c - R T_l2c + R_l2c R_ref2enu^T enu_offset,
    with ``enu_offset`` the ENU position of the current INS origin minus the reference's.
    """
    T_l2c = np.asarray(T_l2c, dtype=np.float64).reshape(3)
    R = R_l2c @ R_ref2enu.T @ R_cur2enu @ np.linalg.inv(R_l2c)
    T = T_l2c - R @ T_l2c + R_l2c @ R_ref2enu.T @ np.asarray(enu_offset, dtype=np.float64)
    return R, T


def record_enu_offset(cur: dict, ref: dict) -> np.ndarray:
    """ENU offset (m) of an INS record from a reference record (alt stored in mm)."""
    return lla_to_enu(cur["lon"], cur["lat"], cur["alt"] / 1000.0,
                      ref["lon"], ref["lat"], ref["alt"] / 1000.0)


def frame_relative_pose(cur: dict, ref: dict, R_l2c, T_l2c):
    """(R, T) mapping a point in ``cur``'s camera frame into ``ref``'s camera frame."""
    R_cur = ins_rotation(cur["yaw"], cur["pitch"], cur["roll"])
    R_ref = ins_rotation(ref["yaw"], ref["pitch"], ref["roll"])
    return relative_pose(R_l2c, T_l2c, R_ref, R_cur, record_enu_offset(cur, ref))

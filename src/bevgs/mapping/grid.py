"""The drive's map grid (``MapGrid``) and its planning from the INS records (``plan_grid``).

The map frame is ENU turned about Up so that its y axis points along the drive
(``align="drive"``) or north (``align="north"``): x right (across), y forward (along), z up;
rows run along y with **row 0 the far end** (largest y), as in the frame maps, and columns
along x. Its cells are a ``frames.Grid`` with the map's y in the place of the vertical
frame's z (forward in both), so a map cell is binned as a frame's cell is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..data.drive import Drive, DriveError, frame_source
from ..data.ins import record_origin
from ..frames import CELL, GEOMETRY_GRID, REF_PLANE_Y, Grid
from .placement import FramePlacement, apply_rotation

#: Margin (m) around the planned extent of the drive's frames.
MARGIN_M = 0.5
#: Largest map accepted by default (cells): about ``BYTES_PER_CELL`` each in memory.
MAX_CELLS = 60_000_000
#: A map of more cells than this that is also over ``SPARSE_FACTOR`` times larger than its
#: frames' ROIs together is refused unless --max-cells is given (a GNSS jump far away).
SPARSE_MIN_CELLS = 2_000_000
SPARSE_FACTOR = 50
#: Bytes the map's sums take per cell (``fusion.MapAccumulator``: 112 without GT, 192 with
#: it) and about as much again while the result is made.
BYTES_PER_CELL = 390


@dataclass(frozen=True)
class MapGrid:
    """The drive's map: ``CELL`` cells in the map frame (ENU turned by ``heading`` about Up).

    ``heading`` (rad, from East towards North) is the direction of the map's +y axis
    (forward); +x is 90 deg clockwise from it (right). Rows run along y, row 0 at
    ``y_max`` (the far end); columns along x from ``x_min``.
    """

    origin_lla: tuple[float, float, float]  # lon, lat (deg), alt (m, as the INS gives it)
    heading: float
    x_min: float
    y_max: float
    cell: float
    rows: int
    cols: int

    @property
    def cells(self) -> Grid:
        """The map's cells as a ``frames.Grid``: its x the map's x, its z the map's y."""
        return Grid(self.x_min, self.y_max - self.rows * self.cell, self.cell, self.cols, self.rows)

    @property
    def shape(self) -> tuple[int, int]:
        return self.cells.shape

    @property
    def R_enu2map(self) -> np.ndarray:
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([[s, -c, 0.0], [c, s, 0.0], [0.0, 0.0, 1.0]])  # rows: right, forward, up

    def to_map(self, p_enu: np.ndarray) -> np.ndarray:
        return apply_rotation(self.R_enu2map, p_enu)

    def cell_index(self, p_map: np.ndarray):
        """(flat index [...], inside [...]) of map-frame points [..., 3]."""
        row, col, inside = self.cells.cell_index(p_map[..., 0], p_map[..., 1])
        return row * self.cols + col, inside

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x [cols], y [rows]) cell centres in the map frame (m), y from the far end."""
        cells = self.cells
        return cells.x_centres(), cells.z_centres()

    def to_dict(self) -> dict:
        lon, lat, alt = self.origin_lla
        cells = self.cells
        return {"origin": {"lon_deg": lon, "lat_deg": lat, "alt_m": alt},
                "frame": "map frame = local ENU at the origin (frames.lla_to_enu) turned about Up by heading: "
                         "x right, y forward (heading), z up (m)",
                "heading_deg_from_east": math.degrees(self.heading), "cell_m": self.cell,
                "shape": [self.rows, self.cols], "x_range_m": [self.x_min, cells.x_max],
                "y_range_m": [cells.z_min, self.y_max],
                "rows": "row 0 is the far end (largest y)"}


def roi_corners(camera_height: float) -> np.ndarray:
    """[4, 3] vertical-frame corners of the ROI on the reference plane, in real metres."""
    g, s = GEOMETRY_GRID, camera_height / REF_PLANE_Y
    return np.array([[x * s, camera_height, z * s] for x in (g.x_min, g.x_max) for z in (g.z_min, g.z_max)])


def _drive_heading(placements: list[FramePlacement], align: str) -> float:
    """The map's heading: north (pi / 2), or with ``align="drive"`` the frames' mean forward
    direction and, over a drive longer than the ROI, the principal axis of the camera
    positions, pointing the way the car drove."""
    fwd = np.zeros(2)
    for pl in placements:
        d = pl.A[:2, 2]  # the vertical frame's forward (z) axis in ENU, horizontal part
        fwd += d / max(np.linalg.norm(d), 1e-9)
    fwd /= len(placements)
    heading = math.pi / 2
    if align == "drive" and np.linalg.norm(fwd) > 0.5:  # a loop has no one direction: north-up then
        heading = math.atan2(fwd[1], fwd[0])
        # Over a long drive the path's own direction is what keeps the map narrow (a camera
        # mounted 1 deg off the car's axis would widen a 1 km map by 17 m).
        c = np.array([pl.t[:2] for pl in placements])
        if np.linalg.norm(c[-1] - c[0]) > GEOMETRY_GRID.z_max:
            axis = np.linalg.svd(c - c.mean(0), full_matrices=False)[2][0]
            axis = axis if axis @ (c[-1] - c[0]) > 0 else -axis
            heading = math.atan2(axis[1], axis[0])
    return heading


def _refuse_large(drive: Drive, placements: list[FramePlacement], rows: int, cols: int, roi_cells: float,
                  max_cells: int | None) -> None:
    """Refuse a map of more than ``max_cells`` (default ``MAX_CELLS``) cells, or (without
    ``max_cells``) a sparse one; the message names the two frames of the longest step."""
    cells = rows * cols
    sparse = (max_cells is None and cells > SPARSE_MIN_CELLS
              and cells > SPARSE_FACTOR * len(drive.frames) * roi_cells)
    limit = MAX_CELLS if max_cells is None else max_cells
    if not (cells > limit or sparse):
        return
    step = ""
    if len(placements) > 1:
        c = np.array([pl.t[:2] for pl in placements])
        k = int(np.argmax(np.linalg.norm(np.diff(c, axis=0), axis=1)))
        step = (f"; the longest step is {float(np.linalg.norm(c[k + 1] - c[k])):.1f} m, between "
                f"{frame_source(drive, drive.frames[k])} and {frame_source(drive, drive.frames[k + 1])}")
    why = (f"more than --max-cells {limit}" if cells > limit else
           f"over {SPARSE_FACTOR} times the {len(drive.frames) * roi_cells / 1e6:.2f}M cells its "
           f"{len(drive.frames)} frames can cover (frames far apart)")
    raise DriveError(f"the drive's map would be {rows} x {cols} cells ({cells / 1e6:.1f}M, about "
                     f"{cells * BYTES_PER_CELL / 2 ** 30:.1f} GiB), {why}{step}: map it in parts (--start/--end), "
                     "use --align drive for a straight drive, or give --max-cells to accept it")


def plan_grid(drive: Drive, align: str = "drive", max_cells: int | None = None) -> MapGrid:
    """The map covering every frame's ROI, from the INS records alone (no image is read).

    Refused before anything map-sized is allocated: a map of more than ``max_cells`` cells
    (default ``MAX_CELLS``) and, unless ``max_cells`` is given, a map of more than
    ``SPARSE_MIN_CELLS`` cells that is over ``SPARSE_FACTOR`` times larger than all its frames'
    ROIs together (frames far apart: a GNSS jump). The message names the two frames of the
    longest step."""
    if align not in ("drive", "north"):
        raise DriveError(f"unknown --align {align!r}; expected 'drive' or 'north'")
    origin = record_origin(drive.frames[0].record)
    corners = roi_corners(drive.camera.camera_height)
    placements = [FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, origin) for f in drive.frames]
    heading = _drive_heading(placements, align)
    q = MapGrid(origin, heading, 0.0, 0.0, CELL, 1, 1).to_map(np.concatenate([pl.to_enu(corners)
                                                                            for pl in placements]))
    x_min = math.floor((q[:, 0].min() - MARGIN_M) / CELL) * CELL
    y_max = math.ceil((q[:, 1].max() + MARGIN_M) / CELL) * CELL
    cols = int(math.ceil((q[:, 0].max() + MARGIN_M - x_min) / CELL))
    rows = int(math.ceil((y_max - q[:, 1].min() + MARGIN_M) / CELL))
    roi_cells = float(np.ptp(corners[:, 0]) * np.ptp(corners[:, 2])) / CELL ** 2
    _refuse_large(drive, placements, rows, cols, roi_cells, max_cells)  # before anything map-sized is allocated
    return MapGrid(origin, heading, x_min, y_max, CELL, rows, cols)

"""Ground truth from LiDAR point clouds (docs/rsrd_layout.md, vectorised).

Points go LiDAR -> camera (calibration R, T) -> vertical frame (R_cam2vert from the
INS record); points with y in [0.5, 1.5] inside the ROI are binned into the
[164, 64] grid; a cell's elevation is 110 - mean(100 y), its mask is count > 0.
Counts are int64 (RoadBEV's int8 counter overflows past 127 points).

A frame whose point cloud, calibration or INS record cannot be used, or whose points
leave no cell of the ROI with a value, gets no GT file: it is skipped and listed with
the reason (``stats["skipped"]``), never written as an empty map.
"""

from __future__ import annotations

import numpy as np

from ..frames import GEOMETRY_GRID, cam2vert, ins_pose, y_to_elevation
from ..fileio import atomic_save_pickle
from ..validate import InputError, camera_attitude
from .pcd import read_pcd
from . import safe_paths as SP
from .rsrd import SPLITS, DatasetError, RSRDLayout, load_calibration, load_index

POINT_Y_RANGE = (0.5, 1.5)  # m, vertical-frame y of points kept as road


def points_to_vertical(points_lidar: np.ndarray, R_l2c, T_l2c, pitch: float, roll: float) -> np.ndarray:
    p_cam = points_lidar @ np.asarray(R_l2c).T + np.asarray(T_l2c).reshape(1, 3)
    return p_cam @ cam2vert(pitch, roll).T


def bin_elevation(points_vert: np.ndarray, grid=GEOMETRY_GRID):
    """(ele_gt float32 [nz, nx] cm (0 where empty), ele_mask bool, counts int64)."""
    x, y, z = points_vert[:, 0], points_vert[:, 1], points_vert[:, 2]
    row, col, inside = grid.cell_index(x, z)
    keep = inside & (y >= POINT_Y_RANGE[0]) & (y <= POINT_Y_RANGE[1])
    flat = row[keep] * grid.nx + col[keep]
    n = grid.nz * grid.nx
    counts = np.bincount(flat, minlength=n).astype(np.int64)
    sums = np.bincount(flat, weights=y[keep], minlength=n)
    mask = counts > 0
    ele = np.zeros(n, dtype=np.float64)
    ele[mask] = y_to_elevation(sums[mask] / counts[mask])
    return ele.reshape(grid.shape).astype(np.float32), mask.reshape(grid.shape), counts.reshape(grid.shape)


def preprocess_dataset(root, splits=SPLITS, overwrite: bool = True, progress=None) -> dict:
    """Write ``preprocessed/<split>/<time>.pkl`` for every indexed frame with a usable point
    cloud; ``stats["skipped"]`` lists the frames that could not be used, with the reason."""
    layout = RSRDLayout(root=root)
    stats = {"written": 0, "missing_pcd": 0, "skipped": []}
    todo = []
    for split in splits:
        d = layout.filenames / split
        if not d.is_dir():
            continue
        for idx in layout.index_files(split):
            todo += [(split, rec, idx) for rec in load_index(idx)]
    if not todo:
        raise DatasetError(f"{layout.filenames}: no indexed frames found to preprocess")
    calibs = {}
    for i, (split, rec, idx) in enumerate(todo):
        # the record's time and sequence name the files read and written: ``load_index`` and the
        # layout check them as paths (``safe_paths``), so both stay inside the dataset root
        seq = SP.rsrd_sequence(rec["path"], f"{idx}: frame {rec['time']}", error=DatasetError)
        pcd = layout.pcd_path(split, seq, rec["time"])
        if not pcd.is_file():
            stats["missing_pcd"] += 1
            continue
        out = layout.gt_path(split, rec["time"])
        if out.exists() and not overwrite:
            continue
        try:
            date = rec["time"][:8]
            if date not in calibs:
                calibs[date] = load_calibration(layout.find_calibration(date, needed_by=rec["time"]))
            cal = calibs[date]
            pitch, roll, _, _ = ins_pose(rec, cal.R)
            camera_attitude(pitch, roll, f"frame {rec['time']}")
            ele, mask, _ = bin_elevation(points_to_vertical(read_pcd(pcd), cal.R, cal.T, pitch, roll))
            if not mask.any():
                raise InputError(f"{pcd}: none of its points falls in the ROI at road height (check the "
                                 "calibration R, T and the INS record); no GT written")
        except InputError as e:
            stats["skipped"].append(str(e))
            continue
        atomic_save_pickle(out, [ele, mask])
        stats["written"] += 1
        if progress:
            progress(i + 1, len(todo))
    return stats

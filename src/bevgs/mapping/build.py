"""The build loop: every frame of a drive through the model into the map, one at a time, with
its per-frame numbers (frames.csv), the mounts ``--track-plane`` gives each frame, and the
memory probes the summary reports.

The model itself is not run here: ``build_map`` is given ``reconstruct``, the model on one
frame (``bevgs.infer.drive.frame_maps`` bound to a model), so that this package needs no
model code.
"""

from __future__ import annotations

import csv
import math
import resource
import time as _time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ..data.drive import Drive
from ..frames import GEOMETRY_GRID
from .fusion import DISTANCE_POWER, SIGMA_FLOOR_CM, SUPERSAMPLE, FusedMap, MapAccumulator
from .grid import MapGrid
from .placement import FramePlacement


def peak_rss_mb() -> float:
    """This process's peak resident memory (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    """This process's resident memory now (MiB; NaN where /proc cannot tell)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20
    except OSError:
        return float("nan")


class TrackMount(NamedTuple):
    """What ``--track-plane`` gives one frame of a drive map."""

    R_l2c: np.ndarray  # the mount turned by the tilt (the drive's, with nothing in reach)
    tilt_cm_per_m: float | None  # None: no other frame in reach
    offset_cm: float | None
    plane: object  # the TrackPlane (its sd: the fit's, or the priors' with nothing in reach)


def track_mounts(drive: Drive, causal: bool = False) -> list[TrackMount]:
    """Per frame: the mount turned by the tilt the drive's other poses show, that tilt in
    cm/m, the fitted offset in real cm (both None for a frame with no other in reach) and the
    fit itself (``bevgs.plane.track``; ``causal``: the earlier frames alone)."""
    import torch

    from ..plane.track import along_drive

    planes = along_drive([f.record for f in drive.frames], drive.R_l2c, drive.T_l2c, drive.camera.camera_height,
                         causal)
    R = torch.as_tensor(np.asarray(drive.R_l2c, dtype=np.float64))
    return [TrackMount(tp.mount(R).numpy(), tp.tilt_cm_per_m, tp.offset_cm, tp) if tp.usable
            else TrackMount(drive.R_l2c, None, None, tp) for tp in planes]


class FramesCsv:
    """frames.csv, one row per frame as it is fused (its header from the first row); nothing
    is written without a path."""

    def __init__(self, path: Path | None):
        self.fh = path.open("w", newline="") if path else None
        self.writer = None

    def write(self, row: dict) -> None:
        if self.fh is None:
            return
        if self.writer is None:
            self.writer = csv.DictWriter(self.fh, fieldnames=list(row))
            self.writer.writeheader()
        self.writer.writerow({k: ("" if v is None else (f"{v:.4f}" if isinstance(v, float) else v))
                              for k, v in row.items()})
        self.fh.flush()

    def close(self) -> None:
        if self.fh is not None:
            self.fh.close()


def frame_row(k: int, frame, grid: MapGrid, pl: FramePlacement, mount: TrackMount, maps, info: dict,
              dt_model: float, dt_fuse: float) -> dict:
    """The per-frame numbers of frames.csv: where the camera is on the map, its attitude, the
    cells it covered, its AAE, what the track plane gave it, what the views' plane did (where
    asked: measured, the mean shift, the views used, each one left out and why), the time and
    memory it took."""
    cam = grid.to_map(pl.t)
    return {"index": k, "time": frame.time, "x_m": float(cam[0]), "y_m": float(cam[1]), "z_m": float(cam[2]),
            "pitch_deg": math.degrees(pl.pitch), "roll_deg": math.degrees(pl.roll),
            "cells": info["cells"], "frame_aae_cm": info.get("frame_aae_cm"),
            "track_tilt_cm_per_m": mount.tilt_cm_per_m, "track_offset_cm": mount.offset_cm,
            "track_sd_cm": None if mount.plane is None else mount.plane.rms_sd(GEOMETRY_GRID.scaled(maps.scale)),
            "model_ms": 1000 * dt_model, "fuse_ms": 1000 * dt_fuse, "rss_mb": current_rss_mb(),
            **({} if maps.stereo is None else
               {"stereo_measured": maps.stereo["measured"],
                "stereo_shift_cm": (maps.stereo.get("plane_shift_cm") or {}).get("mean"),
                "stereo_sources_used": "+".join((maps.stereo.get("frame") or {}).get("sources_used", [])),
                "stereo_fallback": "; ".join(f"{k}: {v}" for k, v in
                                             ((maps.stereo.get("frame") or {}).get("fallback") or {}).items()),
                **_relief_columns(maps.stereo.get("relief"))})}


def _relief_columns(relief: dict | None) -> dict:
    """frames.csv's columns of the views' relief read-out (``--sweep-readout relief``): whether it
    was measured, and the mean change of shape it made (cm)."""
    if relief is None:
        return {}
    change = relief.get("shape_change_cm") or {}
    return {"relief_measured": relief["measured"], "relief_shape_change_cm": change.get("mean_abs")}


def build_map(drive: Drive, reconstruct, grid: MapGrid, frames_csv: Path | None = None,
              progress=None, sigma_floor: float = SIGMA_FLOOR_CM, supersample: int = SUPERSAMPLE,
              track_plane: str | None = None, distance_power: float = DISTANCE_POWER
              ) -> tuple[FusedMap, list[dict], dict]:
    """Stream every frame of ``drive`` through ``reconstruct`` into the map; with ``track_plane``
    ("drive": all other frames, "past": the earlier ones) each frame's car-plane prior is
    moved by the tilt and offset the drive's other poses show (``track_mounts``).

    ``reconstruct(frame, placement, with_gt, R_l2c, prior_offset_cm)`` -> (``FrameMaps``,
    seconds the model took): the model on one frame with that mount and prior offset.
    Returns (FusedMap, per-frame rows [dict], timings). Frames are read, reconstructed,
    fused and dropped one at a time; the rows are a few numbers per frame.
    """
    mounts = (track_mounts(drive, track_plane == "past") if track_plane
              else [TrackMount(drive.R_l2c, None, None, None)] * len(drive.frames))
    with_gt = any(f.gt is not None for f in drive.frames)
    acc = MapAccumulator(grid, sigma_floor, supersample, with_gt=with_gt, distance_power=distance_power)
    rows, t_model, t_fuse = [], 0.0, 0.0
    t0 = _time.perf_counter()
    out = FramesCsv(frames_csv)
    try:
        for k, frame in enumerate(drive.frames):
            pl = FramePlacement.of(frame.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
            maps, dt_model = reconstruct(frame, pl, with_gt, mounts[k].R_l2c, mounts[k].offset_cm)
            t = _time.perf_counter()
            info = acc.add(maps, pl)
            dt_fuse = _time.perf_counter() - t
            t_model += dt_model
            t_fuse += dt_fuse
            rows.append(frame_row(k, frame, grid, pl, mounts[k], maps, info, dt_model, dt_fuse))
            out.write(rows[-1])
            if progress:
                progress(k + 1, len(drive.frames), rows[-1])
    finally:
        out.close()
    wall = _time.perf_counter() - t0
    n = max(len(drive.frames), 1)
    timings = {"frames": len(drive.frames), "wall_s": wall, "per_frame_s": wall / n,
               "model_per_frame_s": t_model / n, "fuse_per_frame_s": t_fuse / n,
               "accumulator_mb": acc.nbytes() / 2 ** 20}
    return acc.result(), rows, timings

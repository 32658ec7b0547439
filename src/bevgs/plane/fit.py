"""The priors of ``PlaneConfig`` refitted on a dataset's own frames (``bevgs calibrate``).

The defaults were fitted to the synthetic generator's training frames; a rig whose
suspension pitches, bounces or rolls otherwise needs its own. ``fit_plane_config`` refits,
on the given frames of a split (its GT, calibration and INS records), what the
``PlaneConfig`` docstring marks *refitted*, as ``studies/lane_pitch.py`` and
``studies/track_plane.py`` fitted the defaults, in this order (each step reads the ones
before it):

1. ``pitch_prior_cm_per_m``: the sd over the frames of the z-tilt of the least-squares plane
   of GT - car plane over each frame's valid cells (``error_plane``);
2. ``track_sd_scale`` and ``track_sd_scale_past``: with the track planes of the whole split
   fitted with that prior, before and after each frame and before it alone, the moved car
   plane's error's least-squares plane on the frames with another frame in reach: the rms
   of its offset and slope along the path over the rms of ``TrackPlane.sd_map`` at scale 1
   without the roll;
3. ``roll_prior_cm_per_m``: the sd of that plane's slope across the road (before and after);
4. ``se_floor_cm_per_m``: on the frames (at most ``MAX_LANE_FRAMES`` of them) whose lane
   markings give a usable tilt (``bevgs.plane.lanes``), the floor at which the
   least-squares gain of the GT's tilt on the shrunk tilt is 1 (bisection; 0 where the
   shrunk tilt is not too large without one, ``MAX_SE_FLOOR_CM_PER_M`` where no floor
   makes it small enough).

A field is kept (``PlaneFit.kept`` says which and why) when too few frames measure it:
fewer than ``MIN_FRAMES`` with valid GT (or with another frame in reach), fewer than
``MIN_LANE_FRAMES`` with a usable lane tilt. The other fields (the offset prior, the
track points' noise and reach) are kept as they are.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
import torch

from ..config import Config, PlaneConfig
from ..data.manifest import nominal_camera_height
from ..data.rsrd import RSRDDataset, load_gt
from ..frames import GEOMETRY_GRID, ins_pose, valid_elevation_mask
from .car import CarPlane
from .lanes import LanePitch, lane_pitch
from .track import TrackPlane, track_planes

#: Fewest frames with valid GT (and, for the track's fields, with another frame in reach)
#: that refit a field, and fewest frames with a usable lane tilt that refit the SE floor.
MIN_FRAMES, MIN_LANE_FRAMES = 3, 5
#: Most frames whose lane markings are read (at the full crop's resolution; the slowest step),
#: spread evenly over the frames given.
MAX_LANE_FRAMES = 96
#: Largest SE floor (cm/m) the refit gives: with it a usable tilt is shrunk nearly to 0.
MAX_SE_FLOOR_CM_PER_M = 10.0


@dataclass
class PlaneFit:
    """A refitted ``config`` and what it was fitted on: ``frames`` with valid GT, of them
    ``track_frames`` / ``track_past_frames`` with another frame in reach and ``lane_frames``
    with a usable lane tilt; ``kept``: {field: why it was not refitted}."""

    config: PlaneConfig
    frames: int
    track_frames: int
    track_past_frames: int
    lane_frames: int
    kept: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"config": dataclasses.asdict(self.config), "frames": self.frames, "track_frames": self.track_frames,
                "track_past_frames": self.track_past_frames, "lane_frames": self.lane_frames, "kept": self.kept}


@dataclass
class _Frame:
    """One frame's GT against its car plane."""

    index: int
    gt: np.ndarray  # [164, 64] cm
    valid: np.ndarray  # [164, 64] bool
    base: np.ndarray  # [164, 64] cm, the car plane
    R_l2c: np.ndarray
    R_vert2cam: np.ndarray


def error_plane(err: np.ndarray, valid: np.ndarray) -> tuple[float, float, float]:
    """(offset cm at x = z = 0, slope across cm/m, slope along cm/m) of the least-squares
    plane of ``err`` [164, 64] over the ``valid`` cells."""
    gx, gz = GEOMETRY_GRID.centres()
    A = np.stack([np.ones(valid.sum()), gx[valid], gz[valid]], 1)
    a, across, along = np.linalg.lstsq(A, err[valid], rcond=None)[0]
    return float(a), float(across), float(along)


def _frames(ds: RSRDDataset, split: str, indices, height: float) -> list[_Frame]:
    out = []
    for i in indices:
        rec = ds.frames[i].record
        cal = ds.calibration(rec["time"])
        _, _, R_v2c, _ = ins_pose(rec, cal.R)
        gt, mask = load_gt(ds.layout.gt_path(split, rec["time"]))
        v = valid_elevation_mask(gt, mask)
        if v.sum() >= 3:
            base = CarPlane.from_calibration(cal.R, R_v2c, height).elevation_map()
            out.append(_Frame(i, gt, v, base, np.asarray(cal.R, dtype=np.float64), R_v2c))
    return out


def _sd_scale(frames: list[_Frame], planes: list[TrackPlane], height: float) -> tuple[float, list[float], int]:
    """(sd scale, slopes across, frames used) of the track planes against the GT (step 2)."""
    _, gz = GEOMETRY_GRID.centres()
    sds, errs, rolls = [], [], []
    for f in frames:
        tp = planes[f.index]
        if not tp.usable:
            continue
        turned = CarPlane.from_calibration(tp.mount(torch.as_tensor(f.R_l2c)).numpy(), f.R_vert2cam, height)
        moved = turned.elevation_map() + tp.offset_cm - f.gt
        a, across, along = error_plane(moved, f.valid)
        sds.append(tp.sd_map(scale=1.0, roll=0.0)[f.valid])
        errs.append(a + along * gz[f.valid])
        rolls.append(across)
    if not sds:
        return math.nan, rolls, 0
    sd, pe = np.concatenate(sds).astype(np.float64), np.concatenate(errs)
    return float(np.sqrt(np.mean(pe ** 2) / np.mean(sd ** 2))), rolls, len(rolls)


def se_floor(found: list[tuple[LanePitch, float]], plane: PlaneConfig) -> float:
    """The SE floor (cm/m) at which the least-squares gain of the GT's tilts on the shrunk
    tilts of ``found`` ((usable LanePitch, GT tilt) pairs) is 1 (step 4)."""
    g = np.array([t for _, t in found])

    def gain(floor: float) -> float:
        s = np.array([lp.shrunk(dataclasses.replace(plane, se_floor_cm_per_m=floor)) for lp, _ in found])
        return float(s @ g / (s @ s)) if s @ s > 0 else math.inf

    lo, hi = 0.0, MAX_SE_FLOOR_CM_PER_M
    if gain(lo) >= 1.0:
        return lo
    if gain(hi) < 1.0:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if gain(mid) < 1.0 else (lo, mid)
    return 0.5 * (lo + hi)


def _lane_pairs(data_root, split: str, cfg: Config, frames: list[_Frame]) -> list[tuple[LanePitch, float]]:
    """(LanePitch, GT tilt) of the frames (at most ``MAX_LANE_FRAMES``) with a usable lane tilt."""
    full = RSRDDataset(data_root, split, dataclasses.replace(cfg.data, image_scale=1.0, with_next=False,
                                                             with_prev=False))
    pick = frames if len(frames) <= MAX_LANE_FRAMES else \
        [frames[int(k)] for k in np.linspace(0, len(frames) - 1, MAX_LANE_FRAMES).round()]
    out = []
    for f in pick:
        s = full[f.index]
        lp = lane_pitch(s["image"], s["K"], s["R_vert2cam"], s["R_l2c"])
        if lp.usable:
            out.append((lp, error_plane(f.gt - f.base, f.valid)[2]))
    return out


def _usable(value: float) -> bool:
    return math.isfinite(value) and value > 0


def fit_plane_config(data_root, split: str, cfg: Config, indices, height: float | None = None,
                     lanes: bool = True) -> PlaneFit:
    """``cfg.plane`` refitted on the frames ``indices`` of ``split`` (the module docstring);
    ``height``: the rig's nominal camera height (default: the dataset's); ``lanes``: refit
    the SE floor too (it reads the frames' images)."""
    height = nominal_camera_height(data_root) if height is None else float(height)
    ds = RSRDDataset(data_root, split, cfg.data)
    frames = _frames(ds, split, indices, height)
    plane, kept = cfg.plane, {}
    tilts = [error_plane(f.gt - f.base, f.valid)[2] for f in frames]
    pitch = float(np.std(tilts)) if len(frames) >= MIN_FRAMES else math.nan
    if _usable(pitch):
        plane = dataclasses.replace(plane, pitch_prior_cm_per_m=pitch)
    else:
        kept["pitch_prior_cm_per_m"] = f"{len(frames)} frame(s) with valid GT, fewer than {MIN_FRAMES}"
    records = [f.record for f in ds.frames]
    counts = {}
    for causal, name in ((False, "track_sd_scale"), (True, "track_sd_scale_past")):
        planes = track_planes(records, ds.calibration, height, causal, plane)
        scale, rolls, counts[causal] = _sd_scale(frames, planes, height)
        if counts[causal] >= MIN_FRAMES and _usable(scale):
            plane = dataclasses.replace(plane, **{name: scale})
        else:
            kept[name] = f"{counts[causal]} frame(s) with another frame in reach, fewer than {MIN_FRAMES}"
        if not causal:
            roll = float(np.std(rolls)) if len(rolls) >= MIN_FRAMES else math.nan
            if math.isfinite(roll):
                plane = dataclasses.replace(plane, roll_prior_cm_per_m=roll)
            else:
                kept["roll_prior_cm_per_m"] = f"{len(rolls)} frame(s) with another frame in reach, fewer than {MIN_FRAMES}"
    pairs = _lane_pairs(data_root, split, cfg, frames) if lanes else []
    if len(pairs) >= MIN_LANE_FRAMES:
        plane = dataclasses.replace(plane, se_floor_cm_per_m=se_floor(pairs, plane))
    else:
        kept["se_floor_cm_per_m"] = (f"{len(pairs)} frame(s) with a usable lane tilt, fewer than {MIN_LANE_FRAMES}"
                                     if lanes else "not asked for")
    return PlaneFit(plane, len(frames), counts[False], counts[True], len(pairs), kept)

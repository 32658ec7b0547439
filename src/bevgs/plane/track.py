"""The road's tilt against the car plane, read from the drive's own poses around a frame.

A car-plane model trusts the body's attitude, and the suspension pitches the body against
the road (``studies/geometry_floor.py``): most of its error is each frame's plane. The other
frames of a drive say where the road really is. The car rests on the road, so the road
under every other frame's camera lies the nominal camera height below it, along that
frame's up axis (give or take its suspension's bounce, a few mm). Moved into the vertical
frame of the frame at hand with the INS records (``frames.frame_relative_pose``), those
points are the road's elevation on the car's path, ahead of it (later frames, up to
``TRACK_AHEAD_M``) and behind it (earlier frames, up to ``PlaneConfig.track_behind_m``: farther
back the road's grade has changed); their differences from the frame's car plane give the
plane's error there.

``track_plane`` fits that error with an offset and a tilt along z (cm, cm/m; a ridge fit
with the priors of a ``PlaneConfig``; the path is one line, so it says nothing of the roll) and returns
a ``TrackPlane``; ``TrackPlane.mount`` turns the calibration's mount so that a car-plane
model's prior carries the tilt (as ``LanePitch.mount`` does), and the offset raises the
prior (the model's optional input ``prior_offset_cm``).

With the later frames it serves a recorded drive (offline reconstruction, evaluation,
mapping). ``causal=True`` reads the earlier frames alone, which a car has as it drives:
less accurate (the road behind says less of the road ahead), but it needs no frame that
is yet to come. A frame with no other frame in reach keeps its car plane.
``studies/track_plane.py`` measures both against the GT.

``TrackPlane.sd_map`` is the fit's own uncertainty over the grid: the standard deviation
(cm) of its plane's error at each cell, from the fit's covariance with the points' noise
read from the fit's residuals (a road that bends along the path leaves larger residuals,
and the plane fits it less well), scaled by ``PlaneConfig.track_sd_scale`` and held at most
at the priors' own, and the roll, which the path cannot see. A model on that plane adds it to its offset bins' spread
(``elevation_sd``): the plane's error is most of a car-plane model's error, and the bins
know nothing of it.

Every prior and scale fitted to the synthetic generator is a field of ``PlaneConfig`` (saved
with a model, refitted by ``bevgs calibrate``); a ``TrackPlane`` keeps the config it was
fitted with, so that its ``sd_map`` uses the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..config import PlaneConfig
from ..frames import GEOMETRY_GRID, REF_PLANE_Y, Grid, frame_relative_pose, ins_pose
from .car import CarPlane, tilted_mount

#: Other frames' ground points used: at most this far ahead (m along z in the frame's
#: vertical frame; behind: ``PlaneConfig.track_behind_m``), looked for among this many frames
#: on either side.
TRACK_AHEAD_M, TRACK_WINDOW = 25.0, 60
#: The priors of a ``TrackPlane`` built without a config.
_DEFAULT = PlaneConfig()


@dataclass(frozen=True)
class TrackPlane:
    """What the drive's other poses say of one frame's car plane: the road's elevation above
    it is ``offset_cm`` + ``tilt_cm_per_m`` z (z ahead, m), from ``points`` track points,
    ``ahead`` of them ahead of the camera (0 points: nothing in reach; then both are 0);
    ``config``: the priors and scales it was fitted with."""

    offset_cm: float
    tilt_cm_per_m: float
    se_cm_per_m: float
    points: int
    ahead: int = 0
    #: the fit's covariance of (offset cm, tilt cm/m), with the points' noise ``noise_cm``
    #: read from its residuals; with no point in reach, the priors'
    cov: tuple[float, float, float] = (_DEFAULT.offset_prior_cm ** 2, 0.0, _DEFAULT.pitch_prior_cm_per_m ** 2)
    noise_cm: float = _DEFAULT.track_point_noise_cm
    causal: bool = False  # read from the earlier frames alone
    config: PlaneConfig = field(default_factory=PlaneConfig, compare=False, repr=False)

    @property
    def usable(self) -> bool:
        return self.points > 0

    def to_dict(self) -> dict:
        return {"offset_cm": self.offset_cm, "tilt_cm_per_m": self.tilt_cm_per_m,
                "se_cm_per_m": self.se_cm_per_m, "points": self.points, "ahead": self.ahead,
                "noise_cm": self.noise_cm, "sd_cm": self.rms_sd()}

    def rms_sd(self, grid: Grid = GEOMETRY_GRID) -> float:
        """The rms (cm) of ``sd_map`` over ``grid``'s cells."""
        return float(np.sqrt(np.mean(np.square(self.sd_map(grid), dtype=np.float64))))

    def sd_map(self, grid: Grid = GEOMETRY_GRID, scale: float | None = None,
               roll: float | None = None) -> np.ndarray:
        """[nz, nx] float32 sd (cm) of this plane's error at ``grid``'s cell centres: the
        offset and tilt's covariance along z (m ahead of the camera) times ``scale``
        (default ``config.track_sd_scale`` or, ``causal``, ``config.track_sd_scale_past``; 1 for
        the priors of a frame with nothing in reach), at most the priors' own (a fit on a point
        or two is no less sure than none), and the roll's sd ``roll`` (cm/m, default
        ``config.roll_prior_cm_per_m``) along x."""
        c = self.config
        if scale is None:
            scale = 1.0 if not self.usable else c.track_sd_scale_past if self.causal else c.track_sd_scale
        if roll is None:
            roll = c.roll_prior_cm_per_m
        x, z = grid.centres()
        c_aa, c_at, c_tt = self.cov
        fit = scale ** 2 * (c_aa + 2.0 * z * c_at + z * z * c_tt)
        prior = c.offset_prior_cm ** 2 + (z * c.pitch_prior_cm_per_m) ** 2
        return np.sqrt(np.minimum(fit, prior) + (roll * x) ** 2).astype(np.float32)

    def mount(self, R_l2c: torch.Tensor) -> torch.Tensor:
        """``R_l2c`` [3, 3] turned so that the car plane it gives rises by the tilt."""
        return tilted_mount(R_l2c, self.tilt_cm_per_m)


def track_points(record: dict, others: list[dict], R_l2c, T_l2c, height: float = REF_PLANE_Y) -> np.ndarray:
    """[M, 3] (x, z m; elevation cm) of the road under each other frame's camera, in the
    vertical frame of ``record``'s frame. ``others``: INS records of the same drive;
    ``R_l2c``, ``T_l2c``: the calibration; ``height``: the nominal camera height (m)."""
    R_l2c = np.asarray(R_l2c, dtype=np.float64)
    _, _, R_vert2cam, _ = ins_pose(record, R_l2c)
    out = []
    for rec in others:
        R, T = frame_relative_pose(rec, record, R_l2c, T_l2c)  # the other camera -> this camera
        ground = R_vert2cam.T @ (T - height * (R @ R_l2c[:, 2]))
        out.append((ground[0], ground[2], 100.0 * (height - ground[1])))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def track_plane(record: dict, others: list[dict], R_l2c, T_l2c, height: float = REF_PLANE_Y,
                config: PlaneConfig | None = None) -> TrackPlane:
    """The car plane's error (offset and tilt) that the poses of ``others`` (other frames of
    the same drive) show: those whose ground point is within ``TRACK_AHEAD_M`` ahead or
    ``config.track_behind_m`` behind; fitted with the priors of ``config`` (default
    ``PlaneConfig()``)."""
    c = config or PlaneConfig()
    pts = track_points(record, others, R_l2c, T_l2c, height)
    z = pts[:, 1]
    ahead = (z > 0) & (z <= TRACK_AHEAD_M)
    pts = pts[ahead | ((z < 0) & (z >= -c.track_behind_m))]
    if not len(pts):
        return TrackPlane(0.0, 0.0, c.pitch_prior_cm_per_m, 0,
                          cov=(c.offset_prior_cm ** 2, 0.0, c.pitch_prior_cm_per_m ** 2),
                          noise_cm=c.track_point_noise_cm, config=c)
    _, _, R_vert2cam, _ = ins_pose(record, np.asarray(R_l2c, dtype=np.float64))
    plane = CarPlane.from_calibration(R_l2c, R_vert2cam, height)
    x, z, e = pts.T
    d = e - 100.0 * (height - plane.y_at(x, z))
    A = np.stack([np.ones_like(z), z], axis=1)
    prior = np.diag([c.offset_prior_cm ** -2, c.pitch_prior_cm_per_m ** -2])
    nominal, k = c.track_point_noise_cm, c.noise_pseudo_points
    cov = np.linalg.inv(A.T @ A / nominal ** 2 + prior)
    a, t = cov @ (A.T @ d) / nominal ** 2
    rss = float(np.sum((d - a - t * z) ** 2))
    noise = math.sqrt((rss + k * nominal ** 2) / (len(d) + k))
    fit = np.linalg.inv(A.T @ A / noise ** 2 + prior)
    return TrackPlane(float(a), float(t), float(math.sqrt(cov[1, 1])), len(pts), int(ahead.sum()),
                      (float(fit[0, 0]), float(fit[0, 1]), float(fit[1, 1])), noise, config=c)


def frame_track_plane(record: dict, drive: list[dict], R_l2c, T_l2c, height: float = REF_PLANE_Y,
                      causal: bool = False, config: PlaneConfig | None = None) -> TrackPlane:
    """``track_plane`` of one frame (``record``) from the other records of its drive in
    ``drive`` (those with its ``path`` and another time; ``causal``: the earlier ones alone),
    in the order ``drive`` holds them: the plane ``bevgs reconstruct --plane track`` and
    ``bevgs.reconstruct(plane="track")`` give a single image."""
    others = [r for r in drive if r.get("path") == record.get("path") and r.get("time") != record.get("time")]
    if causal:
        others = [r for r in others if r["time"] < record["time"]]
    return replace(track_plane(record, others, R_l2c, T_l2c, height, config), causal=causal)


def elevation_sd(spread, plane_sd):
    """The sd (cm) of an elevation that rests on a plane with error sd ``plane_sd``, with an
    offset of spread ``spread`` (the offset bins'), the two independent: their root sum
    of squares (arrays or tensors of one shape)."""
    return (spread ** 2 + plane_sd ** 2) ** 0.5


def drive_order(records: list[dict]) -> dict[str, list[int]]:
    """{drive (the record's ``path``): indices into ``records`` in time order}."""
    out: dict[str, list[int]] = {}
    for i, rec in enumerate(records):
        out.setdefault(rec["path"], []).append(i)
    for idx in out.values():
        idx.sort(key=lambda i: records[i]["time"])
    return out


def along_drive(records: list[dict], R_l2c, T_l2c, height: float = REF_PLANE_Y,
                causal: bool = False, config: PlaneConfig | None = None) -> list[TrackPlane]:
    """``track_plane`` of every record of one drive (in drive order), each from the
    ``TRACK_WINDOW`` records on either side of it (``causal``: the earlier ones alone)."""
    W = TRACK_WINDOW
    out = []
    for j, rec in enumerate(records):
        others = records[max(0, j - W):j] + ([] if causal else records[j + 1:j + 1 + W])
        out.append(replace(track_plane(rec, others, R_l2c, T_l2c, height, config), causal=causal))
    return out


def track_planes(records: list[dict], calibration, height: float = REF_PLANE_Y,
                 causal: bool = False, config: PlaneConfig | None = None) -> list[TrackPlane]:
    """``along_drive`` of every record's own drive (a drive's frames share one calibration);
    ``calibration(time)`` -> an object with ``R`` and ``T`` (``RSRDDataset.calibration``)."""
    out: list[TrackPlane | None] = [None] * len(records)
    for idx in drive_order(records).values():
        cal = calibration(records[idx[0]]["time"])
        for i, tp in zip(idx, along_drive([records[i] for i in idx], cal.R, cal.T, height, causal, config)):
            out[i] = tp
    return out

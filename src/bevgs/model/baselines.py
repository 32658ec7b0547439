"""Baselines for the geometry branch, run in the same harness as GeometryNet.

Parameter-free references, computed from a dataset's own files only (the
calibration, the INS record and, for the oracle, the GT):

* ``FlatRoad`` (``flat``): H = 0 everywhere (the reference plane itself).
* ``CarPlaneRoad`` (``car-plane``): the plane the nominal camera height below the
  camera along the car's up axis (``bevgs.plane.car``): what a model scores
  if it trusts the INS and knows nothing of the road's shape.
* ``PlaneFitOracle`` (``plane-fit``): each frame's least-squares plane of its own
  valid GT cells. An oracle (it reads the GT), so not a method: it measures how
  much of an error is the road's shape rather than its plane.

* ``SweepRoad`` (``sweep``): the road's height measured from other views of it without
  learning (``bevgs.sweep``): a plane sweep around the car plane over the right camera
  and/or the drive's previous and next frames, ZNCC on the full-resolution images, read out
  as the volume's best plane (or per cell, winner-take-all with sub-hypothesis refinement
  in a band around it), the car plane where no view sees a cell.

``BASELINES`` names them. A baseline that reads more of the batch than the image,
K and R_vert2cam lists those keys in ``extra_inputs``; the evaluation loop passes
them as keyword arguments.

And a learned one, ``RoadBEVNet``: a RoadBEV-style (mono) head. The same encoder
and view transform as GeometryNet, but the N_z height anchors are concatenated
into channels (no softmax fusion) and the elevation is classified directly over
80 bins of 0.5 cm spanning [-20, 20] cm (no reference plane).

All return the same dict keys as ``GeometryNet`` where they apply
(``elevation``, ``uncertainty``, ``h_ref``).
"""

from __future__ import annotations

import math
from time import perf_counter

import torch
import torch.nn.functional as F
from torch import nn

from ..config import ModelConfig
from ..frames import ELEVATION_RANGE_CM, GEOMETRY_GRID, REF_PLANE_Y
from ..plane.car import car_plane_prior
from .backbones import FeatureEncoder
from .inputs import scale_K
from .geometry import BEVDecoder, anchor_points, bin_centres, feature_intrinsics, sample_features, soft_argmax
from .. import sweep as SW

#: RoadBEV's elevation classes: 80 bins of 0.5 cm over [-20, 20] cm.
ROADBEV_BINS = 80


class FlatRoad(nn.Module):
    """The flat-road baseline: every cell at the reference plane (H = 0 cm)."""

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None):
        super().__init__()
        self.image_size = image_size

    def forward(self, image, K=None, R_vert2cam=None):
        B = image.shape[0]
        zeros = image.new_zeros((B, *GEOMETRY_GRID.shape))
        return {"elevation": zeros, "uncertainty": zeros.clone(), "h_ref": image.new_zeros(B)}


class CarPlaneRoad(nn.Module):
    """The car-plane baseline: the plane ``height`` (m) below the camera along the car's
    up axis, from the calibration's R (``R_l2c``) and the INS attitude (``R_vert2cam``),
    raised by ``prior_offset_cm`` [B] where a batch has it (as ``GeometryNet``'s prior)."""

    extra_inputs = ("R_l2c",)
    optional_inputs = ("prior_offset_cm",)

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None,
                 height: float = REF_PLANE_Y):
        super().__init__()
        self.image_size = image_size
        self.height = float(height)

    def forward(self, image, K=None, R_vert2cam=None, R_l2c=None, prior_offset_cm=None):
        if R_l2c is None or R_vert2cam is None:
            raise ValueError("the car-plane baseline needs R_vert2cam and R_l2c (the calibration's R) per sample")
        elevation = car_plane_prior(R_l2c, R_vert2cam, self.height, prior_offset_cm).to(image.dtype)
        B = image.shape[0]
        return {"elevation": elevation, "uncertainty": torch.zeros_like(elevation), "h_ref": image.new_zeros(B)}


def plane_coefficients(elevation: torch.Tensor, valid: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, 3] float64 (a, b, c) of the least-squares planes a + b x + c z of each [B, nz, nx]
    map's valid cells (zeros for a map with fewer than 3 valid cells; NaN outside ``valid``
    is ignored): ``sweep.plane_fit`` with the mask as the weight."""
    return SW.plane_fit(elevation, valid, grid)


def fit_planes(ele_gt: torch.Tensor, valid: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] least-squares planes h = a + b x + c z of each map's valid cells
    (zeros for a map with fewer than 3 valid cells): ``plane_coefficients`` on the grid."""
    return SW.plane_map(plane_coefficients(ele_gt, valid, grid), grid).to(ele_gt.dtype)


class PlaneFitOracle(nn.Module):
    """The plane-fit oracle: each frame's least-squares plane of its own valid GT cells."""

    extra_inputs = ("ele_gt", "valid")

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None):
        super().__init__()
        self.image_size = image_size

    def forward(self, image, K=None, R_vert2cam=None, ele_gt=None, valid=None):
        if ele_gt is None or valid is None:
            raise ValueError("the plane-fit oracle needs each sample's GT (ele_gt, valid)")
        elevation = fit_planes(ele_gt.float(), valid.bool()).to(image.dtype)
        B = image.shape[0]
        return {"elevation": elevation, "uncertainty": torch.zeros_like(elevation), "h_ref": image.new_zeros(B)}


#: Batch keys each sweep source reads (``bevgs.data.rsrd``: ``with_prev``, ``with_next``).
SOURCE_KEYS = {"right": ("right_image", "baseline"), "prev": ("has_prev", "prev_image", "prev_R", "prev_T"),
               "next": ("has_next", "next_image", "next_R", "next_T")}
#: Uncertainty (cm) of a cell no source sees: the car plane's typical error on the synthetic
#: drives and RSRD (``bevgs eval --baseline car-plane``: 1-2.5 cm AAE).
UNSEEN_SD_CM = 2.0
#: The road's shape a plane leaves out (cm): the plane-fit oracle's plane-free AAE on the
#: synthetic drives is about 0.4 cm. The plane read-out's uncertainty is at least this.
PLANE_RELIEF_SD_CM = 0.4
#: Floor (cm) of a measured cell's uncertainty in the per-cell read-out.
SWEEP_SD_FLOOR_CM = 0.05
#: The baseline's settings, chosen on a tuning split (seed 9001) apart from the one reported:
#: BEV samples per cell and axis, ZNCC window (cells), the high-pass sigma (px), and the
#: half-width (cm) of the band around the fitted plane the per-cell read-out searches.
SWEEP_FINE = 2
SWEEP_WINDOW = 7
SWEEP_BAND_CM = 2.0
#: Read-outs of the sweep baseline: the score volume's best plane, each cell's own best
#: hypothesis in a band around it, the plane aligned directly on every pixel that sees the
#: grid (``sweep.direct``; no score volume), or that plane with the relief aligned about it
#: (``sweep.relief``).
SWEEP_READOUTS = ("plane", "cells", "direct", "relief")
#: The direct read-outs align the images averaged over blocks of this many pixels a side
#: (their pyramids, ``sweep.direct.LEVELS`` and ``sweep.relief.LEVEL``, are relative to the
#: full resolution).
DIRECT_POOL = 2


class SweepRoad(nn.Module):
    """The no-learning plane sweep (``bevgs.sweep``) as a geometry baseline.

    For each frame: the car plane (``car_plane_prior``, raised by ``prior_offset_cm`` where
    given) is the prior; the hypotheses are the geometry head's offset bins
    (``bin_centres``: ``span_cm / step_cm`` bins over [-span/2, span/2] cm, 40 of 0.5 cm by
    default); the images are high-passed (``sweep.prefilter``); each temporal source's
    rotation is refined from the images first when ``refine_pose`` (``sweep.refine_rotation``;
    off by default: on the synthetic drives the INS's relative attitude, a hundredth of a
    degree, beats what the images give); the score volume of every ``window`` (one, or
    several averaged: multi-scale) is averaged over the sources that see a cell, weighted by
    their texture energy; then

    * ``readout="plane"``: the energy-weighted best plane of the volume (``sweep.fit_plane``):
      ``elevation`` = prior + that plane, ``uncertainty`` = the plane's sd from the curvature
      of its objective, with ``PLANE_RELIEF_SD_CM`` (the shape a plane leaves out); the output's
      ``plane_sd`` is that sd alone (both read-outs; infinite on a frame with no plane);
    * ``readout="cells"``: each cell's winner-take-all hypothesis within ``band_cm`` of that
      plane, moved by the parabola's vertex, where a source sees the cell (the plane
      elsewhere); ``uncertainty`` = the score's spread in height (``SweepEstimate.spread_cm``);
    * ``readout="direct"``: no score volume; the plane aligned directly from the prior on
      every reference pixel that sees the grid (``sweep.align_views``: each source alone, a
      temporal one with its camera height, heading and lateral position aligned too, the planes combined by
      their inverse covariances), its sd from the
      alignment's covariance (with ``PLANE_RELIEF_SD_CM``); the output also has its
      ``plane_coef`` [B, 3] and ``plane_cov`` [B, 3, 3] (a + b x + c z, cm; inf where not found);
    * ``readout="relief"``: that plane with the relief about it aligned on the same views
      (``sweep.align_relief``: heights on nodes every 12 cm, smooth), its sd from the
      relief's; the output also has ``relief_cm``, ``relief_sd`` and ``relief_found``.

    Where no source sees a cell, the prior, with ``UNSEEN_SD_CM``. A frame without a source (no
    previous frame in its chunk, a neighbour more than ``sweep.MAX_SOURCE_DISTANCE_M`` away, a
    view that sees none of the ROI) falls back to the others, or to the car plane, and says
    so: ``log`` holds one entry per frame (``time``, the sources used, each fallback's reason,
    the pose corrections), and the output's ``sweep_frames`` the entries of the batch. The
    images must be the cropped frame at one scale (full resolution in ``bevgs eval``), the
    other views at the left image's size.
    """

    def __init__(self, cfg: ModelConfig | None = None, image_size: tuple[int, int] | None = None,
                 sources=("right",), height: float = REF_PLANE_Y, step_cm: float | None = None,
                 span_cm: float | None = None, window=SWEEP_WINDOW, fine: int = SWEEP_FINE,
                 refine_pose: bool = False, fit_plane: bool = False, temperature: float = SW.DEFAULT_TEMPERATURE,
                 highpass_px: float = SW.DEFAULT_HIGHPASS_SIGMA_PX, readout: str = "plane",
                 band_cm: float = SWEEP_BAND_CM, image_scale: float = 1.0):
        super().__init__()
        mc = cfg or ModelConfig()
        pool = DIRECT_POOL * float(image_scale)
        if readout in ("direct", "relief") and (pool < 1 or abs(pool - round(pool)) > 1e-9):
            raise ValueError(f"the direct read-outs align the frame at 1/{DIRECT_POOL} of its full resolution: they "
                             f"take images at a scale whose {DIRECT_POOL}x is a whole number (1, 0.5), got "
                             f"{image_scale}")
        self.pool = max(1, round(pool))  # the images' blocks averaged before the direct alignment
        self.image_size = image_size
        self.sources = SW.parse_sources(sources)
        self.height = float(height)
        span = 2 * mc.offset_range_cm if span_cm is None else float(span_cm)
        step = span / mc.offset_bins if step_cm is None else float(step_cm)
        n = round(span / step)
        if n < 3 or abs(n * step - span) > 1e-6 * span:
            raise ValueError(f"the sweep's span ({span} cm) must be a whole number (3 or more) of steps ({step} cm)")
        if readout not in SWEEP_READOUTS:
            raise ValueError(f"unknown sweep read-out {readout!r}; expected one of {SWEEP_READOUTS}")
        if refine_pose and readout in ("direct", "relief"):
            raise ValueError("--pose-refinement refines the score volume's temporal poses; the direct read-outs align "
                             "each temporal view's height, heading and lateral position themselves")
        self.register_buffer("offsets", bin_centres(n, -span / 2, span / 2), persistent=False)
        self.windows = tuple(SW.check_window(w) for w in ((window,) if isinstance(window, int) else window))
        self.fine = int(fine)
        self.refine_pose = bool(refine_pose)
        self.fit_plane = bool(fit_plane)
        self.temperature = float(temperature)
        self.highpass_px = float(highpass_px)
        self.readout = readout
        self.band_cm = float(band_cm)
        self.extra_inputs = ("R_l2c",) + tuple(k for s in self.sources for k in SOURCE_KEYS[s])
        self.optional_inputs = ("prior_offset_cm", "time")
        self.log: list[dict] = []
        self.seconds = 0.0
        #: What a frame no source measures keeps, as its log entry says (a model built on the
        #: sweep keeps its own prediction there, and says so through this).
        self.fallback_keeps = "the car plane"

    def settings(self) -> dict:
        """What ``metrics.json`` records of this sweep."""
        step = float(self.offsets[1] - self.offsets[0])
        return {"sources": list(self.sources), "hypotheses": int(self.offsets.numel()), "step_cm": step,
                "span_cm": step * self.offsets.numel(), "windows_cells": list(self.windows), "fine": self.fine,
                "highpass_sigma_px": self.highpass_px, "readout": self.readout, "band_cm": self.band_cm,
                "pose_refinement": self.refine_pose, "plane_fit_in_refinement": self.fit_plane,
                "temperature": self.temperature,
                "score": "ZNCC of the high-passed RGB samples, all channels together; sources and the plane's "
                         "cells weighted by texture energy"}

    def summary(self, n_frames: int) -> dict:
        """What ``metrics.json`` records under ``sweep``: the settings, the time per frame, and
        per frame (the last ``n_frames`` of the log) the sources used and each fallback's reason."""
        frames = self.log[-n_frames:] if n_frames else []
        fell_back = [f for f in frames if f["fallback"]]
        by_source = {}
        for f in fell_back:
            for src in f["fallback"]:
                by_source[src] = by_source.get(src, 0) + 1
        return {**self.settings(), "seconds_per_frame": self.seconds / max(n_frames, 1),
                "n_frames_fallback": len(fell_back), "fallback_by_source": by_source,
                "fallback_frames": [{"time": f["time"], "fallback": f["fallback"]} for f in fell_back],
                "cells_measured_pct": (sum(f["cells_measured_pct"] for f in frames) / len(frames)) if frames else None,
                "frames": frames}

    def _matched(self, image):
        """What is matched of an image, high-passed: its RGB for the score volume; for the direct
        alignment its grey at 1/``DIRECT_POOL`` of the full resolution (the frame's blocks
        averaged: the alignment's finest level is that anyway, and the high-pass costs a
        quarter there; ``image_scale`` says at what scale the images come), the high-pass's
        sigma (full-resolution px) scaled with it."""
        if self.readout in ("direct", "relief"):
            grey = SW.grey(image).float()
            return SW.highpass(F.avg_pool2d(grey, self.pool) if self.pool > 1 else grey, self.highpass_px / DIRECT_POOL)
        return SW.highpass(image.float(), self.highpass_px)

    def _views(self, image, kw, B):
        """(images, R [B, S, 3, 3], T [B, S, 3], present [B, S], reasons per frame)."""
        images, Rs, Ts, present = [], [], [], []
        reasons = [dict() for _ in range(B)]
        for name in self.sources:
            if name == "right":
                img = kw["right_image"]
                SW.check_same_size("right", img, image)
                R, T = SW.stereo_pose(kw["baseline"].to(image.device))
                ok = torch.ones(B, dtype=torch.bool, device=image.device)
            else:
                img = kw[f"{name}_image"]
                SW.check_same_size(name, img, image)
                R, T = kw[f"{name}_R"].float(), kw[f"{name}_T"].float()
                ok = kw[f"has_{name}"].to(torch.bool).reshape(B).clone()
                dist = T.norm(dim=-1)
                for i in range(B):
                    if not bool(ok[i]):
                        reasons[i][name] = f"no {'previous' if name == 'prev' else 'next'} frame of its drive in its " \
                                           "index chunk"
                    elif float(dist[i]) >= SW.MAX_SOURCE_DISTANCE_M:
                        ok[i] = False
                        reasons[i][name] = (f"the {name} frame is {float(dist[i]):.1f} m away (the sweep takes "
                                            f"neighbours closer than {SW.MAX_SOURCE_DISTANCE_M:g} m)")
            images.append(self._matched(img))
            Rs.append(R.float())
            Ts.append(T.float())
            present.append(ok)
        return images, torch.stack(Rs, 1), torch.stack(Ts, 1), torch.stack(present, 1), reasons

    def _refine(self, image, images, K, R_vert2cam, R, T, present, prior, B):
        """(R, T) with each temporal source's rotation and vertical translation refined
        (``refine_pose``, ``sweep.refine_rotation``) and what it did per frame."""
        corrections = [dict() for _ in range(B)]
        if not self.refine_pose:
            return R, T, corrections
        R, T = R.clone(), T.clone()
        for s, name in enumerate(self.sources):
            if name not in SW.TEMPORAL or not bool(present[:, s].any()):
                continue
            ref = SW.refine_rotation(image, images[s], K, R_vert2cam, K, R[:, s], T[:, s], prior,
                                     fit_plane=self.fit_plane)
            R[:, s] = torch.where(present[:, s, None, None], ref.R, R[:, s])
            T[:, s] = torch.where(present[:, s, None], ref.T, T[:, s])
            for i in range(B):
                if bool(present[i, s]):
                    corrections[i][name] = {"rotation_deg": [round(float(v), 5) for v in ref.correction_deg[i]],
                                            "vertical_mm": round(float(ref.vertical_mm[i]), 3),
                                            "zncc_before": round(float(ref.score_before[i]), 4),
                                            "zncc_after": round(float(ref.score_after[i]), 4)}
        return R, T, corrections

    def _read_out(self, vol, prior):
        """(offset cm, sd cm, seen, confidence, the plane's own sd cm) [B, nz, nx] of a combined volume."""
        combined, seen, n, weight = SW.combine_sources(vol)
        x, z = (torch.as_tensor(v, dtype=prior.dtype, device=prior.device) for v in GEOMETRY_GRID.centres())
        plane = SW.fit_plane(combined, weight ** 2, seen, self.offsets, x, z)
        sd_plane = torch.sqrt(plane.sd_cm ** 2 + PLANE_RELIEF_SD_CM ** 2)
        measured = seen | plane.found[:, None, None]
        if self.readout == "plane":
            conf = torch.zeros_like(prior)
            return plane.plane_cm, sd_plane, measured, conf, plane.sd_cm
        band = (self.offsets.view(1, -1, 1, 1) - plane.plane_cm[:, None]).abs() <= self.band_cm
        banded = torch.where(band, combined, torch.full_like(combined, -2.0))
        est = SW.select_heights(banded, seen, self.offsets, n, temperature=self.temperature)
        offset = torch.where(seen, est.offset_cm, plane.plane_cm)
        sd = torch.where(seen, est.spread_cm.clamp_min(SWEEP_SD_FLOOR_CM), sd_plane)
        return offset, sd, measured, est.confidence, plane.sd_cm

    def forward(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None, time=None, **views):
        if R_l2c is None or R_vert2cam is None:
            raise ValueError("the sweep baseline needs R_vert2cam and R_l2c (the calibration's R) per sample")
        missing = [k for k in self.extra_inputs[1:] if k not in views]
        if missing:
            raise ValueError(f"the sweep over {', '.join(self.sources)} needs the batch keys {missing}")
        start = perf_counter()
        B = image.shape[0]
        K, R_vert2cam = K.float(), R_vert2cam.float()
        prior = car_plane_prior(R_l2c, R_vert2cam, self.height, prior_offset_cm).float()
        images, R, T, present, reasons = self._views(image, views, B)
        reference = self._matched(image)
        R, T, corrections = self._refine(reference, images, K, R_vert2cam, R, T, present, prior, B)
        if self.readout in ("direct", "relief"):
            return self._direct(reference, images, K, R_vert2cam, R, T, present, prior, reasons, corrections, time,
                                start)
        S = len(self.sources)
        active = [s for s in range(S) if bool(present[:, s].any())]  # sources some frame of the batch has
        usable = torch.zeros(B, S, *prior.shape[1:], dtype=torch.bool, device=prior.device)
        if active:
            Ka = K[:, None].expand(B, len(active), 3, 3)
            vols = [SW.cost_volume(reference, [images[s] for s in active], K, R_vert2cam, Ka, R[:, active],
                                   T[:, active], prior, self.offsets, fine=self.fine, window=w,
                                   source_present=present[:, active]) for w in self.windows]
            valid = torch.stack([v.valid for v in vols]).all(0)
            vol = SW.CostVolume(torch.stack([v.score for v in vols]).mean(0), valid, self.offsets,
                                torch.stack([v.energy for v in vols]).mean(0))
            offset, sd, seen, confidence, plane_sd = self._read_out(vol, prior)
            usable[:, active] = vol.valid.all(2)
        else:
            seen = torch.zeros_like(usable[:, 0])
            offset, sd, confidence = torch.zeros_like(prior), torch.zeros_like(prior), torch.zeros_like(prior)
            plane_sd = torch.full_like(prior, UNSEEN_SD_CM)
        elevation = prior + torch.where(seen, offset, torch.zeros_like(offset))
        sd = torch.where(seen, sd, torch.full_like(prior, UNSEEN_SD_CM))
        frames = []
        for i in range(B):
            for s, name in enumerate(self.sources):
                if bool(present[i, s]) and not bool(usable[i, s].any()):
                    reasons[i][name] = f"the {name} view sees none of the ROI"
            used = [name for s, name in enumerate(self.sources) if bool(usable[i, s].any())]
            entry = {"time": str(time[i]) if time is not None else str(len(self.log) + i), "sources_used": used,
                     "fallback": reasons[i], "cells_measured_pct": round(100.0 * float(seen[i].float().mean()), 2),
                     "pose_refinement": corrections[i]}
            if not used:
                entry["fallback"]["all"] = f"no source sees the ROI: {self.fallback_keeps}"
            frames.append(entry)
        self.log.extend(frames)
        self.seconds += perf_counter() - start
        return {"elevation": elevation, "uncertainty": sd, "h_ref": image.new_zeros(B), "visible": seen,
                "prior": prior, "confidence": confidence, "plane_sd": plane_sd, "sweep_frames": frames}

    def _direct(self, reference, images, K, R_vert2cam, R, T, present, prior, reasons, corrections, time, start):
        """``forward``'s output with the directly aligned plane (``readout="direct"``)."""
        B = reference.shape[0]
        full = torch.ones_like(prior, dtype=torch.bool)
        K = scale_K(K, 1.0 / self.pool, 1.0 / self.pool)  # the pooled images'
        levels = tuple(level // DIRECT_POOL for level in SW.direct.LEVELS)
        fit = SW.align_views(reference, images, K, R_vert2cam, R, T, present, plane_coefficients(prior, full),
                             [name in SW.TEMPORAL for name in self.sources], levels=levels)
        plane = SW.plane_map(fit.coef)
        found = fit.found.view(B, 1, 1)
        plane_sd = fit.sd_cm().to(prior.dtype)
        shape_sd = torch.full_like(prior, PLANE_RELIEF_SD_CM)
        extra = {}
        if self.readout == "relief":  # the shape about the plane, from the same views
            rel = SW.align_relief_views(reference, images, K, R_vert2cam, R, T, present, fit.coef, fit.found,
                                        fit.pose, [name in SW.TEMPORAL for name in self.sources],
                                        [name in SW.relief.JOINING_TEMPORAL for name in self.sources],
                                        level=SW.relief.LEVEL // DIRECT_POOL)
            plane = plane + rel.relief_cm
            shape_sd = torch.where(rel.found.view(B, 1, 1), rel.sd_cm.to(prior.dtype), shape_sd)
            extra = {"relief_cm": rel.relief_cm, "relief_sd": rel.sd_cm, "relief_found": rel.found}
        elevation = torch.where(found, plane.to(prior.dtype), prior)
        sd = torch.where(found, torch.sqrt(plane_sd ** 2 + shape_sd ** 2), torch.full_like(prior, UNSEEN_SD_CM))
        frames = []
        for i in range(B):
            used = [name for s, name in enumerate(self.sources) if bool(present[i, s])] if bool(fit.found[i]) else []
            entry = {"time": str(time[i]) if time is not None else str(len(self.log) + i), "sources_used": used,
                     "fallback": reasons[i], "cells_measured_pct": 100.0 if bool(fit.found[i]) else 0.0,
                     "pose_refinement": corrections[i], "pixels": int(fit.pixels[i]),
                     "residual_sd": round(float(fit.residual_sd[i]), 6)}
            for s, name in enumerate(self.sources):
                if name in SW.TEMPORAL and bool(torch.isfinite(fit.pose[i, s]).all()):
                    entry["pose_refinement"][name] = {"vertical_mm": round(10 * float(fit.pose[i, s, 0]), 3),
                                                      "heading_deg": round(math.degrees(float(fit.pose[i, s, 1]) / 1000), 5),
                                                      "lateral_mm": round(10 * float(fit.pose[i, s, 2]), 3)}
            if fit.reasons[i] is not None:
                entry["fallback"]["all"] = f"{fit.reasons[i]}: {self.fallback_keeps}"
            frames.append(entry)
        self.log.extend(frames)
        self.seconds += perf_counter() - start
        return {"elevation": elevation, "uncertainty": sd, "h_ref": reference.new_zeros(B),
                "visible": found.expand_as(prior), "prior": prior, "confidence": torch.zeros_like(prior),
                "plane_sd": plane_sd, "plane_coef": fit.coef, "plane_cov": fit.cov, "sweep_frames": frames, **extra}


#: name -> (class, label) of the parameter-free baselines ``bevgs eval --baseline`` runs.
BASELINES = {
    "flat": (FlatRoad, "flat road (H = 0)"),
    "car-plane": (CarPlaneRoad, "car plane (calibration + INS, nominal height)"),
    "plane-fit": (PlaneFitOracle, "plane fit to the frame's own GT (oracle)"),
    "sweep": (SweepRoad, "plane sweep over other views (no learning)"),
}


class RoadBEVNet(nn.Module):
    """RoadBEV-style head: anchors concatenated into channels, 80-class soft-argmax."""

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int], n_bins: int = ROADBEV_BINS):
        super().__init__()
        C = cfg.channels
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        self.encoder = FeatureEncoder(cfg.geometry_backbone, C, cfg.pretrained)
        self.register_buffer("anchors", anchor_points(cfg.n_anchors), persistent=False)
        self.reduce = nn.Sequential(nn.Conv2d(C * cfg.n_anchors, C, 1, bias=False), nn.BatchNorm2d(C),
                                    nn.ReLU(inplace=True))
        self.decoder = BEVDecoder(C)
        self.head = nn.Conv2d(C, n_bins, 1)
        lo, hi = ELEVATION_RANGE_CM
        self.register_buffer("bins", bin_centres(n_bins, lo, hi), persistent=False)

    def forward(self, image, K, R_vert2cam):
        if tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"this model takes {self.image_size[0]}x{self.image_size[1]} images (its preset), "
                             f"got {image.shape[-2]}x{image.shape[-1]}")
        B = image.shape[0]
        feats = self.encoder(image)
        K_feat = feature_intrinsics(K.float(), self.image_size, feats.shape[-2:])
        f_vox, valid = sample_features(feats, self.anchors.expand(B, *self.anchors.shape), K_feat, R_vert2cam.float())
        # [B, C, 164, 64, N_z] -> [B, C * N_z, 164, 64]: the anchors become channels.
        f = f_vox.permute(0, 1, 4, 2, 3).reshape(B, -1, *GEOMETRY_GRID.shape)
        x, _ = self.decoder(self.reduce(f))
        elevation, spread = soft_argmax(self.head(x), self.bins)
        return {"elevation": elevation, "uncertainty": spread * self.cfg.spread_scale, "h_ref": elevation.new_zeros(B),
                "visible": valid.any(-1)}

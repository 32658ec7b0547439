"""Fusion: the frames' elevation maps and Gaussians binned into the map's cells and
averaged, one frame at a time (``MapAccumulator``), and the fused map (``FusedMap``).

Fusion is a per-cell weighted mean of absolute heights (ENU up), in two parts: each frame's
own least-squares plane (its height and tilt, which its placement's error moves too) with
weights w0 = 1 / (sigma^2 + sigma_0^2), from the predicted uncertainty sigma (cm), the offset
bins' spread; and its shape (the frame less that plane, which no placement error reaches)
with weights w1 = (z_min / z)^p w0, z (m) the cell's distance ahead of the camera that saw it
(z_min: the grid's near edge; p ``DISTANCE_POWER``). A frame's uncertainty ranks its own
cells' errors, but a cell seen near is measured better than the frames' uncertainties say
against one seen far (docs/results.md, "The relief in the drive maps"). At p = 0 the two parts
are one weighted mean. Each frame's shape is first levelled on the shapes fused before it
(``levelling_plane`` of their difference over the cells both have): fitted over different
footprints, two frames' planes differ where the road curves, and so would their shapes. The
Gaussians' colours are fused with w1's weights. With
``--track-plane`` too: weighing a frame by its plane's sd as well was measured and not kept,
see docs/results.md ("Tried and not kept"). Each frame first averages its own samples in a map cell,
so a cell's ``count`` is the number of frames that saw it. Memory is the accumulators, about
110 bytes per map cell (190 with GT), whatever the drive's length; with GT, each frame's
footprint too (its cells' map cells, 5 bytes per grid cell: 52 kB a frame), for the map's
relief on each frame's grid (``FusedMap.accuracy``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frames import GEOMETRY_GRID
from ..metrics.geometry import relief, relief_regression, relief_sums
from ..render.sh import rotate_sh_degree1, sh_colour
from .grid import MapGrid
from .placement import FramePlacement, apply_rotation

#: Added to the predicted uncertainty in the weights, so that no frame's weight is unbounded (cm).
SIGMA_FLOOR_CM = 0.2
#: Power p of the distance factor (z_min / z)^p in the shapes' weights (``--distance-power``),
#: chosen on the tuning split's drives written with exact records (``data/tx_tune``, seed 9001,
#: ``--ins-noise off``, the shipped model): 4 gave the smallest map AAE with one image, ``prev``
#: and the relief read-out, and 0 with ``right`` alone by 0.8 % (docs/results.md, "The relief in
#: the drive maps").
DISTANCE_POWER = 4.0
#: Samples per geometry cell and axis when a frame is binned into the map (a 3 cm cell
#: becomes 3 x 3 samples at 1 cm, so each map cell gets the area-weighted mean of the frame).
SUPERSAMPLE = 3


#: Level each frame's shape on the shapes fused before it (``MapAccumulator(level_shapes=...)``).
LEVEL_SHAPES = True
#: The least cells two shapes must share to be levelled one on the other (a hundredth of a
#: frame's grid), enough for the levelling plane.
MIN_SHARED_CELLS = 100


def levelling_plane(d: np.ndarray, w: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(a, b, c) of the weighted least-squares plane a + b (x - mean x) + c (y - mean y) of the
    differences ``d`` between two shapes at points (x, y), weights ``w``: what levels one on the
    other. Returned with the means as (a, b, c, mean x, mean y)."""
    mx, my = float(np.mean(x)), float(np.mean(y))
    A = np.stack([np.ones(d.size), x - mx, y - my], -1)
    Aw = A * w[:, None]
    coef = np.linalg.solve(Aw.T @ A + 1e-12 * np.eye(3), Aw.T @ d)
    return np.array([*coef, mx, my])


def plane_at(coef: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The plane of ``levelling_plane`` at points (x, y)."""
    return coef[0] + coef[1] * (x - coef[3]) + coef[2] * (y - coef[4])


def distance_factor(z_m: np.ndarray, power: float = DISTANCE_POWER) -> np.ndarray:
    """(z_min / z)^p of distances z (m) ahead of the camera: 1 at the grid's near edge."""
    return (GEOMETRY_GRID.z_min / np.maximum(z_m, 1e-3)) ** power


def _frame_means(index: np.ndarray, *values: np.ndarray):
    """(unique flat cells, count per cell, per-cell mean of each value) of one frame's samples."""
    cells, inverse, count = np.unique(index, return_inverse=True, return_counts=True)
    means = [np.bincount(inverse, weights=v, minlength=cells.size) / count for v in values]
    return cells, count, means


@dataclass
class FrameMaps:
    """One frame, reconstructed, in real units (vertical frame)."""

    elevation: np.ndarray  # [164, 64] cm, NaN unseen
    uncertainty: np.ndarray  # [164, 64] cm
    scale: float  # real metres per model-world metre
    camera_height: float  # m
    gaussian_means: np.ndarray | None = None  # [N, 3] real metres, vertical frame
    gaussian_sh: np.ndarray | None = None  # [N, K, 3]
    gt: np.ndarray | None = None  # [164, 64] cm
    gt_valid: np.ndarray | None = None  # [164, 64] bool
    stereo: dict | None = None  # what the stereo sweep did to the frame (``infer.stereo``), when asked


class MapAccumulator:
    """Running sums over the map's cells (flat [R * C] arrays); frames are added one at a time."""

    def __init__(self, grid: MapGrid, sigma_floor: float = SIGMA_FLOOR_CM, supersample: int = SUPERSAMPLE,
                 sh_coeffs: int = 4, with_gt: bool = False, distance_power: float = DISTANCE_POWER,
                 level_shapes: bool | None = None):
        n = grid.rows * grid.cols
        self.grid, self.sigma_floor, self.f, self.distance_power = grid, sigma_floor, supersample, distance_power
        self.level_shapes = LEVEL_SHAPES if level_shapes is None else level_shapes
        self._cx, self._cy = grid.centres()
        self.w = np.zeros(n)  # sum of the planes' weights w0 (1 / cm^2)
        self.wh = np.zeros(n)  # sum of w0 * height (m, ENU up from the origin)
        self.whh = np.zeros(n)
        self.ws = np.zeros(n, np.float32)  # sum of w0 * shape (m: the height above the frame's own plane)
        self.w1 = np.zeros(n, np.float32)  # sum of the shapes' weights w1
        self.w1s = np.zeros(n, np.float32)  # sum of w1 * shape
        self.wwv = np.zeros(n, np.float32)  # sum of w1^2 * variance: the shapes' mean's variance is wwv / w1^2
        self.wref = np.zeros(n)  # sum of w0 * the frame's reference plane height (m)
        self.hsum = np.zeros(n)  # equal-weight sum of heights (the comparison fusion)
        self.count = np.zeros(n, np.int32)
        self.cw = np.zeros(n, np.float32)  # colour weights
        self.csh = np.zeros((n, sh_coeffs, 3), np.float32)
        self.with_gt = with_gt
        if with_gt:
            self.gsum, self.gref = np.zeros(n), np.zeros(n)
            self.gcount = np.zeros(n, np.int32)
            # the evaluation: only (frame, cell) pairs with both a prediction and GT, so that the
            # fused and the single-frame errors are over the same frames of each cell
            self.esum = np.zeros(n, np.float32)  # sum over frames of |pred - gt| (cm)
            self.ecount = np.zeros(n, np.int32)
            self.ew, self.ewp, self.ewg = np.zeros(n), np.zeros(n), np.zeros(n)  # w0, w0 pred, w0 gt planes
            self.ew1, self.ewps, self.ewgs = (np.zeros(n, np.float32) for _ in range(3))  # w1, w1 pred, w1 gt shapes
            self.ep, self.eg = np.zeros(n), np.zeros(n)  # equal-weight sums of pred and gt
            # per frame: (map cell of each grid cell's centre [nz * nx] int32, valid there [nz * nx] bool)
            self.footprints: list[tuple[np.ndarray, np.ndarray]] = []
            self.frame_relief = np.zeros(6)  # relief_sums of the frames themselves, pooled
        sub = GEOMETRY_GRID.refined(supersample)
        self._sub_x, self._sub_z = sub.centres()  # [164 f, 64 f] model-world metres
        rows, cols = np.meshgrid(np.arange(sub.nz) // supersample, np.arange(sub.nx) // supersample, indexing="ij")
        self._parent = (rows * GEOMETRY_GRID.nx + cols).ravel()
        i, j = np.meshgrid(np.arange(GEOMETRY_GRID.nz), np.arange(GEOMETRY_GRID.nx), indexing="ij")
        self._centre = ((i * supersample + supersample // 2) * sub.nx + j * supersample + supersample // 2).ravel()
        self.frames = 0

    def nbytes(self) -> int:
        """Bytes held by the map-sized sums (the memory that grows with the map)."""
        return sum(v.nbytes for k, v in vars(self).items() if isinstance(v, np.ndarray) and not k.startswith("_"))

    def _samples(self, maps: FrameMaps, pl: FramePlacement, heights_cm: np.ndarray):
        """(flat map cell, inside, height up m, reference up m) of every sample of a [164, 64] map."""
        s = maps.scale
        h = heights_cm.ravel()[self._parent]
        x, z = self._sub_x.ravel() * s, self._sub_z.ravel() * s
        B = self.grid.R_enu2map @ pl.A  # vertical frame -> map frame
        ref = np.stack([x, np.full_like(x, maps.camera_height), z], -1)
        qref = apply_rotation(B, ref) + self.grid.to_map(pl.t)
        q = qref - (np.nan_to_num(h) / 100.0)[:, None] * B[:, 1]  # h cm up: the vertical y is h / 100 m less
        idx, inside = self.grid.cell_index(q)
        return idx, inside & np.isfinite(h), q[:, 2], qref[:, 2]

    def add(self, maps: FrameMaps, pl: FramePlacement) -> dict:
        """Fuse one frame; returns its per-frame numbers (cells touched, single-frame error)."""
        idx, ok, up, ref = self._samples(maps, pl, maps.elevation)
        shape = self._shape(maps.elevation)
        sig = maps.uncertainty.ravel()[self._parent].astype(np.float64)
        var = np.nan_to_num(sig, nan=1e3) ** 2 + self.sigma_floor ** 2
        w0 = 1.0 / var
        w1 = self.distance_factor(self._sub_z.ravel() * maps.scale) * w0
        cells, _, (h, sh, r, wm, wm1) = _frame_means(idx[ok], up[ok], shape[ok], ref[ok], w0[ok], w1[ok])
        coef = self._levelling(cells, sh, wm) if self.level_shapes else None
        if coef is not None:  # its shape levelled on the map's: the plane part takes the difference
            sh = sh - self._plane(coef, cells)
            shape = shape.copy()
            shape[ok] -= self._plane(coef, idx[ok])
        self.w[cells] += wm
        self.wh[cells] += wm * h
        self.whh[cells] += wm * h * h
        self.ws[cells] += wm * sh
        self.w1[cells] += wm1
        self.w1s[cells] += wm1 * sh
        self.wwv[cells] += wm1 * wm1 / wm  # the frame's cell mean's variance: 1 / its mean w0
        self.wref[cells] += wm * r
        self.hsum[cells] += h
        self.count[cells] += 1
        out = {"cells": int(cells.size)}
        if maps.gaussian_means is not None:
            self._add_colour(maps, pl)
        if self.with_gt and maps.gt is not None:
            out["frame_aae_cm"] = self._add_gt(maps, pl, ok, up, shape, w0, w1)
        self.frames += 1
        return out

    def _levelling(self, cells: np.ndarray, shape: np.ndarray, w0: np.ndarray, w0_sum: np.ndarray | None = None,
                   shape_sum: np.ndarray | None = None, w1_sum: np.ndarray | None = None) -> np.ndarray | None:
        """The plane (``levelling_plane``) of a frame's shape (per map cell; ``w0`` its uncertainty
        weights) less the shapes fused so far (``shape_sum / w1_sum``, default the map's), over the
        cells both have, weighted by the harmonic mean of the frame's and the map's uncertainty
        weights (``w0_sum``; as ``later.level``); None where they share fewer than
        ``MIN_SHARED_CELLS``."""
        w0_sum = self.w if w0_sum is None else w0_sum
        shape_sum = self.w1s if shape_sum is None else shape_sum
        w1_sum = self.w1 if w1_sum is None else w1_sum
        W1 = w1_sum[cells].astype(np.float64)
        both = W1 > 0
        if both.sum() < MIN_SHARED_CELLS:
            return None
        c = cells[both]
        fused = shape_sum[c] / W1[both]
        W0 = w0_sum[c]
        w = w0[both] * W0 / (w0[both] + W0)
        return levelling_plane(shape[both] - fused, w, self._cx[c % self.grid.cols], self._cy[c // self.grid.cols])

    def _plane(self, coef: np.ndarray, cells: np.ndarray) -> np.ndarray:
        return plane_at(coef, self._cx[cells % self.grid.cols], self._cy[cells // self.grid.cols])

    def _shape(self, elevation_cm: np.ndarray) -> np.ndarray:
        """[samples] each sample's height (m) above its frame's own least-squares plane over
        the cells it sees (0 where it sees none, or fewer than 3 cells)."""
        return np.nan_to_num(relief(elevation_cm, np.isfinite(elevation_cm))).ravel()[self._parent] / 100.0

    def distance_factor(self, z_m: np.ndarray) -> np.ndarray:
        return distance_factor(z_m, self.distance_power)

    def _add_gt(self, maps: FrameMaps, pl: FramePlacement, ok: np.ndarray, up: np.ndarray, shape: np.ndarray,
                w0: np.ndarray, w1: np.ndarray):
        """Fuse one frame's GT like its prediction, and the evaluation's sums over the samples
        with both (``ok``, ``up``, ``shape``, ``w0``, ``w1``: the prediction's samples; the GT's
        shape is the GT less its own plane); returns the frame's AAE on its own grid (cm; None
        where no cell has both)."""
        gidx, gok, gup, gref = self._samples(maps, pl, np.where(maps.gt_valid, maps.gt, np.nan))
        gcells, _, (gh, gr) = _frame_means(gidx[gok], gup[gok], gref[gok])
        self.gsum[gcells] += gh
        self.gref[gcells] += gr
        self.gcount[gcells] += 1
        both = ok & gok
        gshape = self._shape(np.where(maps.gt_valid, maps.gt, np.nan))
        ecells, _, (eh, egh, es, egs, ew, ew1) = _frame_means(gidx[both], up[both], gup[both], shape[both],
                                                              gshape[both], w0[both], w1[both])
        if self.level_shapes:  # the GT's shapes levelled alike, on the GT's shapes fused so far
            coef = self._levelling(ecells, egs, ew, self.ew, self.ewgs, self.ew1)
            egs = egs if coef is None else egs - self._plane(coef, ecells)
        self.esum[ecells] += (100.0 * np.abs(eh - egh)).astype(np.float32)
        self.ecount[ecells] += 1
        self.ew[ecells] += ew
        self.ewp[ecells] += ew * (eh - es)
        self.ewg[ecells] += ew * (egh - egs)
        self.ew1[ecells] += ew1
        self.ewps[ecells] += ew1 * es
        self.ewgs[ecells] += ew1 * egs
        self.ep[ecells] += eh
        self.eg[ecells] += egh
        valid = maps.gt_valid & np.isfinite(maps.elevation)
        c = self._centre
        self.footprints.append((gidx[c].astype(np.int32), both[c] & valid.ravel()))
        self.frame_relief += relief_sums(maps.elevation, maps.gt, valid)
        return float(np.abs(maps.elevation - maps.gt)[valid].mean()) if valid.any() else None

    def _add_colour(self, maps: FrameMaps, pl: FramePlacement) -> None:
        n = maps.gaussian_means.shape[0]
        f = int(round(math.sqrt(n / (GEOMETRY_GRID.nz * GEOMETRY_GRID.nx))))
        gz, gx = GEOMETRY_GRID.nz * f, GEOMETRY_GRID.nx * f
        rows, cols = np.meshgrid(np.arange(gz) // f, np.arange(gx) // f, indexing="ij")
        parent = (rows * GEOMETRY_GRID.nx + cols).ravel()
        seen = np.isfinite(maps.elevation.ravel()[parent])
        sig = np.nan_to_num(maps.uncertainty.ravel()[parent].astype(np.float64), nan=1e3)
        w = self.distance_factor(maps.gaussian_means[:, 2]) / (sig ** 2 + self.sigma_floor ** 2)
        q = self.grid.to_map(pl.to_enu(maps.gaussian_means))
        idx, inside = self.grid.cell_index(q)
        keep = inside & seen
        R = self.grid.R_enu2map @ pl.A
        sh = rotate_sh_degree1(maps.gaussian_sh[keep].astype(np.float64), R)
        k = sh.shape[1]
        cells, inverse, cnt = np.unique(idx[keep], return_inverse=True, return_counts=True)
        wk = w[keep]
        wsum = np.bincount(inverse, weights=wk, minlength=cells.size)
        flat = (sh * wk[:, None, None]).reshape(len(wk), -1)
        shsum = np.stack([np.bincount(inverse, weights=flat[:, j], minlength=cells.size)
                          for j in range(flat.shape[1])], -1).reshape(-1, k, 3)
        # each frame adds its weight-averaged colour once per cell, with the mean weight
        wmean = wsum / cnt
        self.cw[cells] += wmean.astype(np.float32)
        self.csh[cells, :k] += (shsum / cnt[:, None, None]).astype(np.float32)

    def result(self) -> "FusedMap":
        shape = self.grid.shape
        seen = self.count > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            weighted = np.where(seen, self.wh / self.w, np.nan)  # the planes' weights alone
            height = weighted - self.ws / self.w + self.w1s / self.w1  # the planes, and the shapes on them
            ref = np.where(seen, self.wref / self.w, np.nan)
            var = np.maximum(self.whh / self.w - weighted ** 2, 0.0)
            fused = FusedMap(
                grid=self.grid, frames=self.frames,
                height_m=height.reshape(shape),
                elevation_cm=(100.0 * (height - ref)).astype(np.float32).reshape(shape),
                uncertainty_cm=np.where(seen, np.sqrt(self.wwv) / self.w1, np.nan).astype(np.float32).reshape(shape),
                spread_cm=np.where(self.count > 1, 100.0 * np.sqrt(var), np.nan).astype(np.float32).reshape(shape),
                count=self.count.reshape(shape).copy(),
                height_equal_m=np.where(seen, self.hsum / np.maximum(self.count, 1), np.nan).reshape(shape),
                sh=np.where((self.cw > 0)[:, None, None], self.csh / np.maximum(self.cw, 1e-12)[:, None, None],
                            np.nan).astype(np.float32).reshape(shape + self.csh.shape[1:]),
            )
            if self.with_gt and self.gcount.any():
                self._gt_result(fused, seen, ref)
        return fused

    def _gt_result(self, fused: "FusedMap", seen: np.ndarray, ref: np.ndarray) -> None:
        """The fused GT and the errors into ``fused`` (``seen``, ``ref``: the prediction's
        cells and fused reference heights, flat); called inside ``result``'s errstate."""
        shape = self.grid.shape
        gseen = self.gcount > 0
        gh = np.where(gseen, self.gsum / np.maximum(self.gcount, 1), np.nan)
        gref = np.where(seen, ref, np.where(gseen, self.gref / np.maximum(self.gcount, 1), np.nan))
        fused.gt_height_m = gh.reshape(shape)
        fused.gt_elevation_cm = (100.0 * (gh - gref)).astype(np.float32).reshape(shape)
        fused.gt_count = self.gcount.reshape(shape).copy()
        fused.single_frame_error_cm = np.where(self.ecount > 0, self.esum / np.maximum(self.ecount, 1),
                                               np.nan).astype(np.float32).reshape(shape)
        fused.single_frame_pairs = self.ecount.reshape(shape).copy()
        e = self.ecount > 0
        n_e = np.maximum(self.ecount, 1)
        planes = (self.ewp - self.ewg) / np.maximum(self.ew, 1e-300)
        shapes = (self.ewps - self.ewgs) / np.maximum(self.ew1, 1e-300)
        fused.eval_error_cm = np.where(e, 100.0 * np.abs(planes + shapes), np.nan).astype(np.float32).reshape(shape)
        fused.eval_error_equal_cm = np.where(e, 100.0 * np.abs(self.ep - self.eg) / n_e,
                                             np.nan).astype(np.float32).reshape(shape)
        fused.footprints, fused.frame_relief = self.footprints, self.frame_relief


@dataclass
class FusedMap:
    """The fused map's arrays, each [R, C] over ``grid`` (NaN where no frame saw a cell)."""

    grid: MapGrid
    frames: int
    height_m: np.ndarray  # ENU up from the origin, weighted mean
    elevation_cm: np.ndarray  # height - the fused reference plane (the plane camera_height below the cameras)
    uncertainty_cm: np.ndarray  # sqrt(sum w1^2 (sigma^2 + sigma_0^2)) / sum w1: the shapes' mean's sigma (independent frames)
    spread_cm: np.ndarray  # weighted standard deviation of the frames' heights (2+ frames)
    count: np.ndarray  # frames that saw the cell
    height_equal_m: np.ndarray  # equal-weight mean (for comparison)
    sh: np.ndarray  # [R, C, K, 3] fused SH coefficients of the Gaussians (map frame)
    gt_height_m: np.ndarray | None = None
    gt_elevation_cm: np.ndarray | None = None
    gt_count: np.ndarray | None = None
    single_frame_error_cm: np.ndarray | None = None  # per cell: mean over frames of |pred - gt|
    single_frame_pairs: np.ndarray | None = None
    eval_error_cm: np.ndarray | None = None  # |fused pred - fused gt| (cm) over the frames with both
    eval_error_equal_cm: np.ndarray | None = None  # the same with equal weights
    footprints: list | None = None  # per frame with GT: (map cell [nz * nx], valid [nz * nx]) of its grid
    frame_relief: np.ndarray | None = None  # [6] the frames' own relief_sums, pooled

    def colour(self, direction=(0.0, 0.0, -1.0)) -> np.ndarray:
        """[R, C, 3] colour in [0, 1] seen along ``direction`` (map frame; default straight down)."""
        return sh_colour(self.sh, direction)

    def accuracy(self) -> dict | None:
        """The fused map against the fused GT, beside the single frames, on the same cells and
        frames (None without GT). See ``definition`` in the result."""
        if self.gt_height_m is None:
            return None
        cells = np.isfinite(self.eval_error_cm)
        if not cells.any():
            return {"cells": 0}
        pairs = self.single_frame_pairs[cells]
        single = self.single_frame_error_cm[cells]
        multi = self.single_frame_pairs >= 2
        as_made = cells & np.isfinite(self.height_m) & np.isfinite(self.gt_height_m)
        return {
            "cells": int(cells.sum()),
            "fused_aae_cm": float(self.eval_error_cm[cells].mean()),
            "fused_equal_weights_aae_cm": float(self.eval_error_equal_cm[cells].mean()),
            "single_frame_aae_cm": float(single.mean()),
            "single_frame_aae_pairs_cm": float((single * pairs).sum() / pairs.sum()),
            "fused_rmse_cm": float(np.sqrt((self.eval_error_cm[cells] ** 2).mean())),
            "mean_frames_per_cell": float(pairs.mean()),
            "cells_two_frames_or_more": int(multi.sum()),
            "fused_aae_cm_two_frames_or_more": float(self.eval_error_cm[multi].mean()) if multi.any() else None,
            "single_frame_aae_cm_two_frames_or_more": float(self.single_frame_error_cm[multi].mean())
            if multi.any() else None,
            "map_aae_cm": float(100.0 * np.abs(self.height_m - self.gt_height_m)[as_made].mean()),
            **self.relief_accuracy(),
            "definition": "AAE (cm) of absolute heights (ENU up) per map cell, averaged over the cells where at "
                          "least one frame has both a prediction and GT, over those (frame, cell) pairs. "
                          "fused: |the frames' predictions fused as the map is (their planes and shapes with their "
                          "weights) - the GT maps placed and fused the same way (same frames, same weights)|; "
                          "fused_equal_weights: the same with "
                          "equal weights; single_frame: the mean over the frames of |that frame's prediction - "
                          "its GT| (pairs: averaged over (frame, cell) pairs instead of cells). map_aae: the "
                          "delivered map (every prediction, GT or not) against the fused GT. map_relief: "
                          "whether the potholes and humps show in the delivered map: on each frame's [164, 64] "
                          "grid, the map and the fused GT at its cells, each less its own plane there, regressed "
                          "over the cells whose GT relief exceeds 1 cm, pooled over the frames (relief_gain and "
                          "relief_corr as bevgs eval defines them); frame_relief: the same of the frames "
                          "themselves, as bevgs eval scores them.",
        }

    def relief_accuracy(self) -> dict:
        """The delivered map's relief gain and correlation on the frames' grids (see
        ``accuracy``'s definition), beside the frames' own."""
        sums = np.zeros(6)
        pred, gt = self.height_m.ravel(), self.gt_height_m.ravel()
        for cells, valid in self.footprints or []:
            p, g = 100.0 * pred[cells].reshape(GEOMETRY_GRID.shape), 100.0 * gt[cells].reshape(GEOMETRY_GRID.shape)
            ok = valid.reshape(GEOMETRY_GRID.shape) & np.isfinite(p) & np.isfinite(g)
            sums += relief_sums(np.nan_to_num(p), np.nan_to_num(g), ok)
        gain, corr = relief_regression(sums)
        frame_gain, frame_corr = relief_regression(self.frame_relief) if self.frame_relief is not None else (None, None)
        return {"map_relief_gain": gain, "map_relief_corr": corr, "map_relief_cells": int(sums[0]),
                "frame_relief_gain": frame_gain, "frame_relief_corr": frame_corr,
                "frame_relief_cells": int(self.frame_relief[0]) if self.frame_relief is not None else 0}

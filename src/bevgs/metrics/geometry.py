"""Geometry metrics, exactly as the paper measures them (docs/formulas.md, "Metrics").

Over the valid cells of each sample,

* AAE   = mean |H - H_gt|                 (cm)
* RMSE  = sqrt(mean (H - H_gt)^2)         (cm)
* >5mm  = 100 * share of cells with |H - H_gt| > 0.5 cm   (%)

each computed per sample and then averaged over samples. The distance-wise AAE
splits the 164 rows into 15 segments of 11 rows (33 cm) counted from row 0, the
far edge (the last, nearest segment has the remaining 10 rows); it is reported
near -> far. Samples without a valid cell (or a segment without one) do not
enter the average: an empty sample has no error to report.

Two diagnostics (not the paper's) split the error of a sample: ``bias_cm``, the
mean signed error, and ``plane_free_aae_cm``, the AAE left after removing the
least-squares plane a + b x + c z of the error, i.e. the error of the road's
shape once the global reference plane (height and tilt) is right (``relief`` gives a
map's shape itself: the map less its plane; ``gt_relief_cm`` in each sample's row is
the depth of the GT's deepest feature). From one image
the plane is the hard part: the camera height above the road and the road's slope
are only weakly visible, while bumps and potholes are.

Whether the potholes and humps show: over the cells whose GT relief exceeds
``RELIEF_THRESHOLD_CM`` in magnitude, pooled over the split, ``relief_gain`` is the
least-squares slope of the predicted relief (the prediction less ITS own plane, fitted over
the same valid cells) on the GT relief, and ``relief_corr`` their Pearson correlation
(``relief_regression``; both None when no cell qualifies). A map that keeps the plane and
drops the shape has gain 0; one that halves every feature, gain 0.5 and correlation 1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: Rows per distance segment and the number of segments (docs/formulas.md).
SEGMENT_ROWS = 11
N_SEGMENTS = 15
#: The ">5mm" threshold (cm).
OVER_THRESHOLD_CM = 0.5
#: ``gt_relief_cm`` is this percentile of the GT's |relief|: the depth of its deepest
#: feature, over at least 0.1 % of the valid cells (~10 cells: one stray cell does not count).
RELIEF_PERCENTILE = 99.9
#: Cells whose |GT relief| exceeds this (cm) enter ``relief_gain`` and ``relief_corr``.
RELIEF_THRESHOLD_CM = 1.0
#: A relief whose rms over the qualifying cells is below this (cm) counts as none.
RELIEF_FLAT_CM = 1e-6


def segment_slices(n_rows: int = 164, rows: int = SEGMENT_ROWS) -> list[slice]:
    """Row slices of the distance segments, FAR -> NEAR (row 0 is the far edge)."""
    return [slice(s, min(s + rows, n_rows)) for s in range(0, n_rows, rows)]


def sample_geometry_errors(pred, gt, valid) -> dict:
    """Metrics of ONE sample: pred, gt [164, 64] cm, valid [164, 64] bool.

    Returns ``aae_cm``, ``rmse_cm``, ``over_5mm_pct``, ``n_valid`` and
    ``segment_aae_cm`` (15 values, NEAR -> FAR, NaN where a segment has no valid
    cell), ``bias_cm``, ``plane_free_aae_cm`` and ``gt_relief_cm`` (the depth of the GT's
    deepest feature: ``RELIEF_PERCENTILE`` of its |relief|); the scalars are NaN when the
    sample has no valid cell.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if pred.shape != gt.shape or gt.shape != valid.shape:
        raise ValueError(f"shape mismatch: pred {pred.shape}, gt {gt.shape}, valid {valid.shape}")
    err = np.abs(pred - gt)
    n = int(valid.sum())
    if n:
        e = err[valid]
        aae, rmse, over = float(e.mean()), float(np.sqrt((e**2).mean())), float(100.0 * (e > OVER_THRESHOLD_CM).mean())
    else:
        aae = rmse = over = math.nan
    segs = []
    for sl in segment_slices(gt.shape[0]):
        m = valid[sl]
        segs.append(float(err[sl][m].mean()) if m.any() else math.nan)
    bias, plane_free = plane_diagnostics(pred - gt, valid)
    gt_relief = relief(gt, valid)
    return {"aae_cm": aae, "rmse_cm": rmse, "over_5mm_pct": over, "n_valid": n, "segment_aae_cm": segs[::-1],
            "bias_cm": bias, "plane_free_aae_cm": plane_free,
            "gt_relief_cm": float(np.nanpercentile(np.abs(gt_relief), RELIEF_PERCENTILE))
            if np.isfinite(gt_relief).any() else math.nan}


def plane_diagnostics(signed_err: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """(mean signed error, AAE after removing the error's least-squares plane in
    (row, col), which is a plane in (z, x)) over the valid cells; NaN when fewer
    than 3 cells are valid."""
    e = signed_err[valid.astype(bool)]
    resid = plane_free_residual(signed_err, valid)
    if resid is None:
        return math.nan, math.nan
    return float(e.mean()), float(np.abs(resid).mean())


def plane_free_residual(signed_err: np.ndarray, valid: np.ndarray) -> np.ndarray | None:
    """The valid cells' signed errors (row-major order, as ``signed_err[valid]``) less
    their least-squares plane in (row, col); None when fewer than 3 cells are valid."""
    rows, cols = np.nonzero(valid)
    if rows.size < 3:
        return None
    e = signed_err[rows, cols].astype(np.float64)
    A = np.stack([np.ones_like(e), rows.astype(np.float64), cols.astype(np.float64)], 1)
    coef, *_ = np.linalg.lstsq(A, e, rcond=None)
    return e - A @ coef


def relief(elevation: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[164, 64] elevation (cm) less its least-squares plane over the valid cells: the
    road's shape (potholes, humps, ruts) without its height and tilt; NaN outside the
    valid cells (everywhere when fewer than 3 are valid)."""
    valid = np.asarray(valid, dtype=bool)
    out = np.full(valid.shape, np.nan)
    resid = plane_free_residual(np.asarray(elevation, dtype=np.float64), valid)
    if resid is not None:
        out[valid] = resid
    return out


def relief_sums(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray,
                threshold_cm: float = RELIEF_THRESHOLD_CM) -> np.ndarray:
    """[6] sums (n, sum x, sum y, sum xx, sum yy, sum xy) of GT relief x and predicted relief y
    (each map less its own plane over ``valid``) over the valid cells with |x| > threshold:
    one sample's share of the pooled ``relief_regression``."""
    x, y = relief(gt, valid), relief(pred, valid)
    sel = np.isfinite(x) & np.isfinite(y) & (np.abs(x) > threshold_cm)
    x, y = x[sel], y[sel]
    return np.array([x.size, x.sum(), y.sum(), (x * x).sum(), (y * y).sum(), (x * y).sum()], dtype=np.float64)


def relief_regression(sums: np.ndarray) -> tuple[float | None, float | None]:
    """(gain, correlation) from pooled ``relief_sums``: the least-squares slope of predicted
    on GT relief, and their Pearson correlation; None where no cell (or no spread) gives one."""
    n, sx, sy, sxx, syy, sxy = (float(v) for v in sums)
    if n < 2:
        return None, None
    vx, vy, cxy = sxx - sx * sx / n, syy - sy * sy / n, sxy - sx * sy / n
    # a relief under RELIEF_FLAT_CM rms is a plane's rounding, not a shape: it correlates with nothing
    flat = n * RELIEF_FLAT_CM ** 2
    gain = cxy / vx if vx > flat else None
    corr = cxy / math.sqrt(vx * vy) if vx > flat and vy > flat else None
    return gain, corr


def _nanmean(values) -> float:
    a = np.asarray(values, dtype=np.float64)
    a = a[~np.isnan(a)]
    return float(a.mean()) if a.size else math.nan


@dataclass
class GeometryMetrics:
    """Accumulates per-sample geometry errors over a data set.

    ``update`` takes batches ([B, 164, 64] arrays or tensors) and optional names
    (frame times) and sequences; ``summary`` gives the averages, ``rows`` the
    per-sample table.
    """

    rows: list = field(default_factory=list)
    #: pooled ``relief_sums`` of every sample
    relief: np.ndarray = field(default_factory=lambda: np.zeros(6))

    def update(self, pred, gt, valid, names=None, sequences=None) -> None:
        pred, gt, valid = (_to_numpy(a) for a in (pred, gt, valid))
        if pred.ndim == 2:
            pred, gt, valid = pred[None], gt[None], valid[None]
        for i in range(pred.shape[0]):
            r = sample_geometry_errors(pred[i], gt[i], valid[i])
            self.relief = self.relief + relief_sums(pred[i], gt[i], valid[i])
            r["name"] = str(names[i]) if names is not None else str(len(self.rows))
            if sequences is not None:
                r["sequence"] = str(sequences[i])
            self.rows.append(r)

    def summary(self) -> dict:
        used = [r for r in self.rows if r["n_valid"] > 0]
        segs = np.array([r["segment_aae_cm"] for r in used], dtype=np.float64).reshape(-1, N_SEGMENTS)
        gain, corr = relief_regression(self.relief)
        return {
            "aae_cm": _nanmean([r["aae_cm"] for r in used]),
            "rmse_cm": _nanmean([r["rmse_cm"] for r in used]),
            "over_5mm_pct": _nanmean([r["over_5mm_pct"] for r in used]),
            "n_samples": len(used),
            "n_skipped_empty": len(self.rows) - len(used),
            "segment_aae_cm": [_nanmean(segs[:, k]) for k in range(N_SEGMENTS)],
            "segment_order": "near_to_far",
            "segment_rows": SEGMENT_ROWS,
            "mean_abs_bias_cm": _nanmean([abs(r["bias_cm"]) for r in used]),
            "plane_free_aae_cm": _nanmean([r["plane_free_aae_cm"] for r in used]),
            "relief_gain": gain,
            "relief_corr": corr,
            "relief_cells": int(self.relief[0]),
            "relief_threshold_cm": RELIEF_THRESHOLD_CM,
        }


def _to_numpy(a):
    if hasattr(a, "detach"):
        a = a.detach().float().cpu().numpy() if a.dtype.is_floating_point else a.detach().cpu().numpy()
    return np.asarray(a)


# ------------------------------------------------------- uncertainty calibration

#: Bins of the calibration table: deciles of the predicted spread.
CALIBRATION_BINS = 10


def _ranks(a: np.ndarray) -> np.ndarray:
    """Ranks of ``a`` (1-based), ties sharing their average rank."""
    order = np.argsort(a, kind="stable")
    sorted_a = a[order]
    first = np.r_[True, sorted_a[1:] != sorted_a[:-1]]
    group = np.cumsum(first) - 1
    starts = np.flatnonzero(first)
    ends = np.r_[starts[1:], a.size]
    avg = (starts + ends + 1) / 2.0  # average of the 1-based positions start+1 .. end
    ranks = np.empty(a.size, dtype=np.float64)
    ranks[order] = avg[group]
    return ranks


def spearman_rho(x: np.ndarray, y: np.ndarray) -> float | None:
    """Spearman's rank correlation of two samples (None when either is constant)."""
    x, y = np.asarray(x, np.float64).ravel(), np.asarray(y, np.float64).ravel()
    if x.size < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    rx, ry = _ranks(x), _ranks(y)
    return float(np.corrcoef(rx, ry)[0, 1])


class UncertaintyCalibration:
    """Does the predicted spread rank the errors? Collects (spread, |error|) over the
    valid cells of every sample (``update``, one sample [164, 64] or a batch [B, 164, 64]).

    ``summary()`` gives Spearman's rho over all cells (``spearman_rho``, the headline)
    and the mean |error| and spread per decile of the spread (None for a constant
    spread), and two views of what it ranks:

    * ``frame_spearman_rho``: the mean over samples of rho within one sample, i.e.
      whether the spread says which cells of a map to trust;
    * ``plane_free_spearman_rho``: rho over all cells against the error less its
      sample's least-squares plane, the shape error the offset bins can know about.

    They differ from the headline when most of the error is each frame's plane
    (``studies/geometry_floor.py``): shared by all cells of a frame, it is ranked only by
    a spread that knows which frames are off."""

    def __init__(self):
        self.spread: list[np.ndarray] = []
        self.error: list[np.ndarray] = []
        self.plane_free_error: list[np.ndarray] = []

    def update(self, pred, unc, gt, valid) -> None:
        p, u, g, v = (_to_numpy(a) for a in (pred, unc, gt, valid))
        if p.ndim == 2:
            p, u, g, v = p[None], u[None], g[None], v[None]
        for pi, ui, gi, vi in zip(p, u, g, v):
            vi = vi.astype(bool)
            if not vi.any():
                continue
            self.spread.append(ui[vi].astype(np.float32))
            self.error.append(np.abs(pi[vi] - gi[vi]).astype(np.float32))
            resid = plane_free_residual(pi - gi, vi)
            self.plane_free_error.append(np.abs(resid).astype(np.float32) if resid is not None
                                         else np.full(int(vi.sum()), np.nan, np.float32))

    def summary(self) -> dict:
        s = np.concatenate(self.spread) if self.spread else np.zeros(0, np.float32)
        e = np.concatenate(self.error) if self.error else np.zeros(0, np.float32)
        rho = spearman_rho(s, e)
        if rho is None:
            return {"spearman_rho": None, "frame_spearman_rho": None, "plane_free_spearman_rho": None,
                    "deciles": None, "n_cells": int(s.size)}
        edges = np.quantile(s, np.linspace(0, 1, CALIBRATION_BINS + 1))
        which = np.clip(np.searchsorted(edges, s, side="right") - 1, 0, CALIBRATION_BINS - 1)
        deciles = [{"spread_cm": float(s[which == k].mean()), "abs_error_cm": float(e[which == k].mean()),
                    "n_cells": int((which == k).sum())} for k in range(CALIBRATION_BINS) if (which == k).any()]
        per_frame = [spearman_rho(si, ei) for si, ei in zip(self.spread, self.error)]
        per_frame = [r for r in per_frame if r is not None]
        pf = np.concatenate(self.plane_free_error)
        keep = ~np.isnan(pf)
        return {"spearman_rho": rho, "frame_spearman_rho": float(np.mean(per_frame)) if per_frame else None,
                "plane_free_spearman_rho": spearman_rho(s[keep], pf[keep]), "deciles": deciles,
                "n_cells": int(s.size)}

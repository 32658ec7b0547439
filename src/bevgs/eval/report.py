"""The files an evaluation writes, shared by the geometry and the full-model reports.

* ``metrics.json``  ``aae_cm``, ``rmse_cm``, ``over_5mm_pct``, ``n_samples``,
  ``segment_aae_cm`` (15 values, near -> far), the diagnostics
  ``mean_abs_bias_cm`` and ``plane_free_aae_cm`` (``bevgs.metrics.geometry``) and
  where they came from
* ``per_sample.csv`` one row per frame (time, sequence, valid cells, the three
  metrics, bias and plane-free AAE, the GT's deepest relief, the 15 segment AAEs near -> far)
* ``segment_aae.png`` the distance-wise AAE
* ``uncertainty_calibration.png`` mean |error| against the predicted spread per decile of
  the spread, and ``uncertainty_calibration`` in ``metrics.json`` (Spearman's rho of
  spread and |error| over the valid cells; within each frame, averaged; against the
  error less each frame's plane; the deciles); for models with an uncertainty. With
  ``--track-plane`` the uncertainty is the model's spread and the track plane's sd
  together (``bevgs.eval.loop``), and ``offset_bin_calibration`` is the spread alone
* ``examples/{best,median,worst}_<time>.png`` input image, GT, prediction,
  error and uncertainty maps of the frames with the lowest, median and highest AAE
* ``examples/relief_<time>.png`` the frame with the deepest feature (the largest
  ``gt_relief_cm``; relief = the map less its plane, ``bevgs.metrics.geometry.relief``):
  input image, GT relief, predicted relief and their difference, on one scale, so
  potholes and humps show whether or not the plane is right
"""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import numpy as np

from .. import __version__
from ..fileio import atomic_save_figure, atomic_write_csv, atomic_write_text
from ..frames import GEOMETRY_GRID
from ..metrics import N_SEGMENTS, SEGMENT_ROWS
from ..metrics.geometry import relief
from .loop import Predictions

#: E|e| / sd of a zero-mean Gaussian error: sqrt(2 / pi).
GAUSSIAN_MEAN_ABS = math.sqrt(2.0 / math.pi)

#: Columns of ``per_sample.csv``.
PER_SAMPLE_COLUMNS = (["index", "time", "sequence", "n_valid", "aae_cm", "rmse_cm", "over_5mm_pct", "bias_cm",
                       "plane_free_aae_cm", "gt_relief_cm"] + [f"seg{k + 1:02d}_aae_cm" for k in range(N_SEGMENTS)])


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def pick_examples(rows, key: str = "aae_cm", higher_is_better: bool = False) -> dict[str, int]:
    """Row positions of the best, median and worst rows by ``key`` (rows whose value is
    finite: frames with valid cells, views with splatted pixels)."""
    idx = [i for i, r in enumerate(rows) if r[key] is not None and math.isfinite(r[key])]
    if not idx:
        return {}
    order = sorted(idx, key=lambda i: -rows[i][key] if higher_is_better else rows[i][key])
    return {"best": order[0], "median": order[len(order) // 2], "worst": order[-1]}


def write_per_sample_csv(path, rows) -> None:
    atomic_write_csv(path, PER_SAMPLE_COLUMNS,
                     ([i, r["name"], r.get("sequence", ""), r["n_valid"], r["aae_cm"], r["rmse_cm"],
                       r["over_5mm_pct"], r["bias_cm"], r["plane_free_aae_cm"], r["gt_relief_cm"], *r["segment_aae_cm"]]
                      for i, r in enumerate(rows)))


def segment_distances() -> list[float]:
    """Centre distance z (m) of each of the 15 segments, near -> far."""
    z = GEOMETRY_GRID.z_centres()
    far_to_near = [float(z[s:s + SEGMENT_ROWS].mean()) for s in range(0, len(z), SEGMENT_ROWS)]
    return far_to_near[::-1]


def segment_figure(series: dict[str, list[float]]):
    """Distance-wise AAE (near -> far) of each named series, one line each."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    d = segment_distances()
    for name, seg in series.items():
        ax.plot(d, seg, marker="o", label=name)
    ax.set_xlabel("distance z (m), near to far")
    ax.set_ylabel("AAE (cm)")
    ax.set_title("Distance-wise AAE (15 segments of 33 cm)")
    ax.grid(alpha=0.3)
    ax.set_ylim(bottom=0)
    if len(series) > 1:
        ax.legend()
    fig.tight_layout()
    return fig


def map_panels_figure(image, panels, title):
    """The input image beside BEV maps on the ROI, one panel each: ``panels`` is a list of
    (array [164, 64], title, colour map, vmin, vmax); NaN cells are grey."""
    plt = _plt()
    g = GEOMETRY_GRID
    extent = (g.x_min, g.x_max, g.z_min, g.z_max)  # row 0 (top) is the far edge
    fig, axes = plt.subplots(1, 1 + len(panels), figsize=(5 + 2.5 * len(panels), 4.6), dpi=100,
                             gridspec_kw={"width_ratios": [2.6] + [1] * len(panels)})
    axes[0].imshow(np.clip(image.transpose(1, 2, 0), 0, 1))
    axes[0].set_title("input")
    axes[0].axis("off")
    for ax, (arr, name, cmap, vmin, vmax) in zip(axes[1:], panels):
        cm = plt.get_cmap(cmap).with_extremes(bad="0.85")  # cells without valid GT: grey, not a colour of the scale
        im = ax.imshow(arr, extent=extent, cmap=cm, vmin=vmin, vmax=vmax, aspect="equal")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("x (m)")
        fig.colorbar(im, ax=ax, fraction=0.08)
    axes[1].set_ylabel("z (m)")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def example_figure(image, gt, valid, pred, unc, title):
    """Input image, GT, prediction, |error| and uncertainty maps of one frame."""
    gt_m = np.where(valid, gt, np.nan)
    err = np.where(valid, np.abs(pred - gt), np.nan)
    finite = gt[valid] if valid.any() else pred.ravel()
    lo, hi = np.percentile(np.concatenate([finite, pred.ravel()]), [1, 99])
    return map_panels_figure(image, [
        (gt_m, "GT elevation (cm)", "terrain", lo, hi), (pred, "predicted (cm)", "terrain", lo, hi),
        (err, "|error| (cm)", "magma", 0, max(1.0, float(np.nanpercentile(err, 99)) if valid.any() else 1.0)),
        (unc, "uncertainty (cm)", "viridis", 0, max(0.5, float(np.percentile(unc, 99))))], title)


def relief_figure(image, gt, valid, pred, title):
    """Input image, GT relief, predicted relief (each map less its own plane over the valid
    cells) and predicted less GT relief, on one symmetric scale (cm)."""
    gt_r, pred_r = relief(gt, valid), relief(pred, valid)
    lim = max(0.5, float(np.nanpercentile(np.abs(gt_r), 99.5)) if valid.any() else 0.5)
    return map_panels_figure(image, [(gt_r, "GT relief (cm)", "RdBu_r", -lim, lim),
                                     (pred_r, "predicted relief (cm)", "RdBu_r", -lim, lim),
                                     (pred_r - gt_r, "predicted - GT relief (cm)", "RdBu_r", -lim, lim)], title)


def novel_view_figure(real, rendered, mask, title: str):
    """Side-by-side real | rendered | |error| (mean over RGB, unsplatted pixels grey)."""
    plt = _plt()
    real = np.clip(real.transpose(1, 2, 0), 0, 1)
    rend = np.clip(rendered.transpose(1, 2, 0), 0, 1)
    err = np.where(mask, np.abs(rend - real).mean(-1), np.nan)
    fig, axes = plt.subplots(1, 3, figsize=(15, 3.4), dpi=100)
    axes[0].imshow(real)
    axes[0].set_title("real")
    axes[1].imshow(rend)
    axes[1].set_title("rendered (predicted Gaussians)")
    cm = plt.get_cmap("magma").with_extremes(bad="0.6")
    vmax = float(np.nanpercentile(err, 99)) if mask.any() else 1.0
    im = axes[2].imshow(err, cmap=cm, vmin=0, vmax=max(vmax, 0.05))
    axes[2].set_title("|error| over the splatted region")
    fig.colorbar(im, ax=axes[2], fraction=0.03)
    for ax in axes:
        ax.axis("off")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def calibration_figure(calibration: dict, label: str, bins: dict | None = None):
    """Mean |error| against the mean predicted spread, per decile of the spread; with
    ``bins`` (the spread alone, where the plane's sd was added to it) that curve beside."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(4.6, 4), dpi=120)
    curves = [(calibration, label if bins is None else f"{label}: spread + plane sd")]
    if bins is not None and bins.get("deciles"):
        curves.append((bins, f"{label}: spread alone (rho {bins['spearman_rho']:.2f})"))
    top = 0.0
    for cal, name in curves:
        s, e = [r["spread_cm"] for r in cal["deciles"]], [r["abs_error_cm"] for r in cal["deciles"]]
        ax.plot(s, e, marker="o", label=textwrap.fill(name, 60))  # a long label wrapped to the figure
        top = max(top, max(s), max(e))
    top *= 1.05
    ax.plot([0, top], [0, top], color="0.6", lw=0.8, ls="--", label="|error| = sd")
    ax.plot([0, top], [0, GAUSSIAN_MEAN_ABS * top], color="0.6", lw=0.8, ls=":",
            label=f"|error| = {GAUSSIAN_MEAN_ABS:.2f} sd (a Gaussian's)")
    ax.set_xlabel("predicted sd (cm), decile mean")
    ax.set_ylabel("|error| (cm), decile mean")
    title = f"Uncertainty calibration: Spearman rho {calibration['spearman_rho']:.2f}"
    extra = [f"{name} {calibration[key]:.2f}" for key, name in
             (("frame_spearman_rho", "within frames"), ("plane_free_spearman_rho", "plane-free"))
             if calibration.get(key) is not None]
    ax.set_title(title + (f"\n({', '.join(extra)})" if extra else ""), fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def write_geometry_report(out, pred: Predictions, dataset, meta: dict, label: str = "model",
                          examples: bool = True) -> dict:
    """Write ``metrics.json`` (the summary, ``meta`` and the bevgs version),
    ``per_sample.csv``, ``segment_aae.png``, ``uncertainty_calibration.png`` (models with
    an uncertainty) and the example figures; returns the report."""
    out = Path(out)
    acc = pred.geometry
    summary = acc.summary()
    calibration = pred.calibration.summary() if pred.calibration is not None else None
    report = {**summary, "segment_distance_m": segment_distances(), **meta, "bevgs_version": __version__}
    if calibration is not None:
        report["uncertainty_calibration"] = calibration
        if pred.bin_calibration is not None:
            calibration["uncertainty"] = "the offset bins' spread and the track plane's sd, root sum of squares"
            report["offset_bin_calibration"] = pred.bin_calibration.summary()
    atomic_write_text(out / "metrics.json", json.dumps(report, indent=2) + "\n")
    write_per_sample_csv(out / "per_sample.csv", acc.rows)
    plt = _plt()
    fig = segment_figure({label: summary["segment_aae_cm"]})
    atomic_save_figure(out / "segment_aae.png", fig)
    plt.close(fig)
    if calibration is not None and calibration["deciles"]:
        fig = calibration_figure(calibration, label, report.get("offset_bin_calibration"))
        atomic_save_figure(out / "uncertainty_calibration.png", fig)
        plt.close(fig)
    for kind, i in (pick_examples(acc.rows) if examples else {}).items():
        s = dataset[i]
        r = acc.rows[i]
        fig = example_figure(s["image"].numpy(), s["ele_gt"].numpy(), s["valid"].numpy(), pred.elevation[i],
                             pred.uncertainty[i], f"{label}: {kind} frame {r['name']} (AAE {r['aae_cm']:.2f} cm, "
                             f"RMSE {r['rmse_cm']:.2f} cm, >5mm {r['over_5mm_pct']:.1f} %)")
        atomic_save_figure(out / "examples" / f"{kind}_{r['name']}.png", fig)
        plt.close(fig)
    deepest = pick_examples(acc.rows, "gt_relief_cm", higher_is_better=True).get("best") if examples else None
    if deepest is not None:
        s = dataset[deepest]
        r = acc.rows[deepest]
        fig = relief_figure(s["image"].numpy(), s["ele_gt"].numpy(), s["valid"].numpy(), pred.elevation[deepest],
                            f"{label}: the deepest feature, frame {r['name']} (GT relief {r['gt_relief_cm']:.1f} "
                            f"cm; plane-free AAE {r['plane_free_aae_cm']:.2f} cm)")
        atomic_save_figure(out / "examples" / f"relief_{r['name']}.png", fig)
        plt.close(fig)
    return report

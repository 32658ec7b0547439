"""Evaluation of geometry models with the paper's protocol (SPEC section 5).

``run_geometry_eval`` is what ``bevgs eval`` calls. It writes into ``DIR``:

* ``metrics.json``  ``aae_cm``, ``rmse_cm``, ``over_5mm_pct``, ``n_samples``,
  ``segment_aae_cm`` (15 values, near -> far), the diagnostics
  ``mean_abs_bias_cm`` and ``plane_free_aae_cm`` (``bevgs.metrics``) and where
  they came from
* ``per_sample.csv`` one row per frame (time, sequence, valid cells, the three
  metrics, bias and plane-free AAE, the 15 segment AAEs near -> far)
* ``segment_aae.png`` the distance-wise AAE
* ``examples/{best,median,worst}_<time>.png`` input image, GT, prediction,
  error and uncertainty maps of the frames with the lowest, median and highest AAE
* ``config.json`` the preset the model ran with
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from . import __version__
from .config import Config, get_preset
from .frames import GEOMETRY_GRID
from .io import atomic_save_figure, atomic_write_text
from .metrics import N_SEGMENTS, SEGMENT_ROWS, GeometryMetrics


def load_geometry_model(run_or_file, device="cpu", expected_preset: str | None = None):
    """(model in eval mode, Config, checkpoint dict) of a geometry run or checkpoint file."""
    from .model import build_geometry_model
    from .train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run_or_file, expected_preset=expected_preset, branch="geometry", map_location="cpu")
    cfg: Config = ckpt["config"]
    arch = ckpt.get("meta", {}).get("arch", "bevgs")
    cfg.model.pretrained = False  # the checkpoint has the weights
    model = build_geometry_model(arch, cfg.model, cfg.data.input_size)
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


@torch.no_grad()
def predict_geometry(model: nn.Module, dataset, device="cpu", batch_size: int = 4, progress: bool = True):
    """Run ``model`` over ``dataset`` -> (GeometryMetrics, elevation [N, 164, 64], uncertainty [N, 164, 64]).

    Per-sample rows carry ``name`` (the frame time) and ``sequence``.
    """
    from tqdm import tqdm

    model.eval()
    acc = GeometryMetrics()
    preds, uncs = [], []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    for batch in tqdm(loader, desc="eval", unit="batch", disable=not progress):
        img = batch["image"].to(device)
        out = model(img, batch["K"].to(device), batch["R_vert2cam"].to(device))
        ele = out["elevation"].float().cpu()
        acc.update(ele, batch["ele_gt"], batch["valid"], names=batch.get("time"))
        for r, seq in zip(acc.rows[-len(ele):], batch.get("sequence", [""] * len(ele))):
            r["sequence"] = str(seq)
        preds.append(ele.numpy())
        uncs.append(out.get("uncertainty", torch.zeros_like(ele)).float().cpu().numpy())
    if not preds:
        raise ValueError("the evaluation split is empty")
    return acc, np.concatenate(preds), np.concatenate(uncs)


# ------------------------------------------------------------------ outputs


def _per_sample_csv(rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["index", "time", "sequence", "n_valid", "aae_cm", "rmse_cm", "over_5mm_pct", "bias_cm",
                "plane_free_aae_cm"] + [f"seg{k + 1:02d}_aae_cm" for k in range(N_SEGMENTS)])

    def fmt(v):
        return "" if isinstance(v, float) and math.isnan(v) else (f"{v:.6f}" if isinstance(v, float) else v)

    for i, r in enumerate(rows):
        w.writerow([i, r["name"], r.get("sequence", ""), r["n_valid"], fmt(r["aae_cm"]), fmt(r["rmse_cm"]),
                    fmt(r["over_5mm_pct"]), fmt(r["bias_cm"]), fmt(r["plane_free_aae_cm"])]
                   + [fmt(v) for v in r["segment_aae_cm"]])
    return buf.getvalue()


def segment_distances() -> list[float]:
    """Centre distance z (m) of each of the 15 segments, near -> far."""
    z = GEOMETRY_GRID.z_centres()
    far_to_near = [float(z[s:s + SEGMENT_ROWS].mean()) for s in range(0, len(z), SEGMENT_ROWS)]
    return far_to_near[::-1]


def _segment_figure(series: dict[str, list[float]]):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def _example_figure(image, gt, valid, pred, unc, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = GEOMETRY_GRID
    extent = (g.x_min, g.x_max, g.z_min, g.z_max)  # row 0 (top) is the far edge
    gt_m = np.where(valid, gt, np.nan)
    err = np.where(valid, np.abs(pred - gt), np.nan)
    finite = gt[valid] if valid.any() else pred.ravel()
    lo, hi = np.percentile(np.concatenate([finite, pred.ravel()]), [1, 99])
    fig, axes = plt.subplots(1, 5, figsize=(15, 4.6), dpi=100, gridspec_kw={"width_ratios": [2.6, 1, 1, 1, 1]})
    axes[0].imshow(np.clip(image.transpose(1, 2, 0), 0, 1))
    axes[0].set_title("input")
    axes[0].axis("off")
    panels = [(gt_m, "GT elevation (cm)", "terrain", lo, hi), (pred, "predicted (cm)", "terrain", lo, hi),
              (err, "|error| (cm)", "magma", 0, max(1.0, float(np.nanpercentile(err, 99)) if valid.any() else 1.0)),
              (unc, "uncertainty (cm)", "viridis", 0, max(0.5, float(np.percentile(unc, 99))))]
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


def pick_examples(rows) -> dict[str, int]:
    """Indices of the best, median and worst frames by AAE (frames with valid cells)."""
    idx = [i for i, r in enumerate(rows) if r["n_valid"] > 0]
    if not idx:
        return {}
    order = sorted(idx, key=lambda i: rows[i]["aae_cm"])
    return {"best": order[0], "median": order[len(order) // 2], "worst": order[-1]}


def write_geometry_report(out, acc: GeometryMetrics, preds, uncs, dataset, meta: dict, label: str = "model",
                          examples: bool = True) -> dict:
    out = Path(out)
    summary = acc.summary()
    report = {**summary, "segment_distance_m": segment_distances(), **meta, "bevgs_version": __version__}
    atomic_write_text(out / "metrics.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / "per_sample.csv", _per_sample_csv(acc.rows))
    import matplotlib.pyplot as plt

    fig = _segment_figure({label: summary["segment_aae_cm"]})
    atomic_save_figure(out / "segment_aae.png", fig)
    plt.close(fig)
    for kind, i in (pick_examples(acc.rows) if examples else {}).items():
        s = dataset[i]
        r = acc.rows[i]
        fig = _example_figure(s["image"].numpy(), s["ele_gt"].numpy(), s["valid"].numpy(), preds[i], uncs[i],
                              f"{label}: {kind} frame {r['name']} (AAE {r['aae_cm']:.2f} cm, "
                              f"RMSE {r['rmse_cm']:.2f} cm, >5mm {r['over_5mm_pct']:.1f} %)")
        atomic_save_figure(out / "examples" / f"{kind}_{r['name']}.png", fig)
        plt.close(fig)
    return report


def run_geometry_eval(data_root, out, ckpt=None, baseline: str | None = None, preset: str | None = None,
                      split: str = "test", device: str = "cpu", batch_size: int = 4, progress: bool = True,
                      limit: int | None = None, examples: bool = True) -> dict:
    """Evaluate a trained run/checkpoint (``ckpt``) or a parameter-free baseline
    (``baseline='flat'``, at ``preset``) on ``split`` and write the report to ``out``."""
    from .model import build_geometry_model
    from .train.geometry import open_split

    if (ckpt is None) == (baseline is None):
        raise ValueError("give exactly one of --ckpt RUN_OR_FILE or --baseline flat")
    if ckpt is not None:
        model, cfg, ck = load_geometry_model(ckpt, device=device, expected_preset=preset)
        meta = {"checkpoint": ck["path"], "arch": ck.get("meta", {}).get("arch", "bevgs"), "epoch": ck["epoch"],
                "step": ck["step"], "train_time_s": ck.get("train_time_s")}
    else:
        if baseline != "flat":
            raise ValueError(f"unknown baseline {baseline!r}: only 'flat' needs no training "
                             "(train the RoadBEV-style one with 'bevgs train geometry --arch roadbev')")
        cfg = get_preset(preset or "cpu")
        cfg.model.pretrained = False
        model = build_geometry_model("flat", cfg.model, cfg.data.input_size).to(device).eval()
        meta = {"checkpoint": None, "arch": "flat"}
    dataset = open_split(data_root, cfg, split, limit=limit)
    acc, preds, uncs = predict_geometry(model, dataset, device=device, batch_size=batch_size, progress=progress)
    cfg.save(Path(out) / "config.json")
    meta.update({"preset": cfg.preset, "split": split, "data_root": str(data_root)})
    return write_geometry_report(out, acc, preds, uncs, dataset, meta, label=meta["arch"], examples=examples)

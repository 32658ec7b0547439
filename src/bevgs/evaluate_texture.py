"""Evaluation of a full BEV-GS model (a texture run): geometry metrics plus novel views.

``run_full_eval`` is what ``bevgs eval --ckpt TEXTURE_RUN`` calls. On top of the
geometry report of ``bevgs.evaluate`` (same files, same keys) it renders every
test frame's predicted Gaussians into two novel views,

* ``right`` - the other camera of the stereo pair (baseline ~0.12 m),
* ``next``  - the next frame's left camera (SPEC section 3's relative pose;
  frames without a next frame in their chunk are left out of this view),

and scores them against the real images over the splatted region. It adds to
``metrics.json``: ``right`` and ``next``, each {``psnr``, ``ssim``, ``lpips``
(null, with ``lpips_unavailable`` saying why, when LPIPS' backbone weights are
not on disk), ``n_samples``, ``splat_fraction``}; and writes ``novel_view.csv``
(per frame and view) and ``examples/novel_<view>_<best|median|worst>_<time>.png``
(real, rendered and error images side by side, frames picked by PSNR).
"""

from __future__ import annotations

import copy
import csv
import io
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from .io import atomic_save_figure, atomic_write_text
from .losses import splat_mask

NOVEL_VIEWS = ("right", "next")


def checkpoint_branch(run_or_file) -> str | None:
    """The branch ("geometry", "texture") a checkpoint was trained for."""
    from .train.checkpoint import load_checkpoint

    return load_checkpoint(run_or_file, map_location="cpu").get("branch")


def load_bevgs(run_or_file, device="cpu", expected_preset: str | None = None):
    """(BEVGS in eval mode, Config, checkpoint dict) of a texture run or checkpoint file;
    ``None`` or a ``.safetensors`` model file: that model file (None = the shipped model)."""
    if run_or_file is None or str(run_or_file).endswith(".safetensors"):
        from .shipped import load_model, shipped_model_path

        model, cfg, info = load_model(run_or_file, expected_preset=expected_preset, device=device)
        path = str(run_or_file or shipped_model_path())
        return model, cfg, {"path": path, "epoch": None, "step": None, "train_time_s": None,
                            "meta": {"texture_arch": model.texture_arch, **info.get("train_meta", {})}}
    from .model import build_geometry_model
    from .model.bevgs import BEVGS
    from .train.checkpoint import load_checkpoint

    ckpt = load_checkpoint(run_or_file, expected_preset=expected_preset, branch="texture", map_location="cpu")
    cfg = ckpt["config"]
    meta = ckpt.get("meta", {})
    build_cfg = copy.deepcopy(cfg.model)
    build_cfg.pretrained = False  # every weight is in the checkpoint
    geometry = build_geometry_model(meta.get("geometry_arch", "bevgs"), build_cfg, cfg.data.input_size)
    model = BEVGS(build_cfg, cfg.data.input_size, geometry=geometry, texture_arch=meta.get("texture_arch", "bevgs"))
    model.load_state_dict(ckpt["model"])
    return model.to(device).eval(), cfg, ckpt


@torch.no_grad()
def predict_views(model: nn.Module, batch: dict, views=("left",) + NOVEL_VIEWS, backend: str = "auto"):
    """Model output and renders of ``views`` of one batch -> (out, rgb [B, V, 3, H, W], alpha [B, V, H, W])."""
    from .model.bevgs import render_views

    out = model(batch["image"], batch["K"], batch["R_vert2cam"])
    rgb, alpha = render_views(out["gaussians"], batch, views, backend=backend)
    return out, rgb.clamp(0, 1), alpha


def _novel_csv(rows: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["view", "index", "time", "psnr", "ssim", "lpips", "splat_fraction"])
    f = lambda v: "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.6f}"  # noqa: E731
    for view, rs in rows.items():
        for r in rs:
            w.writerow([view, r["index"], r["name"], f(r["psnr"]), f(r["ssim"]), f(r["lpips"]),
                        f(r["splat_fraction"])])
    return buf.getvalue()


def novel_view_figure(real, rendered, mask, title: str):
    """Side-by-side real | rendered | |error| (mean over RGB, unsplatted pixels grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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


def pick_by_psnr(rows) -> dict[str, int]:
    """Row positions of the best, median and worst frames by PSNR."""
    idx = [i for i, r in enumerate(rows) if math.isfinite(r["psnr"])]
    if not idx:
        return {}
    order = sorted(idx, key=lambda i: -rows[i]["psnr"])
    return {"best": order[0], "median": order[len(order) // 2], "worst": order[-1]}


def run_full_eval(data_root, out, ckpt, preset: str | None = None, split: str = "test", device="cpu",
                  batch_size: int = 4, progress: bool = True, limit: int | None = None,
                  lpips_weights: str | None = None, backend: str = "auto") -> dict:
    """Evaluate a texture run: geometry metrics + novel-view PSNR/SSIM/LPIPS; write the report to ``out``."""
    from tqdm import tqdm

    from .evaluate import write_geometry_report
    from .image_metrics import LPIPSMetric, NovelViewMetrics
    from .metrics import GeometryMetrics
    from .model.bevgs import target_views
    from .train.texture import open_texture_split
    from .train.trainer import move_to

    out = Path(out)
    model, cfg, ck = load_bevgs(ckpt, device=device, expected_preset=preset)
    dataset = open_texture_split(data_root, cfg, split, with_next=True, limit=limit)
    lp = LPIPSMetric(device=device, weights=lpips_weights)
    nv = NovelViewMetrics(lpips=lp, views=NOVEL_VIEWS)
    acc = GeometryMetrics()
    preds, uncs = [], []
    index = {v: [] for v in NOVEL_VIEWS}
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    start = 0
    for batch in tqdm(loader, desc="eval", unit="batch", disable=not progress):
        batch = move_to(batch, device)
        o, rgb, alpha = predict_views(model, batch, backend=backend)
        ele = o["elevation"].float().cpu()
        acc.update(ele, batch["ele_gt"].cpu(), batch["valid"].cpu(), names=batch.get("time"))
        for r, seq in zip(acc.rows[-len(ele):], batch["sequence"]):
            r["sequence"] = str(seq)
        preds.append(ele.numpy())
        uncs.append(o["uncertainty"].float().cpu().numpy())
        target = target_views(batch, ("left",) + NOVEL_VIEWS).to(rgb)
        masks = splat_mask(alpha)
        B = rgb.shape[0]
        names = list(batch["time"])
        keep = {"right": torch.ones(B, dtype=torch.bool, device=rgb.device), "next": batch["has_next"].bool()}
        for v, view in enumerate(NOVEL_VIEWS, start=1):
            k = keep[view]
            if k.any():
                nv.update(view, rgb[k, v].cpu(), target[k, v].cpu(), masks[k, v].cpu(),
                          names=[n for n, kk in zip(names, k.tolist()) if kk])
                index[view] += [start + i for i in range(B) if bool(k[i])]
        start += B
    if not preds:
        raise ValueError("the evaluation split is empty")
    summary = nv.summary()
    rows = {v: [dict(r, index=i) for r, i in zip(nv.rows[v], index[v])] for v in NOVEL_VIEWS}
    meta = ck.get("meta", {})
    report_meta = {
        "checkpoint": ck["path"], "arch": "bevgs-full", "texture_arch": meta.get("texture_arch", "bevgs"),
        "geometry_run": meta.get("geometry_run"), "epoch": ck["epoch"], "step": ck["step"],
        "train_time_s": ck.get("train_time_s"), "preset": cfg.preset, "split": split, "data_root": str(data_root),
        "texture_grid": list(model.texture.texture_grid.shape), "gaussian_grid": list(model.gaussian_grid.shape),
        "texture_pretrained": meta.get("texture_pretrained"),
        "novel_view_region": "splatted pixels (rendered alpha >= 0.5)",
        **{v: summary[v] for v in NOVEL_VIEWS},
    }
    cfg.save(out / "config.json")
    report = write_geometry_report(out, acc, np.concatenate(preds), np.concatenate(uncs), dataset, report_meta,
                                   label=f"BEV-GS ({report_meta['texture_arch']})")
    atomic_write_text(out / "novel_view.csv", _novel_csv(rows))
    _write_examples(out, model, dataset, rows, device, backend)
    return report


def _write_examples(out: Path, model, dataset, rows: dict, device, backend: str) -> None:
    import matplotlib.pyplot as plt

    from .model.bevgs import target_views
    from .train.trainer import move_to

    slot = {"right": 1, "next": 2}
    for view in NOVEL_VIEWS:
        for kind, pos in pick_by_psnr(rows[view]).items():
            r = rows[view][pos]
            batch = move_to(torch.utils.data.default_collate([dataset[r["index"]]]), device)
            _, rgb, alpha = predict_views(model, batch, ("left",) + NOVEL_VIEWS, backend=backend)
            real = target_views(batch, ("left",) + NOVEL_VIEWS)[0, slot[view]].cpu().numpy()
            mask = splat_mask(alpha)[0, slot[view]].cpu().numpy()
            lp = "n/a" if r["lpips"] is None else f"{r['lpips']:.3f}"
            fig = novel_view_figure(real, rgb[0, slot[view]].cpu().numpy(), mask,
                                    f"{view} view, {kind} frame {r['name']}: PSNR {r['psnr']:.2f} dB, "
                                    f"SSIM {r['ssim']:.3f}, LPIPS {lp}")
            atomic_save_figure(out / "examples" / f"novel_{view}_{kind}_{r['name']}.png", fig)
            plt.close(fig)

"""Evaluation of a full BEV-GS model: the geometry metrics plus novel views.

``run_full_eval`` is what ``bevgs eval`` calls for a full model (a texture run, a
model file, the shipped model). On top of the geometry report (``bevgs.eval.report``:
same files, same keys) it renders every test frame's predicted Gaussians into two
novel views,

* ``right`` - the other camera of the stereo pair (baseline ~0.12 m),
* ``next``  - the next frame's left camera (the relative pose of docs/formulas.md;
  frames without a next frame in their chunk are left out of this view),

and scores them against the real images over the splatted region. It adds to
``metrics.json``: ``right`` and ``next``, each {``psnr``, ``ssim``, ``lpips``
(null, with ``lpips_unavailable`` saying why, when LPIPS' backbone weights are
not on disk), ``n_samples``, ``splat_fraction``}; and writes ``novel_view.csv``
(per frame and view) and ``examples/novel_<view>_<best|median|worst>_<time>.png``
(real, rendered and error images side by side, frames picked by PSNR).

Beside the model's scores it puts the ``warp`` baseline's (``metrics.json``:
``warp`` {``right``, ``next``}): the left image warped through the car plane into
each view (``bevgs.model.warp``), with no learning, scored over the same
pixels as the model (those of them the warp reaches; ``coverage`` says what share),
and the model's own scores over exactly those pixels (``psnr_common``, ``ssim_common`` in
``right`` and ``next``): the like-for-like comparison, since the pixels the warp does not
reach are mostly the rim of partly covered pixels along the ROI's edges, which the
background darkens in the model's render. ``bevgs eval --baseline warp`` scores the warp
alone, over the road patch it covers.

Every novel view is also scored after the closed-form per-view exposure and white-balance
fit (``bevgs.model.exposure``: per-channel gain and offset of the render onto the target
over the same pixels): ``psnr_exposure_corrected`` and ``ssim_exposure_corrected`` beside
the uncorrected ``psnr`` and ``ssim`` (the paper's), for the model and the warp alike.

The novel views are rendered and scored at the model's input size unless ``view_scale``
asks for another (``bevgs eval --view-scale``): then each frame's images and intrinsics are
also read at that size (``ScoredAt``), the model still sees its own input, and the views, the
warp and the examples are rendered and scored at the asked size. PSNR and SSIM depend on the
size they are scored at (a finer image has more detail to miss), so only scores at one size
compare models of different input sizes; ``metrics.json`` says which (``novel_view_size``).

The texture trainer's validation scores its split with the same ``NovelViewScorer``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset, default_collate

from ..data.rsrd import RSRDDataset
from ..data.samples import Samples, open_samples
from ..data.manifest import nominal_camera_height
from ..device import move_to
from ..fileio import atomic_save_figure, atomic_write_csv
from ..losses import colour_loss, splat_mask
from ..metrics import LPIPSMetric, NovelViewMetrics
from ..frames import REF_PLANE_Y
from ..model import load_model
from ..model.bevgs import render_views, target_views
from ..model.exposure import exposure_corrected
from ..model.inputs import require_mount, run_model
from ..model.warp import warp_views
from ..plane import PLANE_RECORDS
from ..plane.samples import plane_samples
from .loop import evaluate
from .report import novel_view_figure, pick_examples, write_geometry_report

NOVEL_VIEWS = ("right", "next")
#: Keys the exposure-corrected scores get in each view's summary.
CORRECTED_KEYS = {"psnr": "psnr_exposure_corrected", "ssim": "ssim_exposure_corrected"}
#: Keys the model's scores over the warp's pixels get in each view's summary.
COMMON_KEYS = {"psnr": "psnr_common", "ssim": "ssim_common"}


def with_scores(summary: dict, other: NovelViewMetrics, keys: dict = CORRECTED_KEYS) -> dict:
    """``summary`` ({view: {psnr, ssim, ...}}) with ``other``'s PSNR and SSIM added under ``keys``
    (by default the exposure-corrected ones)."""
    for view, d in other.summary().items():
        if view in summary:
            summary[view].update({new: d[old] for old, new in keys.items()})
    return summary


#: Where each view is in ``("left",) + NOVEL_VIEWS`` renders.
VIEW_SLOT = {"left": 0, "right": 1, "next": 2}
#: What the views are rendered and scored with, where they are scored at another size than
#: the model's input (``ScoredAt``): the images and the intrinsics.
VIEW_KEYS = ("image", "right_image", "next_image", "K")


class ScoredAt(Dataset):
    """``samples`` (at the model's input size) with ``views``: the same frames' images and
    intrinsics at the size the novel views are scored at (``views``, a dataset of the same
    split at another ``image_scale``), under the sample key ``views``."""

    def __init__(self, samples: Dataset, views: Dataset):
        if len(samples) != len(views):
            raise ValueError(f"the views' dataset has {len(views)} frames, the model's {len(samples)}")
        self.samples, self.views = samples, views

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        s, v = dict(self.samples[i]), self.views[i]
        if str(v.get("time")) != str(s.get("time")):
            raise ValueError(f"frame {i}: the views' dataset has frame {v.get('time')}, the model's {s.get('time')}")
        s["views"] = {k: v[k] for k in VIEW_KEYS if k in v}
        return s


def view_batch(batch: dict) -> dict:
    """The batch whose images and intrinsics the novel views are rendered and scored with:
    ``batch`` itself, or ``batch`` with those of ``batch['views']`` (``ScoredAt``)."""
    return {**batch, **batch["views"]} if "views" in batch else batch


def scored_at(dataset: Dataset, data_root, cfg, split: str, view_scale: float | None, limit: int | None = None):
    """(``dataset``, or ``ScoredAt`` it with the views read at ``view_scale`` when that is
    not the model's ``cfg.data.image_scale``; the (height, width) the views are scored at)."""
    if view_scale is None or view_scale == cfg.data.image_scale:
        return dataset, cfg.data.input_size
    data = dataclasses.replace(cfg.data, image_scale=view_scale)
    views = open_samples(data_root, dataclasses.replace(cfg, data=data), split, "texture", with_next=True,
                         limit=limit)
    return ScoredAt(dataset, views), data.input_size


@torch.no_grad()
def predict_views(model: nn.Module, batch: dict, views=("left",) + NOVEL_VIEWS, backend: str = "auto"):
    """Model output and renders of ``views`` of one batch (at ``view_batch``'s size) ->
    (out, rgb [B, V, 3, H, W] in [0, 1], alpha [B, V, H, W])."""
    out = run_model(model, batch)
    rgb, alpha = render_views(out["gaussians"], view_batch(batch), views, backend=backend)
    return out, rgb.clamp(0, 1), alpha


class WarpScores:
    """Novel-view scores of the car-plane warp, per view, over given pixels (``score``)."""

    def __init__(self, height: float = REF_PLANE_Y, lpips: LPIPSMetric | None = None):
        self.height = height
        self.metrics = NovelViewMetrics(lpips=lpips, views=NOVEL_VIEWS)
        self.corrected = NovelViewMetrics(lpips=None, views=NOVEL_VIEWS)
        self.coverage = {v: [] for v in NOVEL_VIEWS}

    def score(self, batch: dict, views, keep: dict, masks: dict | None = None) -> dict:
        """Warp ``batch``'s left images into ``views`` and score the samples ``keep[view]``
        [B] selects, over ``masks[view]`` [B, H, W] where the warp reaches (over all the
        pixels it reaches when ``masks`` is None).

        Returns {view: [n_kept, H, W] bool}, the pixels each kept sample was scored over.
        """
        rgb, valid = warp_views(batch, views, self.height)
        target = target_views(batch, views).to(rgb)
        names = [str(t) for t in batch["time"]]
        regions = {}
        for v, view in enumerate(views):
            k = keep[view]
            if not k.any():
                continue
            region = valid[k, v] if masks is None else masks[view][k] & valid[k, v]
            regions[view] = region
            if masks is not None:
                want = masks[view][k].sum(dim=(1, 2)).clamp(min=1)
                self.coverage[view] += (region.sum(dim=(1, 2)) / want).tolist()
            pred = rgb[k, v].clamp(0, 1)
            self.metrics.update(view, pred.cpu(), target[k, v].cpu(), region.cpu(),
                                names=[n for n, kk in zip(names, k.tolist()) if kk])
            self.corrected.update(view, exposure_corrected(pred, target[k, v], region).clamp(0, 1).cpu(),
                                  target[k, v].cpu(), region.cpu())
        return regions

    def summary(self) -> dict:
        out = with_scores(self.metrics.summary(), self.corrected)
        for view, cov in self.coverage.items():
            if cov:
                out[view]["coverage"] = float(sum(cov) / len(cov))
        out["height_m"] = self.height
        out["method"] = "left image warped through the car plane (calibration + INS, nominal height), no learning"
        return out


def novel_views_of(batch: dict) -> tuple[tuple[str, ...], dict]:
    """(the novel views a batch has, {view: [B] bool, the samples that have it})."""
    B = batch["image"].shape[0]
    keep = {"right": torch.ones(B, dtype=torch.bool, device=batch["image"].device)}
    if "next_R" in batch:
        keep["next"] = batch["has_next"].bool()
    return tuple(keep), keep


class WarpScorer:
    """``on_batch`` of the evaluation loop for ``bevgs eval --baseline warp``: scores the
    car-plane warp over the pixels it reaches."""

    def __init__(self, height: float = REF_PLANE_Y, lpips: LPIPSMetric | None = None):
        self.warp = WarpScores(height, lpips)

    def __call__(self, batch: dict, out: dict, start: int) -> None:
        views, keep = novel_views_of(batch)
        self.warp.score(batch, views, keep)


class NovelViewScorer:
    """``on_batch`` of the evaluation loop: renders each batch's predicted Gaussians into
    the left, right and (where the batch has the next frame) next views, and scores the
    novel ones against the real images over the splatted region.

    With ``warp`` it scores the car-plane warp over the same pixels (those of them it
    reaches), and the model once more over exactly the warp's pixels (``psnr_common``,
    ``ssim_common``): the model's splatted region has a rim of partly covered pixels
    (alpha between 0.5 and 1, darkened by the background) along the ROI's edges, which the
    warp, cut sharply at the ROI, does not reach, so only the common pixels compare the two
    on equal terms. With ``l1_weight`` it also records each batch's colour loss, summed
    over the left and right views (the training loss). ``rows()`` gives the per-image
    rows with their dataset index.
    """

    def __init__(self, lpips: LPIPSMetric | None = None, backend: str = "auto", l1_weight: float | None = None,
                 warp: WarpScores | None = None):
        self.metrics = NovelViewMetrics(lpips=lpips, views=NOVEL_VIEWS)
        self.corrected = NovelViewMetrics(lpips=None, views=NOVEL_VIEWS)  # after the exposure fit
        self.warp = warp  # when given, the warp baseline is scored over the same pixels
        self.common = NovelViewMetrics(lpips=None, views=NOVEL_VIEWS)  # the model over the warp's pixels
        self.index = {v: [] for v in NOVEL_VIEWS}
        self.backend = backend
        self.l1_weight = l1_weight
        self.losses: list[float] = []

    def __call__(self, batch: dict, out: dict, start: int) -> None:
        views = ("left",) + NOVEL_VIEWS if "next_R" in batch else ("left", "right")
        batch = view_batch(batch)
        rgb, alpha = render_views(out["gaussians"], batch, views, backend=self.backend)
        target = target_views(batch, views).to(rgb)
        masks = splat_mask(alpha)
        if self.l1_weight is not None:
            self.losses.append(float(sum(colour_loss(rgb[:, v], target[:, v], masks[:, v], self.l1_weight)[0]
                                         for v in (0, 1))))
        rgb = rgb.clamp(0, 1)
        B = rgb.shape[0]
        names = [str(t) for t in batch["time"]]
        _, keep = novel_views_of(batch)
        common = {}
        if self.warp is not None:
            common = self.warp.score(batch, views[1:], keep, {view: masks[:, v] for v, view in enumerate(views)})
        for v, view in enumerate(views[1:], start=1):
            k = keep[view]
            if view in common:
                self.common.update(view, rgb[k, v].cpu(), target[k, v].cpu(), common[view].cpu())
            if k.any():
                self.metrics.update(view, rgb[k, v].cpu(), target[k, v].cpu(), masks[k, v].cpu(),
                                    names=[n for n, kk in zip(names, k.tolist()) if kk])
                self.corrected.update(view, exposure_corrected(rgb[k, v], target[k, v], masks[k, v]).clamp(0, 1)
                                      .cpu(), target[k, v].cpu(), masks[k, v].cpu())
                self.index[view] += [start + i for i in range(B) if bool(k[i])]

    def summary(self) -> dict:
        """{view: {psnr, ssim, lpips, ..., psnr_exposure_corrected, ssim_exposure_corrected}},
        with ``psnr_common`` and ``ssim_common`` when the warp is scored beside."""
        out = with_scores(self.metrics.summary(), self.corrected)
        return with_scores(out, self.common, COMMON_KEYS) if self.warp is not None else out

    def rows(self) -> dict:
        """{view: [row with ``index``, the sample's position in the dataset]}."""
        return {v: [dict(r, index=i) for r, i in zip(self.metrics.rows[v], self.index[v])] for v in NOVEL_VIEWS}


def run_full_eval(data_root, out, ckpt, preset: str | None = None, split: str = "test", device="cpu",
                  batch_size: int = 4, progress: bool = True, limit: int | None = None,
                  lpips_weights: str | None = None, backend: str = "auto", plane: str = "car",
                  view_scale: float | None = None, sources=None, sweep_options: dict | None = None) -> dict:
    """Evaluate a full model (``ckpt``: a texture run, a model file, or None for the
    shipped model): geometry metrics + novel-view PSNR/SSIM/LPIPS; write the report to ``out``.
    ``plane``: the plane the model's prior is built from (``bevgs.plane.PLANES``): the car
    plane, or each frame's tilt from the lane markings (``lanes``) or the drive's other poses
    (``track``, ``track-past``; ``bevgs.plane.samples``), with the priors of the model's
    config. ``view_scale``:
    render and score the novel views at that image scale of the cropped frame (e.g. 0.5:
    264 x 480) instead of the model's input size. ``sources`` (e.g. ("right",)): the model's
    geometry on the plane those views measure (``model.sweep_plane.SweepPlaneGeometry`` at the
    model's input scale, ``sweep_options`` its sweep's), so that its Gaussians, and the novel
    views rendered from them, sit on that surface."""
    out = Path(out)
    loaded = load_model(ckpt, expected_preset=preset, device=device, branch="texture")
    model, cfg, meta = loaded.model, loaded.config, loaded.meta
    dataset = open_samples(data_root, cfg, split, "texture", with_next=True, limit=limit)
    if sources:
        if plane != "car" or view_scale is not None:
            raise ValueError("--sources with the novel views takes neither --plane nor --view-scale")
        dataset = _on_the_views_plane(model, dataset, data_root, cfg, sources, sweep_options, device)
    if plane != "car":
        require_mount(model, f"--plane {plane}")
        dataset = plane_samples(plane, dataset, data_root, split, cfg)
    scored, view_size = scored_at(dataset, data_root, cfg, split, view_scale, limit)
    lpips = LPIPSMetric(device=device, weights=lpips_weights)
    scorer = NovelViewScorer(lpips, backend, warp=WarpScores(nominal_camera_height(data_root), lpips))
    pred = evaluate(model, DataLoader(scored, batch_size=batch_size, shuffle=False), device, progress, scorer)
    summary = scorer.summary()
    rows = scorer.rows()
    report_meta = {
        "checkpoint": loaded.path, "arch": "bevgs-full", "texture_arch": meta.get("texture_arch", "bevgs"),
        "geometry_run": meta.get("geometry_run"), "epoch": loaded.epoch, "step": loaded.step,
        "train_time_s": loaded.train_time_s, "preset": cfg.preset, "split": split, "data_root": str(data_root),
        "texture_grid": list(model.texture.texture_grid.shape), "gaussian_grid": list(model.gaussian_grid.shape),
        "texture_pretrained": meta.get("texture_pretrained"), "texture_skip": cfg.model.texture_skip,
        "texture_backbone": cfg.model.texture_backbone,
        "novel_view_region": "splatted pixels (rendered alpha >= 0.5)", "novel_view_size": list(view_size),
        **{v: summary[v] for v in NOVEL_VIEWS},
        "warp": scorer.warp.summary(),
        **({PLANE_RECORDS[plane]: dataset.summary()} if plane != "car" else {}),
        **({"sweep": model.geometry.sweep.summary(len(dataset))} if sources else {}),
    }
    cfg.save(out / "config.json")
    report = write_geometry_report(out, pred, dataset, report_meta, label=f"BEV-GS ({report_meta['texture_arch']})")
    atomic_write_csv(out / "novel_view.csv", ["view", "index", "time", "psnr", "ssim", "lpips", "splat_fraction"],
                     ([view, r["index"], r["name"], r["psnr"], r["ssim"], r["lpips"], r["splat_fraction"]]
                      for view, rs in rows.items() for r in rs))
    write_novel_examples(out, model, scored, rows, device, backend)
    return report


def _on_the_views_plane(model, dataset, data_root, cfg, sources, sweep_options, device):
    """Put ``model``'s geometry (in place) on the plane ``sources`` measure; the dataset with
    the keys its sweep reads (the previous frame where ``prev`` is one)."""
    from ..model.sweep_plane import SweepPlaneGeometry

    if model.texture_arch == "shared":
        raise ValueError("a texture branch that shares the geometry's encoder cannot take --sources")
    options = {**(sweep_options or {}), "image_scale": cfg.data.image_scale}
    model.geometry = SweepPlaneGeometry(model.geometry, tuple(cfg.data.input_size), sources,
                                        nominal_camera_height(data_root), **options).to(device).eval()
    keys = tuple(dict.fromkeys(dataset.keys + model.geometry.extra_inputs + ("time",)))
    dc = dataclasses.replace(dataset.base.config, with_prev="prev" in model.geometry.sources)
    return Samples(RSRDDataset(data_root, split=dataset.base.split, config=dc), keys, limit=dataset.n)


def write_novel_examples(out: Path, model, dataset, rows: dict, device, backend: str = "auto") -> None:
    """``examples/novel_<view>_<best|median|worst>_<time>.png`` of each novel view, frames picked by PSNR."""
    import matplotlib.pyplot as plt

    for view in NOVEL_VIEWS:
        for kind, pos in pick_examples(rows[view], "psnr", higher_is_better=True).items():
            r = rows[view][pos]
            batch = move_to(default_collate([dataset[r["index"]]]), device)
            _, rgb, alpha = predict_views(model, batch, ("left",) + NOVEL_VIEWS, backend=backend)
            slot = VIEW_SLOT[view]
            real = target_views(view_batch(batch), ("left",) + NOVEL_VIEWS)[0, slot].cpu().numpy()
            mask = splat_mask(alpha)[0, slot].cpu().numpy()
            lp = "n/a" if r["lpips"] is None else f"{r['lpips']:.3f}"
            fig = novel_view_figure(real, rgb[0, slot].cpu().numpy(), mask,
                                    f"{view} view, {kind} frame {r['name']}: PSNR {r['psnr']:.2f} dB, "
                                    f"SSIM {r['ssim']:.3f}, LPIPS {lp}")
            atomic_save_figure(out / "examples" / f"novel_{view}_{kind}_{r['name']}.png", fig)
            plt.close(fig)

"""Training the texture branch with the generic trainer, the geometry branch frozen.

``train_texture(data_root, geometry_run, run, ...)`` is what ``bevgs train texture``
(and every ``bevgs ablate`` variant) calls. Each step predicts the Gaussians of a
batch, renders them into the left and right cameras and applies the colour loss
(0.5 L1 + 0.5 (1 - SSIM)) over the splatted pixels of each view, summed over the
two views (docs/formulas.md). The optimiser, LR schedule, clipping, checkpoints,
resume and progress are the ``Trainer``'s, exactly as for geometry training.
After every epoch the validation split's novel views (right image, next frame)
are scored with PSNR and SSIM, by the loop and scorer of ``bevgs eval``.

The texture run's checkpoint holds the whole model (frozen geometry included),
so ``bevgs eval`` and ``bevgs refine`` need only this run. Its ``meta`` records
the texture architecture and the geometry run it was trained on.

Its config starts from the geometry run's (same input size, channels, anchors); the
texture fields (``TEXTURE_FIELDS``: encoder, colour skip, grids, Gaussian scale) come
from the current preset of the geometry run's name, and they, the training budget and
``data.augment`` are the texture run's own (``overrides``), never inherited from the
geometry run. The geometry may be a geometry run or a full model (a model file;
``shipped`` for the shipped model): its geometry branch is frozen and the texture
branch is trained anew.

With ``train.exposure_fit`` the right view's render is mapped onto its target by the
closed-form per-channel gain and offset (``bevgs.model.exposure``, fitted without
gradients over the splatted pixels) before the colour loss: the other camera's
exposure cannot be predicted from the left image, and fitting it would only blur the
texture between the two.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import torch
from torch import nn

from ..config import PRESETS, Config, apply_overrides, get_preset, load_config
from ..data.samples import open_samples
from ..eval.full import NovelViewScorer
from ..eval.loop import evaluate
from ..losses import colour_loss, splat_mask
from ..metrics import masked_psnr
from ..model import count_parameters, load_model
from ..model.backbones import BackboneError
from ..model.bevgs import BEVGS, render_views, target_views
from ..model.checkpoint import load_checkpoint
from ..model.inputs import run_model
from ..model.exposure import exposure_corrected
from ..model.loading import build_full_model, init_branch, model_source
from .distributed import main_only
from .trainer import Trainer, TrainResult, write_run_info

#: Views the colour loss is applied to (the current frame's stereo pair).
TRAIN_VIEWS = ("left", "right")
#: Config sections a resumed run may change (the model's shapes are fixed by its checkpoint).
RESUMABLE_SECTIONS = ("data", "train")
#: ModelConfig fields of the texture branch: a new texture run takes them from the preset
#: (then its overrides), not from the geometry run it freezes.
TEXTURE_FIELDS = ("texture_backbone", "texture_pretrained", "texture_skip", "texture_patch", "texture_factor",
                  "gaussian_upsample", "sh_degree", "gaussian_scale", "gaussian_opacity", "gaussian_antialiased")
#: Views whose render is exposure-fitted to its target before the loss (``train.exposure_fit``).
EXPOSURE_FIT_VIEWS = ("right", "next")


def stereo_colour_loss(model: nn.Module, batch: dict, l1_weight: float, views=TRAIN_VIEWS,
                       exposure_fit: bool = False):
    """Predict, render ``views`` and sum the masked colour loss over them -> (loss, logs, out).

    With ``exposure_fit`` the renders of ``EXPOSURE_FIT_VIEWS`` are first mapped onto their
    targets by the closed-form gain and offset (constants: no gradient through the fit)."""
    out = run_model(model, batch)
    rgb, alpha = render_views(out["gaussians"], batch, views)
    target = target_views(batch, views).to(rgb)
    total = rgb.new_zeros(())
    logs = {}
    for v, name in enumerate(views):
        mask = splat_mask(alpha[:, v])
        pred = rgb[:, v]
        if exposure_fit and name in EXPOSURE_FIT_VIEWS:
            pred = exposure_corrected(pred, target[:, v], mask)
        loss, parts = colour_loss(pred, target[:, v], mask, l1_weight)
        total = total + loss
        logs[f"l1_{name}"] = parts["l1"]
        logs[f"ssim_{name}"] = parts["ssim"]
        with torch.no_grad():
            p = masked_psnr(rgb[:, v].detach(), target[:, v], mask)
            p = p[torch.isfinite(p)]
            logs[f"psnr_{name}"] = float(p.mean()) if p.numel() else float("nan")
    return total, logs, out


class TextureTask:
    branch = "texture"

    def __init__(self, l1_weight: float = 0.5, exposure_fit: bool = False):
        self.l1_weight = l1_weight
        self.exposure_fit = exposure_fit

    def loss(self, model: nn.Module, batch: dict):
        loss, logs, _ = stereo_colour_loss(model, batch, self.l1_weight, exposure_fit=self.exposure_fit)
        return loss, logs

    def loss_weight(self, batch: dict) -> float:
        """What the loss averages over, the batch's images (per view, those with splatted
        pixels: all of them where the road is seen by both cameras)."""
        return float(len(batch["image"]))

    def validate(self, model: nn.Module, loader, device) -> dict:
        scorer = NovelViewScorer(lpips=None, l1_weight=self.l1_weight)
        evaluate(model, loader, device, on_batch=scorer)
        s = scorer.metrics.summary()
        res = {"loss": sum(scorer.losses) / max(1, len(scorer.losses))}
        for view in ("right", "next"):
            if view in s and s[view]["psnr"] is not None:
                res[f"psnr_{view}"] = s[view]["psnr"]
                res[f"ssim_{view}"] = s[view]["ssim"]
        return res


# ------------------------------------------------------------------ building


def texture_config(geometry_cfg: Config, pretrained_geometry: bool, overrides: dict | None = None) -> Config:
    """A new texture run's config: the geometry run's (same input size, channels,
    anchors), without its augmentation setting, the preset's ``TEXTURE_FIELDS`` (a
    geometry run's copy of them is whatever its preset said when it was trained), with
    ``overrides`` applied
    (``{"data" | "model" | "train": {field: value}}``, see ``config.apply_overrides``)."""
    cfg = copy.deepcopy(geometry_cfg)
    cfg.model.pretrained = bool(pretrained_geometry)
    if cfg.preset in PRESETS:
        preset = get_preset(cfg.preset).model
        for name in TEXTURE_FIELDS:
            setattr(cfg.model, name, getattr(preset, name))
    cfg.data.with_next = False
    cfg.data.augment = False  # the texture run's own choice (--augment), not the geometry run's
    return apply_overrides(cfg, overrides)


def build_bevgs(cfg: Config, geometry: nn.Module, texture_arch: str, log=print) -> nn.Module:
    """BEVGS around a (frozen) geometry model; E_t falls back to random weights, and
    ``cfg.model.texture_pretrained`` is set false, when its ImageNet weights cannot be had."""
    torch.manual_seed(cfg.train.seed)
    want = bool(cfg.model.pretrained and cfg.model.texture_pretrained) and texture_arch != "shared"
    try:
        model = BEVGS(cfg.model, cfg.data.input_size, geometry=geometry, texture_arch=texture_arch)
        cfg.model.texture_pretrained = want  # what E_t really started from (no E_t: false)
        return model
    except BackboneError as e:
        if not want:
            raise
        log(f"note: texture encoder {cfg.model.texture_backbone!r} starts from RANDOM weights: {e}")
        cfg.model.texture_pretrained = False
        torch.manual_seed(cfg.train.seed)
        return BEVGS(cfg.model, cfg.data.input_size, geometry=geometry, texture_arch=texture_arch)


def load_geometry(geometry_run):
    """(LoadedModel, its geometry module) of ``--geometry``: a geometry run or checkpoint, or a
    full model (a ``.safetensors`` model file; ``shipped`` for the shipped model) whose
    geometry branch is taken (and frozen)."""
    if str(geometry_run) == "shipped":
        geometry_run = None
    elif model_source(geometry_run) == "checkpoint":
        geo = load_model(geometry_run, device="cpu", branch="geometry")
        return geo, geo.model
    full = load_model(geometry_run, device="cpu", branch="texture")
    return full, full.model.geometry


def train_texture(data_root, geometry_run, run, texture_arch: str = "bevgs", overrides: dict | None = None,
                  resume: bool = False, device: str = "auto", val_split: str | None = "test", cache: bool = True,
                  limit: int | None = None, val_limit: int | None = None, max_steps_per_epoch: int | None = None,
                  progress: bool = True, argv=None, log=print, init: str | Path | None = None) -> TrainResult:
    """Train the texture branch of ``texture_arch`` on a frozen geometry run into ``run``.

    With ``resume`` the run's own config and checkpoint are used (``geometry_run``
    may then be None: the checkpoint holds the geometry weights); only the ``data``
    and ``train`` sections of ``overrides`` apply then. ``init`` (a texture run of the
    same preset and architecture, or a model file or ``shipped``) starts a new run from its
    texture-branch weights;
    the geometry still comes from ``geometry_run``.
    """
    run = Path(run)
    log = main_only(log)  # under torchrun, rank 0 alone speaks
    has_ckpt = (run / "checkpoints" / "last.pt").exists()
    if not resume and has_ckpt:
        raise ValueError(f"{run} already holds a trained run; pass --resume to continue it or choose another --out")
    if resume and has_ckpt:
        meta = dict(load_checkpoint(run, branch="texture")["meta"])
        cfg = apply_overrides(load_config(run), {k: v for k, v in (overrides or {}).items()
                                                 if k in RESUMABLE_SECTIONS})
        texture_arch = meta.get("texture_arch", texture_arch)
        model = build_full_model(cfg, texture_arch, meta.get("geometry_arch", "bevgs"))  # weights: from resume
    else:
        if geometry_run is None:
            raise ValueError("--geometry RUN (a trained geometry run, or a model file) is required for a new "
                             "texture run")
        geo, geometry = load_geometry(geometry_run)
        cfg = texture_config(geo.config, geo.meta.get("pretrained_backbone", True), overrides)
        model = build_bevgs(cfg, geometry, texture_arch, log=log)
        meta = {"texture_arch": texture_arch, "geometry_run": str(geometry_run), "geometry_checkpoint": geo.path,
                "geometry_arch": geo.meta.get("geometry_arch", "bevgs") if geo.branch == "texture" else geo.arch,
                "geometry_epoch": geo.epoch,
                "texture_pretrained": bool(cfg.model.texture_pretrained and cfg.model.pretrained
                                           and texture_arch != "shared"),
                "data_root": str(data_root), "val_split": val_split}
        if init is not None:
            meta["init_from"] = init_branch(model, init, "texture", cfg, texture_arch)
    train_set = open_samples(data_root, cfg, "train", "texture", cache=cache, limit=limit, augment=cfg.data.augment)
    val_set = open_samples(data_root, cfg, val_split, "texture", with_next=True, cache=cache, limit=val_limit) \
        if val_split else None
    meta.update({"n_train": len(train_set), "n_val": len(val_set) if val_set is not None else 0})
    trainer = Trainer(model, TextureTask(cfg.train.l1_weight, cfg.train.exposure_fit), cfg, run, train_set,
                      val_set, device=device,
                      meta=meta, meta_must_match=("texture_arch",), progress=progress, log=log,
                      max_steps_per_epoch=max_steps_per_epoch)
    if resume and has_ckpt:
        trainer.resume()
    t0 = time.time()
    result = trainer.fit()
    write_run_info(trainer, result, {
        "texture_arch": texture_arch, "preset": cfg.preset,
        "texture_backbone": cfg.model.texture_backbone if texture_arch != "shared" else cfg.model.geometry_backbone,
        "texture_pretrained": meta.get("texture_pretrained"), "texture_skip": cfg.model.texture_skip,
        "geometry_run": meta.get("geometry_run"),
        "texture_grid": list(model.texture.texture_grid.shape), "gaussian_grid": list(model.gaussian_grid.shape),
        "gaussian_scale_m": cfg.model.gaussian_scale,
        "parameters_texture": count_parameters(model.texture), "parameters_total": count_parameters(model)},
        t0, argv)
    return result

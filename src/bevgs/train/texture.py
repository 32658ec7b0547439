"""Training the texture branch with the generic trainer, the geometry branch frozen.

``train_texture(data_root, geometry_run, run, ...)`` is what ``bevgs train texture``
(and every ``bevgs ablate`` variant) calls. Each step predicts the Gaussians of a
batch, renders them into the left and right cameras and applies the colour loss
(0.5 L1 + 0.5 (1 - SSIM)) over the splatted pixels of each view, summed over the
two views (SPEC section 4). The optimiser, LR schedule, clipping, checkpoints,
resume and progress are the ``Trainer``'s, exactly as for geometry training.
After every epoch the validation split's novel views (right image, next frame)
are scored with PSNR and SSIM.

The texture run's checkpoint holds the whole model (frozen geometry included),
so ``bevgs eval`` and ``bevgs refine`` need only this run. Its ``meta`` records
the texture architecture and the geometry run it was trained on.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import Dataset

from .. import __version__
from ..config import Config
from ..io import atomic_write_text
from ..losses import colour_loss, splat_mask
from .trainer import Trainer, TrainResult, move_to

#: Sample keys the texture branch reads; ``NEXT_KEYS`` only where the next frame is loaded.
TEXTURE_KEYS = ("image", "right_image", "K", "baseline", "R_vert2cam", "ele_gt", "valid", "time", "sequence")
NEXT_KEYS = ("has_next", "next_image", "next_R", "next_T")
IMAGE_KEYS = ("image", "right_image", "next_image")
#: Views the colour loss is applied to (the current frame's stereo pair).
TRAIN_VIEWS = ("left", "right")


class TextureSamples(Dataset):
    """A view of a dataset keeping the texture keys, optionally cached in memory.

    Cached images are stored as uint8 (4x smaller than float; the JPEGs hold no
    more than 8 bits anyway) and turned back into float [0, 1] on access.
    """

    def __init__(self, base: Dataset, cache: bool = False, limit: int | None = None, with_next: bool = False,
                 augment: bool = False):
        self.base = base
        self.n = len(base) if limit is None else min(limit, len(base))
        self.keys = TEXTURE_KEYS + (NEXT_KEYS if with_next else ())
        self.cache = {} if cache else None
        self.augment = augment  # photometric augmentation, after the cache, same jitter on every image

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.cache is not None and i in self.cache:
            s = dict(self.cache[i])
        else:
            s = self.base[i]
            s = {k: s[k] for k in self.keys if k in s}
            if self.cache is not None:
                self.cache[i] = {k: (v.mul(255).round().to(torch.uint8) if k in IMAGE_KEYS else v)
                                 for k, v in s.items()}
        for k in IMAGE_KEYS:
            if k in s and s[k].dtype == torch.uint8:
                s[k] = s[k].float() / 255.0
        if self.augment:
            from ..data.rsrd import photometric_augment

            s = photometric_augment(dict(s))
        return s

    def camera(self, i):
        return self.base.camera(i)


def open_texture_split(data_root, cfg: Config, split: str, with_next: bool, cache: bool = False,
                       limit: int | None = None) -> TextureSamples:
    from ..data import RSRDDataset

    dc = dataclasses.replace(cfg.data, with_next=with_next)
    return TextureSamples(RSRDDataset(data_root, split=split, config=dc), cache=cache, limit=limit,
                          with_next=with_next, augment=cfg.data.augment and split == "train")


def stereo_colour_loss(model: nn.Module, batch: dict, l1_weight: float, views=TRAIN_VIEWS):
    """Predict, render ``views`` and sum the masked colour loss over them -> (loss, logs, out)."""
    from ..image_metrics import masked_psnr
    from ..model.bevgs import render_views, target_views

    out = model(batch["image"], batch["K"], batch["R_vert2cam"])
    rgb, alpha = render_views(out["gaussians"], batch, views)
    target = target_views(batch, views).to(rgb)
    total = rgb.new_zeros(())
    logs = {}
    for v, name in enumerate(views):
        mask = splat_mask(alpha[:, v])
        loss, parts = colour_loss(rgb[:, v], target[:, v], mask, l1_weight)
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

    def __init__(self, l1_weight: float = 0.5):
        self.l1_weight = l1_weight

    def loss(self, model: nn.Module, batch: dict):
        loss, logs, _ = stereo_colour_loss(model, batch, self.l1_weight)
        return loss, logs

    def validate(self, model: nn.Module, loader, device) -> dict:
        from ..image_metrics import NovelViewMetrics
        from ..model.bevgs import render_views, target_views

        acc = NovelViewMetrics(lpips=None)
        losses = []
        for batch in loader:
            batch = move_to(batch, device)
            views = ("left", "right", "next") if "next_R" in batch else ("left", "right")
            out = model(batch["image"], batch["K"], batch["R_vert2cam"])
            rgb, alpha = render_views(out["gaussians"], batch, views)
            target = target_views(batch, views).to(rgb)
            masks = splat_mask(alpha)
            loss = sum(colour_loss(rgb[:, v], target[:, v], masks[:, v], self.l1_weight)[0] for v in (0, 1))
            losses.append(float(loss))
            acc.update("right", rgb[:, 1], target[:, 1], masks[:, 1])
            if "next" in views:
                keep = batch["has_next"].bool()
                if keep.any():
                    acc.update("next", rgb[keep, 2], target[keep, 2], masks[keep, 2])
        s = acc.summary()
        res = {"loss": sum(losses) / max(1, len(losses))}
        for view in ("right", "next"):
            if view in s and s[view]["psnr"] is not None:
                res[f"psnr_{view}"] = s[view]["psnr"]
                res[f"ssim_{view}"] = s[view]["ssim"]
        return res


# ------------------------------------------------------------------ building


def texture_config(geometry_cfg: Config, pretrained_geometry: bool, overrides: dict | None = None) -> Config:
    """The texture run's config: the geometry run's (same input size, channels,
    anchors), with texture fields and the training budget overridden.

    ``overrides``: {"model": {...}, "train": {...}} of field values.
    """
    cfg = copy.deepcopy(geometry_cfg)
    cfg.model.pretrained = bool(pretrained_geometry)
    cfg.data.with_next = False
    for section, values in (overrides or {}).items():
        sub = getattr(cfg, section)
        names = {f.name for f in dataclasses.fields(sub)}
        for k, v in values.items():
            if k not in names:
                raise ValueError(f"unknown {section} field {k!r}")
            if v is not None:
                setattr(sub, k, v)
    return cfg


def build_bevgs(cfg: Config, geometry: nn.Module, texture_arch: str, log=print) -> nn.Module:
    """BEVGS around a (frozen) geometry model; E_t falls back to random weights, and
    ``cfg.model.texture_pretrained`` is set false, when its ImageNet weights cannot be had."""
    from ..model.backbones import BackboneError
    from ..model.bevgs import BEVGS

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


def train_texture(data_root, geometry_run, run, texture_arch: str = "bevgs", overrides: dict | None = None,
                  resume: bool = False, device: str = "auto", val_split: str | None = "test", cache: bool = True,
                  limit: int | None = None, val_limit: int | None = None, max_steps_per_epoch: int | None = None,
                  progress: bool = True, argv=None, log=print, init: str | Path | None = None) -> TrainResult:
    """Train the texture branch of ``texture_arch`` on a frozen geometry run into ``run``.

    With ``resume`` the run's own config and checkpoint are used (``geometry_run``
    may then be None: the checkpoint holds the geometry weights). ``init`` (a
    texture run of the same preset and architecture) starts a new run from its
    texture-branch weights; the geometry still comes from ``geometry_run``.
    """
    from ..config import load_config
    from ..evaluate import load_geometry_model
    from ..train.checkpoint import load_checkpoint

    run = Path(run)
    has_ckpt = (run / "checkpoints" / "last.pt").exists()
    if not resume and has_ckpt:
        raise ValueError(f"{run} already holds a trained run; pass --resume to continue it or choose another --out")
    if resume and has_ckpt:
        ck = load_checkpoint(run, branch="texture")
        cfg = load_config(run)
        for k, v in ((overrides or {}).get("train") or {}).items():
            if v is not None:
                setattr(cfg.train, k, v)
        meta = dict(ck["meta"])
        texture_arch = meta.get("texture_arch", texture_arch)
        from ..model import build_geometry_model

        g_cfg = copy.deepcopy(cfg.model)
        g_cfg.pretrained = False
        geometry = build_geometry_model(meta.get("geometry_arch", "bevgs"), g_cfg, cfg.data.input_size)
        saved = (cfg.model.pretrained, cfg.model.texture_pretrained)
        cfg.model.pretrained = False  # the checkpoint has every weight
        model = build_bevgs(cfg, geometry, texture_arch, log=log)
        cfg.model.pretrained, cfg.model.texture_pretrained = saved
    else:
        if geometry_run is None:
            raise ValueError("--geometry RUN (a trained geometry run) is required for a new texture run")
        geometry, g_cfg, g_ck = load_geometry_model(geometry_run, device="cpu")
        g_meta = g_ck.get("meta", {})
        cfg = texture_config(g_cfg, g_meta.get("pretrained_backbone", True), overrides)
        model = build_bevgs(cfg, geometry, texture_arch, log=log)
        meta = {"texture_arch": texture_arch, "geometry_run": str(geometry_run), "geometry_checkpoint": g_ck["path"],
                "geometry_arch": g_meta.get("arch", "bevgs"), "geometry_epoch": g_ck.get("epoch"),
                "texture_pretrained": bool(cfg.model.texture_pretrained and cfg.model.pretrained
                                           and texture_arch != "shared"),
                "data_root": str(data_root), "val_split": val_split}
        if init is not None:
            from .checkpoint import init_from_checkpoint

            ck = init_from_checkpoint(model, init, "texture", cfg.preset, prefix="texture.",
                                      meta_must_match={"texture_arch": texture_arch})
            meta["init_from"] = ck["path"]
    train_set = open_texture_split(data_root, cfg, "train", with_next=False, cache=cache, limit=limit)
    val_set = open_texture_split(data_root, cfg, val_split, with_next=True, cache=cache, limit=val_limit) \
        if val_split else None
    meta.update({"n_train": len(train_set), "n_val": len(val_set) if val_set is not None else 0})
    trainer = Trainer(model, TextureTask(cfg.train.l1_weight), cfg, run, train_set, val_set, device=device,
                      meta=meta, meta_must_match=("texture_arch",), progress=progress, log=log,
                      max_steps_per_epoch=max_steps_per_epoch)
    if resume and has_ckpt:
        trainer.resume()
    t0 = time.time()
    result = trainer.fit()
    from ..model import count_parameters

    info = {
        "bevgs_version": __version__, "branch": "texture", "texture_arch": texture_arch, "preset": cfg.preset,
        "texture_backbone": cfg.model.texture_backbone if texture_arch != "shared" else cfg.model.geometry_backbone,
        "texture_pretrained": meta.get("texture_pretrained"), "geometry_run": meta.get("geometry_run"),
        "texture_grid": list(model.texture.texture_grid.shape), "gaussian_grid": list(model.gaussian_grid.shape),
        "gaussian_scale_m": cfg.model.gaussian_scale,
        "parameters_texture": count_parameters(model.texture), "parameters_total": count_parameters(model),
        "epochs": result.epochs, "steps": result.step, "batch_size": cfg.train.batch_size,
        "n_train": len(train_set), "train_time_s": round(result.train_time_s, 1),
        "wall_time_this_call_s": round(time.time() - t0, 1), "device": str(trainer.device),
        "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version(),
        "command": argv if argv is not None else sys.argv,
        "final": result.history["epochs"][-1] if result.history["epochs"] else None,
    }
    atomic_write_text(run / "run.json", json.dumps(info, indent=2) + "\n")
    return result

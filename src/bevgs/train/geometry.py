"""Training the geometry branch (and its baselines) with the generic trainer.

``train_geometry(data_root, cfg, run, arch="bevgs")`` is what ``bevgs train
geometry`` calls: smooth-L1 between the predicted and GT elevation over the
valid cells (``losses.elevation_loss``), plus the presets' shape term
(``losses.shape_loss``) and offset-bin cross-entropy, validation with the paper's metrics after
every epoch (``bevgs.eval.evaluate``, the loop ``bevgs eval`` runs).
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch import nn
from torch.utils.data import Dataset

from ..config import Config
from ..data.samples import open_samples
from ..eval.loop import evaluate
from ..losses import elevation_loss, offset_bin_loss, shape_loss
from ..model import build_geometry_model, count_parameters
from ..model.loading import init_branch
from ..model.inputs import require_mount, run_model
from ..plane.samples import plane_samples
from .trainer import Trainer, TrainResult, write_run_info


class GeometryTask:
    branch = "geometry"

    def __init__(self, bin_weight: float = 0.0, shape_weight: float = 0.0, relief_weight: float = 0.0):
        self.bin_weight = bin_weight  # weight of the offset bins' calibration term (0: the paper's loss)
        self.shape_weight = shape_weight  # weight of the plane-free shape term (0: the paper's loss)
        self.relief_weight = relief_weight  # the shape term's weighting by the GT's relief (0: none)

    def loss(self, model: nn.Module, batch: dict):
        out = run_model(model, batch)
        loss = elevation_loss(out["elevation"], batch["ele_gt"], batch["valid"])
        logs = {}
        if self.shape_weight > 0:
            shape = shape_loss(out["elevation"], batch["ele_gt"], batch["valid"], relief_weight=self.relief_weight)
            loss = loss + self.shape_weight * shape
            logs["shape"] = float(shape.detach())
        if self.bin_weight > 0 and "offset_logits" in out:
            base = (out["elevation"] - out["h_off"]).detach()  # prior + reference plane
            ce = offset_bin_loss(out["offset_logits"], batch["ele_gt"] - base, batch["valid"], model.bins)
            loss = loss + self.bin_weight * ce
            logs["bin_ce"] = float(ce.detach())
        with torch.no_grad():
            v = batch["valid"].bool()
            aae = (out["elevation"].float() - batch["ele_gt"])[v].abs().mean().item() if v.any() else float("nan")
        return loss, {"aae_cm": aae, **logs}

    def loss_weight(self, batch: dict) -> float:
        """What the loss averages over, the batch's valid cells (processes weight their losses
        by it: exactly the global batch's smooth-L1 and AAE; the bins' term averages over the
        valid cells within the bins' range, nearly all of them)."""
        return float(batch["valid"].bool().sum())

    def validate(self, model: nn.Module, loader, device) -> dict:
        losses = []

        def add_loss(batch, out, start):
            losses.append(float(elevation_loss(out["elevation"], batch["ele_gt"], batch["valid"])))

        s = evaluate(model, loader, device, on_batch=add_loss).geometry.summary()
        return {"loss": sum(losses) / max(1, len(losses)), "aae_cm": s["aae_cm"], "rmse_cm": s["rmse_cm"],
                "over_5mm_pct": s["over_5mm_pct"]}


def build_model(arch: str, cfg: Config) -> nn.Module:
    """A fresh geometry model of ``arch``, initialised from ``cfg.train.seed``."""
    torch.manual_seed(cfg.train.seed)
    return build_geometry_model(arch, cfg.model, cfg.data.input_size)


def train_geometry(data_root, cfg: Config, run, arch: str = "bevgs", resume: bool = False, device: str = "auto",
                   val_split: str | None = "test", cache: bool = True, limit: int | None = None,
                   max_steps_per_epoch: int | None = None, progress: bool = True, argv=None,
                   train_set: Dataset | None = None, val_set: Dataset | None = None,
                   init: str | Path | None = None) -> TrainResult:
    """Train a geometry model into ``run``; see ``bevgs train geometry --help``.

    The validation split is only watched (curves), never used to pick a
    checkpoint: evaluation reads the last epoch. ``init`` (a run or checkpoint of
    the same preset and architecture, or a model file or ``shipped``, whose geometry
    branch is taken; ``bevgs.model.loading.init_branch``) starts a new run from its weights.
    """
    if arch == "flat":
        raise ValueError("the flat-road baseline has no parameters to train; evaluate it with "
                         "'bevgs eval --baseline flat'")
    run = Path(run)
    if not resume and (run / "checkpoints" / "last.pt").exists():
        raise ValueError(f"{run} already holds a trained run; pass --resume to continue it or choose another --out")
    if train_set is None:
        train_set = open_samples(data_root, cfg, "train", "geometry", cache=cache, limit=limit,
                                 augment=cfg.data.augment)
    if val_set is None and val_split:
        val_set = open_samples(data_root, cfg, val_split, "geometry", cache=cache)
    model = build_model(arch, cfg)
    if cfg.train.track_plane:
        require_mount(model, "--plane track", f"the {arch} model")
        train_set = plane_samples("track", train_set, data_root, "train", cfg)
        if val_set is not None and val_split:
            val_set = plane_samples("track", val_set, data_root, val_split, cfg)
    meta = {"arch": arch, "pretrained_backbone": bool(cfg.model.pretrained), "data_root": str(data_root),
            "val_split": val_split, "n_train": len(train_set), "n_val": len(val_set) if val_set is not None else 0}
    task = GeometryTask(cfg.train.bin_weight, cfg.train.shape_weight, cfg.train.relief_weight)
    trainer = Trainer(model, task, cfg, run, train_set, val_set, device=device, meta=meta,
                      meta_must_match=("arch",), progress=progress, max_steps_per_epoch=max_steps_per_epoch)
    if resume and (run / "checkpoints" / "last.pt").exists():
        trainer.resume()
    elif init is not None:
        trainer.meta["init_from"] = init_branch(model, init, "geometry", cfg, arch)
    t0 = time.time()
    result = trainer.fit()
    write_run_info(trainer, result, {
        "arch": arch, "preset": cfg.preset, "pretrained_backbone": bool(cfg.model.pretrained),
        "backbone": cfg.model.geometry_backbone, "parameters": count_parameters(model)}, t0, argv)
    return result

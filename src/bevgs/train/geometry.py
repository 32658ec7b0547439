"""Training the geometry branch (and its baselines) with the generic trainer.

``train_geometry(data_root, cfg, run, arch="bevgs")`` is what ``bevgs train
geometry`` calls: smooth-L1 between the predicted and GT elevation over the
valid cells, validation with the paper's metrics after every epoch.
"""

from __future__ import annotations

import json
import platform
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import Dataset

from .. import __version__
from ..config import Config
from ..data.rsrd import photometric_augment
from ..io import atomic_write_text
from ..metrics import GeometryMetrics
from .trainer import Trainer, TrainResult

#: Sample keys the geometry branch reads (the rest, e.g. the right image, is dropped).
GEOMETRY_KEYS = ("image", "K", "R_vert2cam", "ele_gt", "valid", "time", "sequence")
#: smooth-L1 transition point (cm).
SMOOTH_L1_BETA_CM = 1.0


def elevation_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Smooth-L1 (beta 1 cm) between pred and gt [B, 164, 64] cm, over the valid cells."""
    valid = valid.bool()
    if not valid.any():
        return pred.sum() * 0.0  # keeps the graph; nothing to learn from this batch
    return F.smooth_l1_loss(pred.float()[valid], gt.float()[valid], beta=SMOOTH_L1_BETA_CM)



class GeometryTask:
    branch = "geometry"

    def loss(self, model: nn.Module, batch: dict):
        out = model(batch["image"], batch["K"], batch["R_vert2cam"])
        loss = elevation_loss(out["elevation"], batch["ele_gt"], batch["valid"])
        with torch.no_grad():
            v = batch["valid"].bool()
            aae = (out["elevation"].float() - batch["ele_gt"])[v].abs().mean().item() if v.any() else float("nan")
        return loss, {"aae_cm": aae}

    def validate(self, model: nn.Module, loader, device) -> dict:
        from .trainer import move_to

        acc = GeometryMetrics()
        losses = []
        for batch in loader:
            batch = move_to(batch, device)
            out = model(batch["image"], batch["K"], batch["R_vert2cam"])
            losses.append(float(elevation_loss(out["elevation"], batch["ele_gt"], batch["valid"])))
            acc.update(out["elevation"], batch["ele_gt"], batch["valid"], names=batch.get("time"))
        s = acc.summary()
        return {"loss": sum(losses) / max(1, len(losses)), "aae_cm": s["aae_cm"], "rmse_cm": s["rmse_cm"],
                "over_5mm_pct": s["over_5mm_pct"]}


class GeometrySamples(Dataset):
    """A view of a dataset keeping only the geometry keys, optionally cached in memory
    (the synthetic sets are small; decoding JPEGs every epoch dominates CPU training)."""

    def __init__(self, base: Dataset, cache: bool = False, limit: int | None = None, augment: bool = False):
        self.base = base
        self.n = len(base) if limit is None else min(limit, len(base))
        self.cache = {} if cache else None
        self.augment = augment  # photometric augmentation, applied after the cache (fresh every epoch)

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if self.cache is not None and i in self.cache:
            s = self.cache[i]
        else:
            s = self.base[i]
            s = {k: s[k] for k in GEOMETRY_KEYS if k in s}
            if self.cache is not None:
                self.cache[i] = s
        return photometric_augment(dict(s)) if self.augment else s


def open_split(data_root, cfg: Config, split: str, cache: bool = False, limit: int | None = None) -> GeometrySamples:
    from ..data import RSRDDataset

    return GeometrySamples(RSRDDataset(data_root, split=split, config=cfg.data), cache=cache, limit=limit,
                           augment=cfg.data.augment and split == "train")


def build_model(arch: str, cfg: Config) -> nn.Module:
    from ..model import build_geometry_model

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
    the same preset and architecture) starts a new run from its weights.
    """
    if arch == "flat":
        raise ValueError("the flat-road baseline has no parameters to train; evaluate it with "
                         "'bevgs eval --baseline flat'")
    run = Path(run)
    if not resume and (run / "checkpoints" / "last.pt").exists():
        raise ValueError(f"{run} already holds a trained run; pass --resume to continue it or choose another --out")
    if train_set is None:
        train_set = open_split(data_root, cfg, "train", cache=cache, limit=limit)
    if val_set is None and val_split:
        val_set = open_split(data_root, cfg, val_split, cache=cache)
    model = build_model(arch, cfg)
    meta = {"arch": arch, "pretrained_backbone": bool(cfg.model.pretrained), "data_root": str(data_root),
            "val_split": val_split, "n_train": len(train_set), "n_val": len(val_set) if val_set is not None else 0}
    trainer = Trainer(model, GeometryTask(), cfg, run, train_set, val_set, device=device, meta=meta,
                      meta_must_match=("arch",), progress=progress, max_steps_per_epoch=max_steps_per_epoch)
    if resume and (run / "checkpoints" / "last.pt").exists():
        trainer.resume()
    elif init is not None:
        from .checkpoint import init_from_checkpoint

        ck = init_from_checkpoint(model, init, "geometry", cfg.preset, meta_must_match={"arch": arch})
        trainer.meta["init_from"] = ck["path"]
    t0 = time.time()
    result = trainer.fit()
    from ..model import count_parameters

    info = {
        "bevgs_version": __version__, "branch": "geometry", "arch": arch, "preset": cfg.preset,
        "pretrained_backbone": bool(cfg.model.pretrained), "backbone": cfg.model.geometry_backbone,
        "parameters": count_parameters(model), "epochs": result.epochs, "steps": result.step,
        "batch_size": cfg.train.batch_size, "n_train": len(train_set),
        "train_time_s": round(result.train_time_s, 1), "wall_time_this_call_s": round(time.time() - t0, 1),
        "device": str(trainer.device), "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
        "python": platform.python_version(), "command": argv if argv is not None else sys.argv,
        "final": result.history["epochs"][-1] if result.history["epochs"] else None,
    }
    atomic_write_text(run / "run.json", json.dumps(info, indent=2) + "\n")
    return result

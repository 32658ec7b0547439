"""A generic trainer, shared by the geometry and the texture branch.

What a branch supplies is a ``Task``: how to compute the loss of a batch and
how to validate. The trainer owns everything else, the same way for every
branch: AdamW, the paper's linear LR decay from ``lr`` to ``lr * lr_final_ratio``
over the run, gradient clipping, mixed precision on CUDA, a progress bar with
loss and ETA, a checkpoint every epoch, ``resume``, and the curves
(``stats/curves.json``, and TensorBoard under ``tb/`` when it is installed).

Runs are reproducible: the model is built after seeding, and the shuffle order
of epoch e depends only on (seed, e), so a resumed run sees the same batches as
an uninterrupted one.

Under torchrun (``bevgs.train.distributed``) the same trainer runs in every process:
``batch_size`` is the global batch, each process takes its share of every global
batch, DDP averages the gradients of the losses weighted by their shares
(``Task.loss_weight``), and rank 0 alone writes the run and logs. N processes then
train as one process on the same global batches.
"""

from __future__ import annotations

import json
import math
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from .. import __version__
from ..config import Config
from ..device import move_to, resolve_device
from ..fileio import atomic_write_text
from ..model.checkpoint import (LAST, CheckpointError, checkpoint_dir, epoch_checkpoint, load_checkpoint,
                                save_checkpoint)
from . import distributed
from .resume import resume_overrides


class Task(Protocol):
    """What a branch plugs into the trainer."""

    #: Name stored in checkpoints ("geometry", "texture"); resume refuses another branch.
    branch: str

    def loss(self, model: nn.Module, batch: dict) -> tuple[torch.Tensor, dict]:
        """Batch already on the device -> (scalar loss, dict of floats to log)."""

    def validate(self, model: nn.Module, loader: DataLoader, device: torch.device) -> dict:
        """Model in eval mode -> dict of floats (e.g. aae_cm)."""

    # Optional: ``loss_weight(batch) -> float``, what the loss of a batch averages over (the
    # valid cells of a per-cell mean). Several processes weight their losses by it so that
    # they train on the mean over the global batch; without it, the samples of the batch.


def loss_weight(task: Task, batch: dict) -> float:
    """What ``task``'s loss of ``batch`` averages over: ``task.loss_weight(batch)``, else
    the batch's samples."""
    if hasattr(task, "loss_weight"):
        return float(task.loss_weight(batch))
    return float(next(len(v) for v in batch.values() if isinstance(v, torch.Tensor)))


def lr_factor(step: int, total_steps: int, final_ratio: float) -> float:
    """Linear decay: 1 at step 0, ``final_ratio`` at the last step."""
    if total_steps <= 1:
        return 1.0
    t = min(max(step, 0), total_steps - 1) / (total_steps - 1)
    return 1.0 - (1.0 - final_ratio) * t


@dataclass
class TrainResult:
    run: Path
    epochs: int
    step: int
    history: dict = field(default_factory=dict)
    train_time_s: float = 0.0


class Trainer:
    """Train ``model`` on ``train_set`` with ``task`` under ``cfg.train`` into ``run``.

    ``meta`` (JSON-able) is stored in every checkpoint (e.g. the architecture
    name); on resume it must match what the checkpoint recorded for the keys in
    ``meta_must_match``.
    """

    def __init__(self, model: nn.Module, task: Task, cfg: Config, run: str | Path, train_set: Dataset,
                 val_set: Dataset | None = None, device: str | torch.device = "auto", meta: dict | None = None,
                 meta_must_match: tuple[str, ...] = (), progress: bool = True, log: Callable[[str], None] = print,
                 max_steps_per_epoch: int | None = None):
        distributed.require_group()
        self.cfg = cfg
        self.tc = cfg.train
        self.run = Path(run)
        self.device = resolve_device(device) if isinstance(device, str) else device
        self.world = distributed.world_size()
        self.main = distributed.is_main()  # rank 0: writes the run, logs, shows the progress bar
        self.task = task
        self.train_set = train_set
        self.val_set = val_set
        self.meta = dict(meta or {})
        self.meta_must_match = meta_must_match
        self.progress = progress and self.main
        self.log = distributed.main_only(log)
        self.amp = bool(self.tc.amp) and self.device.type == "cuda"
        if self.tc.amp and not self.amp:
            self.log("note: mixed precision (amp) is only used on CUDA; training in float32")
        n = len(train_set)
        if n == 0:
            raise ValueError("the training set is empty")
        distributed.local_batch(self.tc.batch_size, self.world)  # refuses a batch the processes cannot share
        self.model, note = distributed.sync_batchnorm(model.to(self.device), self.device)
        if note:
            self.log(note)
        self.steps_per_epoch = n // self.tc.batch_size if n >= self.tc.batch_size else 1
        if max_steps_per_epoch:
            self.steps_per_epoch = min(self.steps_per_epoch, max_steps_per_epoch)
        self.total_steps = self.steps_per_epoch * self.tc.epochs
        decay = [p for n_, p in self.model.named_parameters() if p.requires_grad and p.ndim > 1]
        no_decay = [p for n_, p in self.model.named_parameters() if p.requires_grad and p.ndim <= 1]
        if not decay and not no_decay:
            raise ValueError("the model has no trainable parameters")
        self.optimizer = torch.optim.AdamW(
            [{"params": decay, "weight_decay": self.tc.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
            lr=self.tc.lr)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, self.total_steps, self.tc.lr_final_ratio))
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp)
        self.epoch = 0  # completed epochs
        self.step = 0  # optimiser steps taken
        self.history = {"train": [], "epochs": []}
        self.train_time_s = 0.0
        self._tb = None
        self.net = distributed.wrap(self.model, self.device)  # what the steps call: DDP under torchrun

    # ------------------------------------------------------------ checkpoints

    def state(self) -> dict:
        return {
            "branch": self.task.branch,
            "config": self.cfg.to_dict(),
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "history": self.history,
            "train_time_s": self.train_time_s,
            "meta": self.meta,
        }

    def save(self) -> Path:
        d = checkpoint_dir(self.run)
        path = epoch_checkpoint(self.run, self.epoch)
        payload = self.state()
        save_checkpoint(path, payload)
        save_checkpoint(d / LAST, payload)
        return path

    def resume(self, run_or_file: str | Path | None = None) -> None:
        """Continue from a checkpoint (default: this run's ``last.pt``).

        The checkpoint's preset and branch must match; epochs may be raised to
        train longer (the LR schedule is then stretched over the new total). Other
        changed settings are refused unless the command line allows them
        (``resume.allow_overrides``); they are then recorded in ``meta["overrides"]``.
        """
        ckpt = load_checkpoint(run_or_file or self.run, expected_preset=self.cfg.preset, branch=self.task.branch,
                               map_location=self.device)
        for k in self.meta_must_match:
            if ckpt.get("meta", {}).get(k) != self.meta.get(k):
                raise CheckpointError(f"{ckpt['path']}: {k} is {ckpt.get('meta', {}).get(k)!r}, "
                                      f"but this run asks for {self.meta.get(k)!r}")
        if "optimizer" not in ckpt:
            raise CheckpointError(f"{ckpt['path']} holds no optimiser state (an average of checkpoints, from "
                                  "'bevgs average'?); it cannot be resumed: start a new run from it with --init")
        overrides = resume_overrides(ckpt, self.cfg, ckpt["path"])
        if overrides:
            self.meta["overrides"] = overrides
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.scaler.load_state_dict(ckpt["scaler"])
        self.epoch, self.step = int(ckpt["epoch"]), int(ckpt["step"])
        self.history = ckpt["history"]
        self.train_time_s = float(ckpt.get("train_time_s", 0.0))
        # LambdaLR stores only its position; re-apply the factor for this step and total.
        for g, base in zip(self.optimizer.param_groups, self.scheduler.base_lrs):
            g["lr"] = base * lr_factor(self.step, self.total_steps, self.tc.lr_final_ratio)
        self.log(f"resumed from {ckpt['path']} at epoch {self.epoch}, step {self.step}")

    # --------------------------------------------------------------- training

    def _loader(self, dataset, shuffle: bool, epoch: int = 0) -> DataLoader:
        """Training (``shuffle``): this process's share of epoch ``epoch``'s global batches.
        Validation: the whole set in order (rank 0 validates alone)."""
        pin = self.device.type == "cuda"
        if not shuffle:
            g = torch.Generator()
            g.manual_seed(distributed.shuffle_seed(self.tc.seed, epoch))
            return DataLoader(dataset, batch_size=self.tc.batch_size, shuffle=False, num_workers=self.tc.num_workers,
                              generator=g, pin_memory=pin, persistent_workers=False)
        batches = distributed.GlobalBatches(len(dataset), self.tc.batch_size, self.tc.seed, distributed.rank(),
                                            self.world, drop_last=len(dataset) >= self.tc.batch_size)
        batches.set_epoch(epoch)
        return DataLoader(dataset, batch_sampler=batches, num_workers=self.tc.num_workers,
                          generator=batches.generator, pin_memory=pin, persistent_workers=False)

    def _tensorboard(self):
        if self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except Exception:  # tensorboard not installed
                self._tb = False
            else:
                self._tb = SummaryWriter(str(self.run / "tb"))
        return self._tb or None

    def _write_curves(self) -> None:
        atomic_write_text(self.run / "stats" / "curves.json", json.dumps(self.history, indent=1) + "\n")

    def _global_loss(self, loss: torch.Tensor, logs: dict, batch: dict) -> tuple[torch.Tensor, float, dict]:
        """(the loss to back-propagate, the global batch's loss, its logs).

        Alone: the loss as it is. Under DDP, which averages the gradients over the N
        processes, each loss is scaled by N w / W (w its weight, W the global weight) so
        that the average is the loss of the global batch; the logged loss and logs are
        the weighted means over the processes (the same numbers one process logs)."""
        if self.world == 1:
            return loss, float(loss.detach()), logs
        w = loss_weight(self.task, batch)
        means, total = distributed.global_means({"loss": float(loss.detach()), **logs}, w)
        share = w * self.world / total if total else 0.0
        return loss * share, means.pop("loss"), means

    def train_step(self, batch: dict) -> tuple[float, dict]:
        self.net.train()
        batch = move_to(batch, self.device)
        with torch.autocast("cuda", dtype=torch.float16, enabled=self.amp):
            loss, logs = self.task.loss(self.net, batch)
        loss, value, logs = self._global_loss(loss, logs, batch)
        if not math.isfinite(value):  # the global loss: every process stops here together
            raise FloatingPointError(f"non-finite loss {value} at step {self.step}")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(loss).backward()
        if self.tc.grad_clip and self.tc.grad_clip > 0:
            self.scaler.unscale_(self.optimizer)
            logs["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.tc.grad_clip))
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.scheduler.step()
        self.step += 1
        return value, logs

    def validate(self) -> dict:
        """The task's validation on rank 0 (the others get {})."""
        if self.val_set is None or len(self.val_set) == 0 or not self.main:
            return {}
        self.model.eval()
        with torch.no_grad(), torch.autocast("cuda", dtype=torch.float16, enabled=self.amp):
            return self.task.validate(self.model, self._loader(self.val_set, shuffle=False), self.device)

    def fit(self) -> TrainResult:
        from tqdm import tqdm

        distributed.check_same([self.epoch, self.step], "where the run stands (epoch, step)")
        if self.main:
            self.run.mkdir(parents=True, exist_ok=True)
            self.cfg.save(self.run / "config.json")
        if self.epoch >= self.tc.epochs:
            self.log(f"{self.run}: already trained for {self.epoch} of {self.tc.epochs} epochs; nothing to do")
            return TrainResult(self.run, self.epoch, self.step, self.history, self.train_time_s)
        tty = sys.stderr.isatty()
        bar = tqdm(total=self.total_steps, initial=self.step, disable=not self.progress, dynamic_ncols=True,
                   mininterval=0.5 if tty else 30.0, unit="step", desc=f"train {self.task.branch}")
        tb = self._tensorboard() if self.main else None
        log_every = max(1, self.steps_per_epoch // 20)
        try:
            while self.epoch < self.tc.epochs:
                t0 = time.time()
                # augmentations / dropout per epoch, each process its own draws (rank 0: those of one process)
                torch.manual_seed(self.tc.seed * 7919 + self.epoch + 1000003 * distributed.rank())
                losses = []
                loader = self._loader(self.train_set, shuffle=True, epoch=self.epoch)
                for i, batch in enumerate(loader):
                    if i >= self.steps_per_epoch:
                        break
                    loss, logs = self.train_step(batch)
                    losses.append(loss)
                    lr = self.optimizer.param_groups[0]["lr"]
                    bar.set_postfix(epoch=f"{self.epoch + 1}/{self.tc.epochs}", loss=f"{loss:.4f}",
                                    avg=f"{sum(losses) / len(losses):.4f}", lr=f"{lr:.2e}")
                    bar.update(1)
                    if self.step % log_every == 0 or i == 0:
                        self.history["train"].append({"step": self.step, "epoch": self.epoch + 1, "loss": loss,
                                                      "lr": lr, **logs})
                        if tb:
                            tb.add_scalar("train/loss", loss, self.step)
                            tb.add_scalar("train/lr", lr, self.step)
                epoch_time = time.time() - t0
                val = self.validate()
                self.train_time_s += time.time() - t0
                self.epoch += 1
                rec = {"epoch": self.epoch, "step": self.step, "train_loss": sum(losses) / max(1, len(losses)),
                       "lr": self.optimizer.param_groups[0]["lr"], "epoch_time_s": epoch_time,
                       "val": val}
                self.history["epochs"].append(rec)
                if tb:
                    tb.add_scalar("epoch/train_loss", rec["train_loss"], self.step)
                    for k, v in val.items():
                        if isinstance(v, (int, float)) and math.isfinite(v):
                            tb.add_scalar(f"val/{k}", v, self.step)
                if self.main:
                    self.save()
                    self._write_curves()
                distributed.barrier()  # a resume, on any rank, finds this epoch's checkpoint
                vtxt = "  ".join(f"{k} {v:.4f}" for k, v in val.items() if isinstance(v, float))
                msg = f"epoch {self.epoch}/{self.tc.epochs} step {self.step} loss {rec['train_loss']:.4f} {vtxt} " \
                      f"({epoch_time:.0f} s)"
                bar.write(msg) if self.progress else self.log(msg)
        finally:
            bar.close()
            if tb:
                tb.flush()
        return TrainResult(self.run, self.epoch, self.step, self.history, self.train_time_s)


def write_run_info(trainer: Trainer, result: TrainResult, fields: dict, started: float, argv=None) -> dict:
    """Write ``RUN/run.json``: the bevgs version and branch, the branch's own ``fields``,
    then the budget, timings, machine and command line of the run (same keys for every
    branch). ``started`` is the ``time.time()`` this call began. Rank 0 alone writes it."""
    info = {
        "bevgs_version": __version__, "branch": trainer.task.branch, **fields,
        "epochs": result.epochs, "steps": result.step, "batch_size": trainer.tc.batch_size,
        "processes": trainer.world,  # batch_size is the global batch, shared by the processes
        "n_train": len(trainer.train_set), "train_time_s": round(result.train_time_s, 1),
        "wall_time_this_call_s": round(time.time() - started, 1), "device": str(trainer.device),
        "torch_threads": torch.get_num_threads(), "torch": torch.__version__, "python": platform.python_version(),
        "command": argv if argv is not None else sys.argv,
        "final": result.history["epochs"][-1] if result.history["epochs"] else None,
        "overrides": trainer.meta.get("overrides", []),  # settings changed on --resume --override
    }
    if trainer.main:
        atomic_write_text(trainer.run / "run.json", json.dumps(info, indent=2) + "\n")
    return info

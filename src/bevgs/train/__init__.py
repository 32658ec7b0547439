"""Training: a generic trainer (AdamW, linear LR decay, clipping, AMP, checkpoints,
resume, curves) and the geometry branch's task. The texture branch plugs its own
``Task`` into the same ``Trainer``."""

from .checkpoint import CheckpointError, load_checkpoint, resolve_checkpoint, save_checkpoint
from .trainer import Task, Trainer, TrainResult, lr_factor

__all__ = ["CheckpointError", "load_checkpoint", "resolve_checkpoint", "save_checkpoint", "Task", "Trainer",
           "TrainResult", "lr_factor"]

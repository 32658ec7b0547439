"""Training: a generic trainer (AdamW, linear LR decay, clipping, AMP, checkpoints,
resume, curves) and one task per branch: ``geometry`` (the elevation map) and
``texture`` (the grid Gaussians' colours, geometry frozen). Checkpoints are written
in the format of ``bevgs.model.checkpoint``. Under torchrun the same trainer runs in
several processes (``distributed``: DDP on NCCL or gloo, global batches, rank 0 writes).

May import: bevgs, bevgs.config, bevgs.data, bevgs.device, bevgs.eval, bevgs.fileio, bevgs.losses, bevgs.metrics, bevgs.model, bevgs.plane, bevgs.validate
"""

from .geometry import GeometryTask, train_geometry
from .texture import TextureTask, train_texture
from .trainer import Task, Trainer, TrainResult, lr_factor

__all__ = ["GeometryTask", "train_geometry", "TextureTask", "train_texture", "Task", "Trainer", "TrainResult",
           "lr_factor"]

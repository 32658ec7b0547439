"""What a model reads from a batch.

Every model takes the image [B, 3, H, W], K [B, 3, 3] and R_vert2cam [B, 3, 3]. A
model that reads more (the car-plane prior reads the calibration's ``R_l2c``; the
plane-fit oracle the GT) names those batch keys in its ``extra_inputs`` and takes
them as keyword arguments; keys it reads only where a batch has them (the car-plane
prior's ``prior_offset_cm``) are its ``optional_inputs``. ``run_model`` is the one way
to call a model on a batch; ``resized_prediction`` calls a single-image model on a frame
of another size (the multi-view models give theirs the full-resolution frame resized).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def model_inputs(model: nn.Module, batch: dict, missing_ok: bool = False) -> dict:
    """The keyword inputs ``model`` reads from ``batch`` beyond image, K and R_vert2cam.

    A key the batch lacks is an error, unless ``missing_ok``: then it is left out and the
    model uses its default (the car-plane prior without ``R_l2c``: a level car). An
    optional input is passed where the batch has it."""
    keys = tuple(getattr(model, "extra_inputs", ()))
    missing = [k for k in keys if k not in batch]
    if missing and not missing_ok:
        raise KeyError(f"{type(model).__name__} needs the batch keys {missing}")
    keys += tuple(getattr(model, "optional_inputs", ()))
    return {k: batch[k] for k in keys if k in batch}


def reads_the_mount(model: nn.Module) -> bool:
    """Whether ``model`` (a bevgs model, an ONNX graph or a baseline) takes the calibration's
    mount ``R_l2c`` (the car-plane prior), which ``--lane-pitch`` and ``--track-plane`` turn."""
    return "R_l2c" in tuple(getattr(model, "extra_inputs", ()))


def require_mount(model: nn.Module, flag: str, name: str = "this model") -> None:
    """Raise ValueError unless ``model`` (called ``name`` in the message) takes the mount that
    ``flag`` turns."""
    if not reads_the_mount(model):
        raise ValueError(f"{flag} turns the car plane's mount, and {name} reads none (give it to a model with "
                         "the car-plane prior, or to the car-plane or warp baseline)")


def run_model(model: nn.Module, batch: dict, missing_ok: bool = False) -> dict:
    """``model``'s output on a batch (a dict of tensors with the keys it reads)."""
    return model(batch["image"], batch["K"], batch["R_vert2cam"], **model_inputs(model, batch, missing_ok))


def scale_K(K: torch.Tensor, sy: float, sx: float) -> torch.Tensor:
    """[B, 3, 3] intrinsics for an image resized by (sy, sx) (``frames.scale_intrinsics``:
    centres at integers, u -> (u + 0.5) s - 0.5)."""
    out = K.clone()
    out[:, 0, 0] *= sx
    out[:, 0, 1] *= sx
    out[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    out[:, 1, 1] *= sy
    out[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    return out


def resized_prediction(mono: nn.Module, image_size, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None) -> dict:
    """``mono`` on ``image`` resized to ``image_size`` (h, w; bilinear, antialiased, K scaled
    with it), given the mount and the prior's offset where it reads them -> its output dict."""
    H, W = image.shape[-2:]
    h, w = image_size
    if (H, W) != (h, w):
        small = F.interpolate(image.float(), size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        Ks = scale_K(K.float(), h / H, w / W)
    else:
        small, Ks = image.float(), K.float()
    kw = {}
    if "R_l2c" in getattr(mono, "extra_inputs", ()):
        kw["R_l2c"] = R_l2c
    if prior_offset_cm is not None and "prior_offset_cm" in getattr(mono, "optional_inputs", ()):
        kw["prior_offset_cm"] = prior_offset_cm
    return mono(small, Ks, R_vert2cam.float(), **kw)

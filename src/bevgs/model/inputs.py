"""What a model reads from a batch.

Every model takes the image [B, 3, H, W], K [B, 3, 3] and R_vert2cam [B, 3, 3]. A
model that reads more (the car-plane prior reads the calibration's ``R_l2c``; the
plane-fit oracle the GT) names those batch keys in its ``extra_inputs`` and takes
them as keyword arguments; keys it reads only where a batch has them (the car-plane
prior's ``prior_offset_cm``) are its ``optional_inputs``. ``run_model`` is the one way
to call a model on a batch.
"""

from __future__ import annotations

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

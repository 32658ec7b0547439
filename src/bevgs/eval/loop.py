"""The evaluation loop: a model over the batches of a split, with the geometry metrics.

Every evaluation runs this one loop: ``bevgs eval`` of a geometry run or a full model,
and the validation of both trainers. What differs between them (rendering novel
views, a validation loss) plugs in as ``on_batch``.

Where a batch says how far off the plane under the model may be (``plane_sd_cm``, from
``bevgs eval --track-plane``), the uncertainty the evaluation reports and calibrates is
the elevation's sd: the model's spread and the plane's sd together
(``bevgs.plane.track.elevation_sd``); ``bin_calibration`` keeps the spread alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

import numpy as np
import torch
from torch import nn

from ..device import move_to
from ..metrics import GeometryMetrics, UncertaintyCalibration
from ..model.inputs import run_model
from ..plane.track import elevation_sd


@dataclass
class Predictions:
    """What one pass over a split gives."""

    geometry: GeometryMetrics  # per-sample rows (``name`` = frame time, ``sequence``) and the summary
    elevation: np.ndarray  # [N, 164, 64] cm, predicted
    uncertainty: np.ndarray  # [N, 164, 64] cm (zeros for models without one), with the plane's sd where given
    calibration: UncertaintyCalibration | None = None  # that uncertainty against |error| over the valid cells
    bin_calibration: UncertaintyCalibration | None = None  # the model's spread alone, where the plane's sd was added


@torch.no_grad()
def evaluate(model: nn.Module, batches: Iterable[dict], device="cpu", progress: bool = False,
             on_batch: Callable[[dict, dict, int], None] | None = None) -> Predictions:
    """Run ``model`` (in eval mode) over ``batches`` (e.g. a DataLoader of a split).

    ``on_batch(batch, out, start)`` is called after each batch with the batch on the
    device, the model's output and the index of the batch's first sample.
    """
    from tqdm import tqdm

    model.eval()
    acc = GeometryMetrics()
    calibration, bin_calibration = UncertaintyCalibration(), None
    preds, uncs = [], []
    start = 0
    for batch in tqdm(batches, desc="eval", unit="batch", disable=not progress):
        batch = move_to(batch, device)
        out = run_model(model, batch)
        ele = out["elevation"].float().cpu()
        acc.update(ele, batch["ele_gt"].cpu(), batch["valid"].cpu(), names=batch.get("time"),
                   sequences=batch.get("sequence"))
        preds.append(ele.numpy())
        spread = out["uncertainty"].float().cpu().numpy() if "uncertainty" in out else np.zeros_like(preds[-1])
        if "plane_sd_cm" in batch:
            bin_calibration = bin_calibration or UncertaintyCalibration()
            bin_calibration.update(preds[-1], spread, batch["ele_gt"].cpu(), batch["valid"].cpu())
            spread = elevation_sd(spread, batch["plane_sd_cm"].float().cpu().numpy())
        uncs.append(spread)
        calibration.update(preds[-1], uncs[-1], batch["ele_gt"].cpu(), batch["valid"].cpu())
        if on_batch is not None:
            on_batch(batch, out, start)
        start += len(ele)
    if not preds:
        raise ValueError("the evaluation split is empty")
    return Predictions(acc, np.concatenate(preds), np.concatenate(uncs), calibration, bin_calibration)

"""The evaluation loop: a model over the batches of a split, with the geometry metrics.

Every evaluation runs this one loop: ``bevgs eval`` of a geometry run or a full model,
and the validation of both trainers. What differs between them (rendering novel
views, a validation loss) plugs in as ``on_batch``.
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


@dataclass
class Predictions:
    """What one pass over a split gives."""

    geometry: GeometryMetrics  # per-sample rows (``name`` = frame time, ``sequence``) and the summary
    elevation: np.ndarray  # [N, 164, 64] cm, predicted
    uncertainty: np.ndarray  # [N, 164, 64] cm (zeros for models without one)
    calibration: UncertaintyCalibration | None = None  # spread against |error| over the valid cells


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
    calibration = UncertaintyCalibration()
    preds, uncs = [], []
    start = 0
    for batch in tqdm(batches, desc="eval", unit="batch", disable=not progress):
        batch = move_to(batch, device)
        out = run_model(model, batch)
        ele = out["elevation"].float().cpu()
        acc.update(ele, batch["ele_gt"].cpu(), batch["valid"].cpu(), names=batch.get("time"),
                   sequences=batch.get("sequence"))
        preds.append(ele.numpy())
        uncs.append(out["uncertainty"].float().cpu().numpy() if "uncertainty" in out else np.zeros_like(preds[-1]))
        calibration.update(preds[-1], uncs[-1], batch["ele_gt"].cpu(), batch["valid"].cpu())
        if on_batch is not None:
            on_batch(batch, out, start)
        start += len(ele)
    if not preds:
        raise ValueError("the evaluation split is empty")
    return Predictions(acc, np.concatenate(preds), np.concatenate(uncs), calibration)

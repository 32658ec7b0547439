"""The scale of a geometry model's spread, fitted on frames it was trained on (``bevgs calibrate``).

The offset bins' std ranks a model's errors, but its size is not the errors' size: on the
training frames of ``data/g_train`` the shipped geometry's spread is about twice their
rms. And where the plane under the model has an sd of its own (``bevgs eval
--track-plane``: ``TrackPlane.sd_map``), what the evaluation reports is the two together
(``elevation_sd``), so a spread too large for its errors drowns the plane's part, which
ranks the frames. ``fit_spread_factor`` finds the factor c that makes the elevation's sd the
errors' rms over the cells given: mean(c^2 s^2 + p^2) = mean(e^2), with s the model's
spread, p the plane's sd (0 without one) and e the error. The model's ``spread_scale``
(``ModelConfig``) is multiplied by c, so a calibrated model puts it out as its
``uncertainty`` everywhere: ``bevgs eval``, ``reconstruct``, maps and ONNX graphs.

The fit holds for the plane it was made with: fit with ``--track-plane`` for a model run
with it, without for one run on its own car plane (there the spread must also cover the
plane's error, which the bins know nothing of).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from ..metrics.geometry import spearman_rho
from ..plane.track import elevation_sd
from .loop import evaluate


@dataclass
class SpreadFit:
    """What ``calibrate_spread`` measured on the frames it read (rms over their valid cells, cm)."""

    factor: float  # the model's spread is multiplied by this
    spread_scale: float  # the model's spread_scale after the fit
    frames: int
    cells: int
    rms_error_cm: float
    rms_spread_cm: float  # the model's spread before the fit
    rms_plane_sd_cm: float  # the plane's sd given with the frames (0: none)
    rho_before: float | None  # Spearman rho of the elevation's sd and |error|, before and after
    rho_after: float | None

    def to_dict(self) -> dict:
        return asdict(self)


def fit_spread_factor(error: np.ndarray, spread: np.ndarray, plane_sd: np.ndarray | None = None) -> float:
    """c with mean(c^2 spread^2 + plane_sd^2) = mean(error^2) over the cells given (1-D
    arrays of one length, cm). Refused where the spread is 0 everywhere, or where the
    plane's sd alone is as large as the errors (then no spread fits)."""
    e2, s2 = float(np.mean(np.square(error, dtype=np.float64))), float(np.mean(np.square(spread, dtype=np.float64)))
    p2 = 0.0 if plane_sd is None else float(np.mean(np.square(plane_sd, dtype=np.float64)))
    if not np.isfinite([e2, s2, p2]).all():
        raise ValueError("the errors, spread or plane sd hold NaN or inf values")
    if s2 <= 0.0:
        raise ValueError("the model's spread is 0 on every cell: there is nothing to scale")
    if e2 <= p2:
        raise ValueError(f"the plane's sd alone (rms {math.sqrt(p2):.3f} cm) is as large as the errors "
                         f"(rms {math.sqrt(e2):.3f} cm): no spread fits them")
    return math.sqrt((e2 - p2) / s2)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a, dtype=np.float64))))


def spread_frames(n: int, frames: int | None) -> list[int]:
    """``frames`` indices spread evenly over ``n`` (all of them for None or ``frames >= n``)."""
    if frames is None or frames >= n:
        return list(range(n))
    return sorted({int(i) for i in np.linspace(0, n - 1, frames).round()})


def calibrate_spread(model: torch.nn.Module, dataset: Dataset, spread_scale: float, frames: int | None = None,
                     device="cpu", batch_size: int = 4, progress: bool = True) -> SpreadFit:
    """Run ``model`` (whose config's ``spread_scale`` is ``spread_scale``) over ``frames``
    frames of ``dataset`` spread evenly over it, and fit its spread's factor
    (``fit_spread_factor``) against its errors there, with the plane's sd where the
    samples carry one (``plane_sd_cm``)."""
    idx = spread_frames(len(dataset), frames)
    cells = {"e": [], "s": [], "p": []}

    def collect(batch, out, start):
        v = batch["valid"].bool().cpu()
        cells["e"].append((out["elevation"].float().cpu() - batch["ele_gt"].float().cpu())[v].numpy())
        cells["s"].append(out["uncertainty"].float().cpu()[v].numpy())
        if "plane_sd_cm" in batch:
            cells["p"].append(batch["plane_sd_cm"].float().cpu()[v].numpy())

    evaluate(model, DataLoader(Subset(dataset, idx), batch_size=batch_size, shuffle=False), device, progress,
             on_batch=collect)
    e, s = np.abs(np.concatenate(cells["e"])), np.concatenate(cells["s"])
    p = np.concatenate(cells["p"]) if cells["p"] else np.zeros_like(s)
    if not e.size:
        raise ValueError("the frames read have no valid cells: nothing to fit")
    c = fit_spread_factor(e, s, p)
    return SpreadFit(c, spread_scale * c, len(idx), int(e.size), _rms(e), _rms(s), _rms(p),
                     spearman_rho(elevation_sd(s, p), e), spearman_rho(elevation_sd(c * s, p), e))

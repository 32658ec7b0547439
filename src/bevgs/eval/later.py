"""``bevgs eval --later-frames N``: each frame's shape fused with its drive's next N frames'
(``bevgs.mapping.later``), then scored as the frames themselves are.

For recorded drives, as ``next`` is: the later frames' predictions are the evaluation's own
(each from its own images), placed by the split's INS records. A frame is fused only with
frames of its own chunk and sequence that follow it in time; ``metrics.json`` says under
``later_frames`` which it took, and what the frames scored before.
"""

from __future__ import annotations

import numpy as np

from ..data.rsrd import load_gt
from ..frames import valid_elevation_mask
from ..mapping.fusion import DISTANCE_POWER
from ..mapping.later import PlacedFrame, fuse_later_frames
from ..metrics import GeometryMetrics, UncertaintyCalibration
from .loop import Predictions

#: The keys of the summary repeated under ``later_frames.before`` (the frames unfused).
BEFORE_KEYS = ("aae_cm", "rmse_cm", "plane_free_aae_cm", "relief_gain", "relief_corr")


def _drives(frames) -> list[list[int]]:
    """Indices of ``frames`` (``data.rsrd.Frame``) grouped by chunk and sequence, each group in time order."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, f in enumerate(frames):
        groups.setdefault((f.chunk, f.sequence), []).append(i)
    return [sorted(g, key=lambda i: frames[i].record["time"]) for g in groups.values()]


def with_later_frames(pred: Predictions, dataset, later: int, power: float = DISTANCE_POWER) -> tuple[Predictions, dict]:
    """(``pred`` with each frame fused with up to ``later`` later frames of its drive, rescored;
    what was done, for ``metrics.json``). ``dataset``: the ``Samples`` of an ``RSRDDataset``
    ``pred`` was computed on, in its order."""
    base = getattr(dataset, "base", dataset)
    frames = base.frames[:len(pred.elevation)]
    placed = []
    for i, f in enumerate(frames):
        cal = base.calibration(f.record["time"])
        placed.append(PlacedFrame(pred.elevation[i], pred.uncertainty[i], f.record, cal.R, cal.T))
    elevation, uncertainty = pred.elevation.copy(), pred.uncertainty.copy()
    rows = [None] * len(frames)
    for drive in _drives(frames):
        fused = fuse_later_frames([placed[i] for i in drive], later, power,
                                  times=[frames[i].record["time"] for i in drive])
        for i, r in zip(drive, fused):
            elevation[i], uncertainty[i] = r.elevation, r.uncertainty
            rows[i] = {"time": frames[i].record["time"], "later": r.later}
    acc, calibration = GeometryMetrics(), UncertaintyCalibration()
    for i, f in enumerate(frames):
        gt, mask = load_gt(base.layout.gt_path(base.split, f.record["time"]))
        valid = valid_elevation_mask(gt, mask)
        acc.update(elevation[i], gt, valid, names=[f.record["time"]], sequences=[f.sequence])
        calibration.update(elevation[i][None], uncertainty[i][None], gt[None], valid[None])
    before = pred.geometry.summary()
    before = {k: before[k] for k in BEFORE_KEYS}
    if pred.calibration is not None:
        before["spearman_rho"] = pred.calibration.summary().get("spearman_rho")
    without = [r["time"] for r in rows if not r["later"]]
    info = {"max_frames": later, "distance_power": power, "n_frames_with_later": len(rows) - len(without),
            "frames_without_later": without, "before": before, "frames": rows}
    return Predictions(acc, elevation, uncertainty, calibration), info

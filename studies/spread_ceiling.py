"""Study: produced the uncertainty ceilings of docs/results.md (a spread blind to the frame's plane: rho about 0.3).

How well can any uncertainty rank a geometry model's errors without seeing each frame's plane?

Not a speed benchmark but a bound for the uncertainty's Spearman rho (``bevgs eval``'s
``spearman_rho``: spread against |error| over all valid cells of a split). A model's error
in a cell is its frame's error plane (the least-squares plane of the error map: on the
``rest`` pose data mostly the suspension's pitch and roll, which one image barely shows)
plus the shape error left around it. This script evaluates a geometry model on a split and
ranks its |error| by four spreads:

* ``model``: the model's own spread (the offset bins' standard deviation);
* ``cell_mean``: each cell's mean |error| over the split itself, the best spread that knows
  only where a cell lies (an oracle: it is fitted on the very errors it ranks);
* ``frame_blind``: an oracle that knows every cell's shape error exactly and not the
  frame's plane: E |p + s| with s the cell's shape error and p running over the split's
  plane errors at that cell. No spread that cannot see the frame's plane ranks the errors
  much better than this;
* ``frame_plane``: |the frame's own plane error| at the cell, an oracle that sees the plane.

    OMP_WAIT_POLICY=passive python studies/spread_ceiling.py DATA_ROOT [--ckpt RUN] \\
        [--split test] [--limit N] [--threads 2] [--track-plane] [--out ceiling.json]

``--track-plane`` gives the model each frame's track tilt and offset first (``bevgs eval
--plane track``), so that most of the frame's plane error is gone.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from bevgs.data.samples import open_samples
from bevgs.eval.loop import evaluate
from bevgs.metrics.geometry import relief, spearman_rho
from bevgs.model.inputs import require_mount
from bevgs.model.loading import load_model
from bevgs.plane.samples import plane_samples

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)


def split_errors(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(plane [N, 164, 64], shape [N, 164, 64]) of the error maps pred - gt: each frame's
    least-squares error plane over its valid cells and what is left; NaN outside them."""
    err = (pred - gt).astype(np.float64)
    shape = np.stack([relief(e, v) for e, v in zip(err, valid)])
    return err - shape, shape


def frame_blind_spread(plane: np.ndarray, shape: np.ndarray) -> np.ndarray:
    """[N, 164, 64]: for each frame and cell, the mean over the split's frames f' of
    |plane_f'(cell) + shape(cell)| (NaN planes, where a cell is not valid, left out)."""
    out = np.empty_like(shape)
    for f in range(len(shape)):
        with warnings.catch_warnings():  # a cell no frame has valid: NaN, and never ranked
            warnings.simplefilter("ignore", RuntimeWarning)
            out[f] = np.nanmean(np.abs(plane + shape[f][None]), axis=0)
    return out


def ceilings(pred: np.ndarray, spread: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """Spearman rho of |pred - gt| over the valid cells against each spread of the docstring."""
    abs_err = np.abs(pred - gt)
    plane, shape = split_errors(pred, gt, valid)
    masked = np.where(valid, abs_err, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        cell_mean = np.broadcast_to(np.nanmean(masked, axis=0), abs_err.shape)
    spreads = {"model": spread, "cell_mean": cell_mean, "frame_blind": frame_blind_spread(plane, shape),
               "frame_plane": np.abs(plane)}
    e = abs_err[valid]
    return {name: spearman_rho(s[valid], e) for name, s in spreads.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1].split("\n")[0])
    ap.add_argument("root")
    ap.add_argument("--ckpt", help="a geometry or texture run, or a model file (default: the shipped model)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, help="the split's first N frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--track-plane", action="store_true", help="give the model the track's tilt and offset")
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_model(args.ckpt, device="cpu")
    dataset = open_samples(args.root, loaded.config, args.split, "geometry", limit=args.limit)
    if args.track_plane:
        require_mount(loaded.model, "--plane track", "the model")
        dataset = plane_samples("track", dataset, args.root, args.split, loaded.config)
    pred = evaluate(loaded.model, DataLoader(dataset, batch_size=4), "cpu")
    samples = [dataset[i] for i in range(len(dataset))]
    gt = np.stack([s["ele_gt"].numpy() for s in samples]).astype(np.float64)
    valid = np.stack([s["valid"].numpy() for s in samples]).astype(bool)
    rho = ceilings(pred.elevation.astype(np.float64), pred.uncertainty.astype(np.float64), gt, valid)
    res = {"root": args.root, "ckpt": loaded.path, "split": args.split, "n_frames": len(dataset),
           "track_plane": args.track_plane,
           "spearman_rho": rho}
    print(f"{len(dataset)} frames, Spearman rho of |error| against: " +
          ", ".join(f"{k} {v:.3f}" for k, v in rho.items() if v is not None))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    record("spread_ceiling", res)


if __name__ == "__main__":
    main()

"""Study: produced the tuning tables of docs/results.md, "A recorded drive's later frames".

How much does fusing each frame with its drive's later frames (``mapping.later``, ``bevgs
eval --later-frames``) gain, and how do its choices move it? The shipped model with the
views' relief (``--sources right --sweep-readout relief``, the shipped relief head) runs once
over a split; its predictions are cached (``--cache FILE.npz``: a later run with the same
file skips the model), then fused with each setting and scored as ``bevgs eval`` scores a
split (the cache's "alone" row is ``bevgs eval``'s own numbers):

* ``N``: the later frames taken per frame (``--later``, default 1, 2, 3, 10);
* ``p``: the distance power of the weights (``--powers``; the map's 4 kept);
* the levelling off (``level``: the carried shapes taken about their own planes);
* the share of the frame's own variance kept (``--shares``; ``PLANE_VARIANCE_SHARE``).

    OMP_WAIT_POLICY=passive python studies/later_frames.py data/tx_tune --cache tune.npz \\
        [--sources right] [--threads 1]

Printed as a table and written to ``results/later_frames.json`` (``bench/_record.py``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from bevgs.data.manifest import nominal_camera_height
from bevgs.eval.geometry import sweep_samples
from bevgs.eval.later import with_later_frames
from bevgs.eval.loop import Predictions, evaluate
from bevgs.mapping import later as L
from bevgs.metrics import GeometryMetrics, UncertaintyCalibration
from bevgs.model import load_model
from bevgs.model.sweep_plane import SweepPlaneGeometry

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record, this_command  # noqa: E402  (bench/_record.py)


def predictions(data, sources, cache: Path) -> dict:
    """Elevation, uncertainty, GT and valid [N, 164, 64] of the shipped model with the views'
    relief over ``sources`` on the test split of ``data`` (from ``cache`` when it is there)."""
    if cache.is_file():
        return dict(np.load(cache))
    loaded = load_model()
    cfg = loaded.config
    model = SweepPlaneGeometry(loaded.model.geometry, tuple(cfg.data.input_size), sources,
                               nominal_camera_height(data), readout="relief").eval()
    cfg.data.image_scale = 1.0
    ds = sweep_samples(data, cfg, "test", model.sweep)
    gts, valids = [], []
    pred = evaluate(model, DataLoader(ds, batch_size=4), "cpu", True,
                    lambda b, o, s: (gts.append(b["ele_gt"].numpy()), valids.append(b["valid"].numpy())))
    out = {"elevation": pred.elevation, "uncertainty": pred.uncertainty, "gt": np.concatenate(gts),
           "valid": np.concatenate(valids)}
    np.savez(cache, **out)
    return out


def score(elevation, uncertainty, gt, valid) -> dict:
    acc, cal = GeometryMetrics(), UncertaintyCalibration()
    acc.update(elevation, gt, valid)
    cal.update(elevation, uncertainty, gt, valid)
    s = acc.summary()
    return {k: s[k] for k in ("aae_cm", "plane_free_aae_cm", "relief_gain", "relief_corr")} | {
        "spearman_rho": cal.summary()["spearman_rho"]}


def fused(pred: dict, base, later: int, power: float) -> tuple[np.ndarray, np.ndarray]:
    """The cached predictions fused with their later frames as ``bevgs eval --later-frames`` fuses them."""
    cached = Predictions(GeometryMetrics(), pred["elevation"], pred["uncertainty"])
    out, _ = with_later_frames(cached, base, later, power)
    return out.elevation, out.uncertainty


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data")
    ap.add_argument("--cache", type=Path, required=True)
    ap.add_argument("--sources", default="right")
    ap.add_argument("--later", default="1,2,3,10")
    ap.add_argument("--powers", default="2,6,8,12")
    ap.add_argument("--shares", default="0,0.5,0.7,1")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from bevgs.config import get_preset
    from bevgs.data.rsrd import RSRDDataset

    pred = predictions(args.data, tuple(args.sources.split(",")), args.cache)
    cfg = get_preset("cpu")
    base = RSRDDataset(args.data, split="test", config=cfg.data)
    rows = {"alone": score(pred["elevation"], pred["uncertainty"], pred["gt"], pred["valid"])}
    for n in (int(v) for v in args.later.split(",")):
        rows[f"N={n}"] = score(*fused(pred, base, n, L.DISTANCE_POWER), pred["gt"], pred["valid"])
    for p in (float(v) for v in args.powers.split(",")):
        rows[f"N=10, p={p:g}"] = score(*fused(pred, base, 10, p), pred["gt"], pred["valid"])
    level = L.level
    try:
        L.level = lambda carried, own, w_own, w_carried: carried.shape
        rows["N=10, not levelled"] = score(*fused(pred, base, 10, L.DISTANCE_POWER), pred["gt"], pred["valid"])
    finally:
        L.level = level
    share = L.PLANE_VARIANCE_SHARE
    try:
        for sh in (float(v) for v in args.shares.split(",")):
            L.PLANE_VARIANCE_SHARE = sh
            rows[f"N=10, variance share {sh:g}"] = score(*fused(pred, base, 10, L.DISTANCE_POWER), pred["gt"],
                                                         pred["valid"])
    finally:
        L.PLANE_VARIANCE_SHARE = share
    print("| setting | AAE (cm) | plane-free | relief gain / corr | rho |\n|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['aae_cm']:.4f} | {r['plane_free_aae_cm']:.4f} | {r['relief_gain']:.3f} / "
              f"{r['relief_corr']:.3f} | {r['spearman_rho']:.3f} |")
    record("later_frames", {"data": args.data, "sources": args.sources, "rows": rows}, this_command())


if __name__ == "__main__":
    main()

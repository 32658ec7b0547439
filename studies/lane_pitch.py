"""Study: produced the lane-pitch table of docs/results.md and the default PlaneConfig.pitch_prior_cm_per_m and se_floor_cm_per_m.

Can lane markings show the body's pitch against the road? How well, and what it is worth.

Not a speed benchmark. ``bevgs.plane.lanes`` reads the road's tilt against the car
plane (cm of elevation per m of distance) from two or more straight lane markings in one
image (the module docstring says how). For each frame of a split this script compares it
with the GT's tilt against the car plane (``tilt_gt``: the z-coefficient of the
least-squares plane of GT - car plane over the valid cells, cm/m).

A frame is ``gated`` when the markings gave a tilt with a standard error below
``--max-se`` and |tilt| below ``--max-abs`` (by default ``LanePitch.usable``'s bounds). On the gated frames the script reports the
correlation of tilt and tilt_gt and the least-squares gain k of tilt_gt ~ k tilt. With
``--ckpt`` it also evaluates that geometry model and gives its AAE on the gated frames as it
is and with ``LanePitch.correction`` added (the tilt shrunk by its posterior weight under
the ``--prior`` spread, times z), or with ``--gain k``: k x tilt x z (k fitted on training
frames); and, without ``--gain``, run again with the mount turned by the shrunk tilt
(``LanePitch.mount``: the model's car-plane prior then carries it).

    OMP_WAIT_POLICY=passive python studies/lane_pitch.py data/g_train --split train --every 8
    OMP_WAIT_POLICY=passive python studies/lane_pitch.py data/f_test --ckpt runs/geo_shape2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from bevgs.config import DataConfig, PlaneConfig
from bevgs.data.rsrd import RSRDDataset
from bevgs.data.samples import open_samples
from bevgs.eval.loop import evaluate
from bevgs.frames import GEOMETRY_GRID
from bevgs.model.inputs import run_model
from bevgs.model.loading import load_model
from bevgs.plane.car import car_plane_elevation
from bevgs.plane.lanes import USABLE_ABS_CM_PER_M, USABLE_SE_CM_PER_M, lane_pitch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)


def gt_tilt(sample: dict) -> float:
    """cm/m: the z-coefficient of the least-squares plane of GT - car plane over the valid cells."""
    car = car_plane_elevation(sample["R_l2c"][None], sample["R_vert2cam"][None])[0].numpy()
    v = sample["valid"].numpy().astype(bool)
    x, z = (np.asarray(c) for c in GEOMETRY_GRID.centres())
    A = np.stack([np.ones(v.sum()), x[v], z[v]], 1)
    coef, *_ = np.linalg.lstsq(A, (sample["ele_gt"].numpy() - car)[v], rcond=None)
    return float(coef[2])


def measure(dataset, indices) -> tuple[list[dict], dict]:
    """Per-frame rows and {index: LanePitch}."""
    rows, found = [], {}
    for i in indices:
        s = dataset[i]
        lp = lane_pitch(s["image"], s["K"], s["R_vert2cam"], s["R_l2c"])
        found[i] = lp
        rows.append({"index": i, "time": s["time"], "tilt_gt": gt_tilt(s), "n_lines": len(lp.lines),
                     **({"tilt": lp.tilt_cm_per_m, "se": lp.se_cm_per_m} if lp.found else {})})
    return rows, found


def model_aae(ckpt: str, root: str, split: str, rows: list[dict], found: dict, prior: float,
              gain: float | None = None) -> dict:
    """AAE of the geometry model on the gated frames, as it is and with the lane correction
    (the shrunk tilt x z, or with ``gain``: gain x tilt x z)."""
    loaded = load_model(ckpt, device="cpu")
    subset = Subset(open_samples(root, loaded.config, split, "geometry"), [r["index"] for r in rows])
    pred = evaluate(loaded.model, DataLoader(subset, batch_size=4), "cpu").elevation
    z = np.asarray(GEOMETRY_GRID.centres()[1])
    before, after, via_mount = [], [], []
    for i, (p, r) in enumerate(zip(pred, rows)):
        s = subset[i]
        if s["time"] != r["time"]:
            raise RuntimeError(f"frame {i}: the model's split gives {s['time']}, the measurement {r['time']}")
        v, gt = s["valid"].numpy().astype(bool), s["ele_gt"].numpy()
        before.append(np.abs(p - gt)[v].mean())
        lp = found[r["index"]]
        priors = PlaneConfig(pitch_prior_cm_per_m=prior)
        fix = lp.correction(plane=priors) if gain is None else gain * lp.tilt_cm_per_m * z
        after.append(np.abs(p + fix - gt)[v].mean())
        if gain is None:  # the model run again with the mount turned by the tilt (its prior carries it)
            batch = {k: (t[None] if torch.is_tensor(t) else [t]) for k, t in s.items()}
            batch["R_l2c"] = lp.mount(s["R_l2c"], priors)[None]
            with torch.no_grad():
                q = run_model(loaded.model, batch)["elevation"][0].numpy()
            via_mount.append(np.abs(q - gt)[v].mean())
    how = {"prior_cm_per_m": prior} if gain is None else {"gain": gain}
    return {"ckpt": loaded.path, **how, "aae_cm": float(np.mean(before)),
            "aae_corrected_cm": float(np.mean(after)),
            **({"aae_via_mount_cm": float(np.mean(via_mount))} if via_mount else {})}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1].split("\n")[0])
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--every", type=int, default=1, help="every Nth frame of the split")
    ap.add_argument("--image-scale", type=float, default=1.0, help="of the cropped image (1: 528x960)")
    ap.add_argument("--max-se", type=float, default=USABLE_SE_CM_PER_M, help="gate: largest standard error (cm/m)")
    ap.add_argument("--max-abs", type=float, default=USABLE_ABS_CM_PER_M, help="gate: largest |tilt| (cm/m)")
    ap.add_argument("--prior", type=float, default=PlaneConfig().pitch_prior_cm_per_m,
                    help="the tilt's prior spread (cm/m)")
    ap.add_argument("--ckpt", help="a geometry model to correct on the gated frames")
    ap.add_argument("--gain", type=float, help="correct by gain x tilt x z instead of the shrunk tilt (a gain "
                                               "fitted on training frames)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="write the per-frame rows and the summary as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = RSRDDataset(args.root, args.split, DataConfig(image_scale=args.image_scale))
    rows, found = measure(data, range(0, len(data), args.every))
    gated = [r for r in rows if "tilt" in r and r["se"] < args.max_se and abs(r["tilt"]) < args.max_abs]
    res = {"root": args.root, "split": args.split, "n_frames": len(rows),
           "with_two_lines": sum("tilt" in r for r in rows), "gated": len(gated)}
    if len(gated) >= 3:
        tilt, gt = np.array([r["tilt"] for r in gated]), np.array([r["tilt_gt"] for r in gated])
        k = float(tilt @ gt / (tilt @ tilt))
        res.update(corr=float(np.corrcoef(tilt, gt)[0, 1]), gain=k, tilt_gt_sd=float(gt.std()),
                   residual_sd=float(np.std(gt - k * tilt)))
    if args.ckpt and gated:
        res["model"] = model_aae(args.ckpt, args.root, args.split, gated, found, args.prior, args.gain)
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({**res, "frames": rows}, indent=2) + "\n")
    record("lane_pitch", res)


if __name__ == "__main__":
    main()

"""Study: produced the default PlaneConfig.track_sd_scale and roll_prior_cm_per_m and the track-plane tables of docs/results.md.

Not a speed benchmark: how well the drive's own poses correct the car plane.

For every frame of a split, ``bevgs.plane.track`` fits the car plane's offset and
tilt to the road under the other frames' cameras (``--past``: the earlier ones alone, as
a car has them). This script scores, against the GT,
the car plane, the car plane turned by the fitted tilt (what ``bevgs eval --plane track``
gives a model), the car plane with the offset too, and the plane-fit oracle; and, with
``--ckpt``, a geometry model given the turned mount. It also reports how the fitted tilt
follows the GT's own tilt against the car plane (correlation, and the least-squares gain
of the GT's tilt on it) and the share of frames with another frame in reach, and how the
fit's own uncertainty holds against the plane error of the car plane it moved: of that
error's least-squares plane, the rms of its offset and slope along the path over the rms
of ``TrackPlane.sd_map`` at scale 1 without the roll, and the sd of its slope across the
road (what ``PlaneConfig.track_sd_scale`` and ``roll_prior_cm_per_m`` are set to, from the
training frames; ``bevgs calibrate`` refits them, ``bevgs.plane.fit``), and Spearman's rho
of ``sd_map`` against the cells' |error|.

    python studies/track_plane.py data/g_train --split train --every 4 [--past]
    python studies/track_plane.py data/f_test [--ckpt runs/geo_shape2] [--past]
"""

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from bevgs.data import RSRDDataset
from bevgs.data.rsrd import load_gt
from bevgs.data.manifest import nominal_camera_height
from bevgs.frames import GEOMETRY_GRID, ins_pose, valid_elevation_mask
from bevgs.metrics.geometry import relief, spearman_rho
from bevgs.plane.car import CarPlane
from bevgs.plane.track import track_planes

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)


def error_plane(err: np.ndarray, v: np.ndarray, gx, gz) -> tuple[float, float, float]:
    """(offset cm at x = z = 0, slope across cm/m, slope along cm/m) of the least-squares
    plane of ``err`` over the valid cells."""
    A = np.stack([np.ones(v.sum()), gx[v], gz[v]], 1)
    a, across, along = np.linalg.lstsq(A, err[v], rcond=None)[0]
    return float(a), float(across), float(along)


def gt_tilt(err: np.ndarray, v: np.ndarray, gx, gz) -> float:
    """The z-tilt (cm/m) of the least-squares plane of ``err`` over the valid cells."""
    return error_plane(err, v, gx, gz)[2]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--every", type=int, default=1, help="score every N-th frame (all are read)")
    ap.add_argument("--ckpt", help="also score this geometry model (car-plane prior) given the turned mount")
    ap.add_argument("--past", action="store_true", help="read the earlier frames alone")
    ap.add_argument("--out", help="write the numbers as JSON here")
    args = ap.parse_args()
    ds = RSRDDataset(args.root, args.split)
    height = nominal_camera_height(args.root)
    records = [f.record for f in ds.frames]
    planes = track_planes(records, ds.calibration, height, causal=args.past)
    model = None
    if args.ckpt:
        from bevgs.data.samples import open_samples
        from bevgs.model import load_model

        loaded = load_model(args.ckpt, branch="geometry")
        model, samples = loaded.model.eval(), open_samples(args.root, loaded.config, args.split, "geometry")
    gx, gz = GEOMETRY_GRID.centres()
    errs, tilts = defaultdict(list), []
    sds, plane_errs, rolls, usable_errs, full_sds = [], [], [], [], []
    for i in range(0, len(records), args.every):
        rec, tp = records[i], planes[i]
        cal = ds.calibration(rec["time"])
        _, _, R_v2c, _ = ins_pose(rec, cal.R)
        base = CarPlane.from_calibration(cal.R, R_v2c, height).elevation_map()
        gt, mask = load_gt(ds.layout.gt_path(args.split, rec["time"]))
        v = valid_elevation_mask(gt, mask)
        turned = CarPlane.from_calibration(tp.mount(torch.as_tensor(cal.R)).numpy(), R_v2c, height).elevation_map()
        errs["car plane"].append(np.abs(base - gt)[v])
        errs["car plane, track tilt"].append(np.abs(turned - gt)[v])
        moved = turned + tp.offset_cm - gt
        errs["car plane, track offset and tilt"].append(np.abs(moved)[v])
        if tp.usable:
            a, across, along = error_plane(moved, v, gx, gz)
            sds.append(tp.sd_map(scale=1.0, roll=0.0)[v])
            plane_errs.append(a + along * gz[v])
            rolls.append(across)
            usable_errs.append(np.abs(moved)[v])
            full_sds.append(tp.sd_map()[v])
        errs["plane-fit oracle"].append(np.abs(relief(gt, v)[v]))
        if model is not None:
            s = samples[i]
            assert s["time"] == rec["time"]
            batch = {k: s[k][None] for k in ("image", "K", "R_vert2cam", "R_l2c")}
            with torch.no_grad():
                turned = tp.mount(batch["R_l2c"][0].double()).float()[None]
                for name, R, off in (("model", batch["R_l2c"], None), ("model, track tilt", turned, None),
                                     ("model, track offset and tilt", turned, torch.tensor([tp.offset_cm]))):
                    pred = model(batch["image"], batch["K"], batch["R_vert2cam"], R, prior_offset_cm=off)
                    errs[name].append(np.abs(pred["elevation"][0].numpy() - gt)[v])
        if tp.usable:
            tilts.append((tp.tilt_cm_per_m, gt_tilt(gt - base, v, gx, gz)))
    t = np.array(tilts)
    result = {"frames": len(errs["car plane"]), "with_track": len(t), "past_only": args.past,
              "corr": float(np.corrcoef(t[:, 0], t[:, 1])[0, 1]),
              "gain": float(t[:, 0] @ t[:, 1] / (t[:, 0] @ t[:, 0])),
              "aae_cm": {k: float(np.concatenate(e).mean()) for k, e in errs.items()}}
    sd, pe = np.concatenate(sds), np.concatenate(plane_errs)
    result["sd"] = {"rms_along_error_cm": float(np.sqrt(np.mean(pe ** 2))), "rms_sd_cm": float(np.sqrt(np.mean(sd ** 2))),
                    "scale": float(np.sqrt(np.mean(pe ** 2) / np.mean(sd ** 2))),
                    "roll_sd_cm_per_m": float(np.std(rolls)),
                    "rho_abs_error": spearman_rho(np.concatenate(full_sds), np.concatenate(usable_errs))}
    print(f"{result['frames']} frames scored, {result['with_track']} with another frame in reach; track tilt against the "
          f"GT's: corr {result['corr']:.3f}, gain {result['gain']:.3f}")
    for name, a in result["aae_cm"].items():
        print(f"  {name:>34}: AAE {a:.3f} cm")
    r = result["sd"]
    print(f"the fit's sd without the roll: rms {r['rms_sd_cm']:.3f} cm against the moved plane's error along the "
          f"path, rms {r['rms_along_error_cm']:.3f} cm (scale {r['scale']:.2f}); its slope across the road: sd "
          f"{r['roll_sd_cm_per_m']:.3f} cm/m; rho of sd_map against |error| {r['rho_abs_error']:.3f}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=1)
    record("track_plane", result)


if __name__ == "__main__":
    main()

"""Can lane markings show the body's pitch against the road? A measurement, not a feature.

Not a speed benchmark. Most of a geometry model's error on the ``rest`` pose data is each
frame's plane: the suspension pitches the body (and the camera) against the road by about
0.15 deg, which the INS records in the body's attitude although the road did not move
(``bench/geometry_floor.py``'s suspension floor). Straight lane markings show it: warped
to a bird's-eye view through the car plane, a road pitched by d (cm per m of distance)
against that plane scales each lane's lateral position x by 1 + d z / h, so the lanes'
slopes dx/dz grow linearly with x: slope_i = yaw + x_i d / h (h the camera height). Two or
more markings give d and its standard error.

For each frame of a split this script

1. warps the left image (grey) to a bird's-eye view through the car plane (1 cm across,
   3 cm along, x in [-2.5, 2.5] m, z in [2.2, 8.5] m);
2. finds bright stripes 10-20 cm wide in each 6 cm band along z (a box filter against
   its flanks) and their centres;
3. fits straight lines to them (RANSAC, then least squares with 3-sigma trimming), each
   at least 3 m long, with 20 points, a residual of at most 2 cm and 40 cm from the others;
4. regresses the lines' slopes on their positions (weighted by their standard errors):
   ``est`` = -h x the coefficient, in cm/m, and its standard error ``se``;
5. compares it with the GT's tilt against the car plane (``tilt_gt``: the z-coefficient of
   the least-squares plane of GT - car plane over the valid cells, cm/m).

A frame is ``gated`` when it has two lines or more, ``se`` < ``--max-se`` and |est| <
``--max-abs``. On the gated frames the script reports the correlation of est and tilt_gt
and the least-squares gain k of tilt_gt ~ k est (a calibration: fit it on training
frames). With ``--ckpt`` and ``--gain K`` it also evaluates the geometry model and gives
its AAE on the gated frames before and after adding K est z (cm, z in m) to its map.

    OMP_WAIT_POLICY=passive python bench/lane_pitch.py data/g_train --split train --every 8
    OMP_WAIT_POLICY=passive python bench/lane_pitch.py data/f_test --ckpt runs/geo_shape2 --gain -0.64
"""

from __future__ import annotations

import argparse
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import uniform_filter1d
from torch.utils.data import DataLoader, Subset

from bevgs.config import DataConfig
from bevgs.data.rsrd import RSRDDataset
from bevgs.data.samples import open_samples
from bevgs.eval.loop import evaluate
from bevgs.frames import GEOMETRY_GRID, REF_PLANE_Y
from bevgs.model.car_plane import car_plane_elevation, car_plane_normal
from bevgs.model.geometry import project_points
from bevgs.model.loading import load_model

#: The bird's-eye view (m): lateral and longitudinal sample positions.
BEV_X = np.arange(-2.5, 2.5, 0.01)
BEV_Z = np.arange(2.2, 8.5, 0.03)
#: Rows of the view averaged into one band, and the box filter (samples) of a stripe and its flanks.
BAND_ROWS, STRIPE, FLANK = 2, 11, 51
#: A line: RANSAC inlier distance (m), shortest span (m), fewest points, largest residual sd (m),
#: least distance from another line (m, at z = 5 m).
INLIER_M, MIN_SPAN_M, MIN_POINTS, MAX_SD_M, MIN_SEPARATION_M = 0.04, 3.0, 20, 0.02, 0.4
#: Where the lines' positions are read (m).
Z_REF = 5.0


@dataclass
class Line:
    a: float  # x at z = 0 (m)
    b: float  # dx/dz
    se_b: float  # standard error of b

    @property
    def x_ref(self) -> float:
        return self.a + Z_REF * self.b


def birds_eye_grey(sample: dict) -> np.ndarray:
    """[len(BEV_Z), len(BEV_X)] grey levels of the left image warped through the car plane;
    NaN where the view leaves the image."""
    n = car_plane_normal(sample["R_l2c"][None], sample["R_vert2cam"][None])[0]
    Z, X = torch.meshgrid(torch.as_tensor(BEV_Z, dtype=torch.float32), torch.as_tensor(BEV_X, dtype=torch.float32),
                          indexing="ij")
    Y = -(REF_PLANE_Y + n[0] * X + n[2] * Z) / n[1]
    uv, _ = project_points(torch.stack([X, Y, Z], -1).reshape(1, -1, 3), sample["K"][None], sample["R_vert2cam"][None])
    grey = sample["image"].mean(0, keepdim=True)[None]
    H, W = grey.shape[-2:]
    grid = torch.stack([(2 * uv[..., 0] + 1) / W - 1, (2 * uv[..., 1] + 1) / H - 1], -1)
    inside = (grid.abs() <= 1).all(-1)[0]
    out = F.grid_sample(grey, grid[:, None], align_corners=False)[0, 0, 0]
    out[~inside] = float("nan")
    return out.reshape(len(BEV_Z), len(BEV_X)).numpy()


def stripe_points(bev: np.ndarray) -> np.ndarray:
    """[P, 2] (z, x) centres of bright stripes, one per stripe and band of ``BAND_ROWS`` rows."""
    points, half = [], STRIPE // 2 + 1
    for i in range(0, len(BEV_Z) - BAND_ROWS + 1, BAND_ROWS):
        band = bev[i:i + BAND_ROWS]
        if np.isnan(band).mean() > 0.5:
            continue
        with warnings.catch_warnings():  # a column the view leaves in every row: NaN, filled below
            warnings.simplefilter("ignore", RuntimeWarning)
            profile = np.nanmean(band, 0)
        seen = ~np.isnan(profile)
        profile = np.where(seen, profile, np.nanmedian(profile))
        inner = uniform_filter1d(profile, STRIPE)
        flanks = (uniform_filter1d(profile, FLANK) * FLANK - inner * STRIPE) / (FLANK - STRIPE)
        r = np.where(seen, inner - flanks, 0.0)
        noise = 1.4826 * np.median(np.abs(r[seen] - np.median(r[seen])))
        threshold = max(0.06, 5 * noise)
        z = BEV_Z[i] + 0.5 * (BAND_ROWS - 1) * (BEV_Z[1] - BEV_Z[0])
        for j in range(FLANK // 2, len(r) - FLANK // 2):
            if r[j] > threshold and r[j] >= r[j - 2 * half:j + 2 * half + 1].max():
                w = np.clip(r[j - half:j + half + 1], 0, None)
                points.append((z, float((BEV_X[j - half:j + half + 1] * w).sum() / w.sum())))
    return np.array(points).reshape(-1, 2)


def _refit(q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(a, b, the points kept) of x = a + b z, twice trimmed at 3 robust sigmas."""
    for _ in range(2):
        A = np.stack([np.ones(len(q)), q[:, 0]], 1)
        (a, b), *_ = np.linalg.lstsq(A, q[:, 1], rcond=None)
        res = q[:, 1] - A @ (a, b)
        q = q[np.abs(res) < 3 * max(1.4826 * np.median(np.abs(res)), 0.003)]
    A = np.stack([np.ones(len(q)), q[:, 0]], 1)
    (a, b), *_ = np.linalg.lstsq(A, q[:, 1], rcond=None)
    return float(a), float(b), q


def fit_lines(points: np.ndarray, max_lines: int = 8, tries: int = 300) -> list[Line]:
    """Straight lines through ``points`` (see the module docstring), strongest first."""
    rng = np.random.default_rng(0)
    lines, rest = [], points
    for _ in range(max_lines):
        if len(rest) < 8:
            break
        best = None
        for _ in range(tries):
            i, j = rng.choice(len(rest), 2, replace=False)
            dz = rest[j, 0] - rest[i, 0]
            if abs(dz) < 1.0 or abs((rest[j, 1] - rest[i, 1]) / dz) > 0.15:
                continue
            b = (rest[j, 1] - rest[i, 1]) / dz
            inliers = np.abs(rest[:, 1] - (rest[i, 1] + b * (rest[:, 0] - rest[i, 0]))) < INLIER_M
            if best is None or inliers.sum() > best.sum():
                best = inliers
        if best is None or best.sum() < 8:
            break
        q, rest = rest[best], rest[~best]
        if np.ptp(q[:, 0]) < MIN_SPAN_M:
            continue
        a, b, q = _refit(q)
        sd = float(np.std(q[:, 1] - (a + b * q[:, 0])))
        if len(q) < MIN_POINTS or np.ptp(q[:, 0]) < MIN_SPAN_M or sd > MAX_SD_M:
            continue
        line = Line(a, b, max(sd, 0.003) / (np.sqrt(len(q)) * q[:, 0].std()))
        if all(abs(line.x_ref - other.x_ref) > MIN_SEPARATION_M for other in lines):
            lines.append(line)
    return lines


def pitch_from_lines(lines: list[Line], height: float = REF_PLANE_Y) -> tuple[float, float] | None:
    """(est, se) in cm/m from slope_i = yaw + x_i d / h, weighted least squares; None
    with fewer than two lines."""
    if len(lines) < 2:
        return None
    A = np.stack([np.ones(len(lines)), [ln.x_ref for ln in lines]], 1)
    w = np.array([1.0 / ln.se_b ** 2 for ln in lines])
    cov = np.linalg.inv(A.T @ (w[:, None] * A))
    coef = cov @ A.T @ (w * np.array([ln.b for ln in lines]))
    return float(-100 * height * coef[1]), float(100 * height * np.sqrt(cov[1, 1]))


def gt_tilt(sample: dict) -> float:
    """cm/m: the z-coefficient of the least-squares plane of GT - car plane over the valid cells."""
    car = car_plane_elevation(sample["R_l2c"][None], sample["R_vert2cam"][None])[0].numpy()
    v = sample["valid"].numpy().astype(bool)
    x, z = (np.asarray(c) for c in GEOMETRY_GRID.centres())
    A = np.stack([np.ones(v.sum()), x[v], z[v]], 1)
    coef, *_ = np.linalg.lstsq(A, (sample["ele_gt"].numpy() - car)[v], rcond=None)
    return float(coef[2])


def measure(dataset, indices) -> list[dict]:
    rows = []
    for i in indices:
        s = dataset[i]
        lines = fit_lines(stripe_points(birds_eye_grey(s)))
        est = pitch_from_lines(lines)
        rows.append({"index": i, "time": s["time"], "tilt_gt": gt_tilt(s), "n_lines": len(lines),
                     **({"est": est[0], "se": est[1]} if est else {})})
    return rows


def model_aae(ckpt: str, root: str, split: str, rows: list[dict], gain: float) -> dict:
    """AAE of the geometry model on the gated frames, as it is and with K est z added."""
    loaded = load_model(ckpt, device="cpu")
    data = open_samples(root, loaded.config, split, "geometry")
    subset = Subset(data, [r["index"] for r in rows])
    pred = evaluate(loaded.model, DataLoader(subset, batch_size=4), "cpu").elevation
    z = np.asarray(GEOMETRY_GRID.centres()[1])
    before, after = [], []
    for i, (p, r) in enumerate(zip(pred, rows)):
        s = subset[i]
        if s["time"] != r["time"]:
            raise RuntimeError(f"frame {i}: the model's split gives {s['time']}, the measurement {r['time']}")
        v, gt = s["valid"].numpy().astype(bool), s["ele_gt"].numpy()
        before.append(np.abs(p - gt)[v].mean())
        after.append(np.abs(p + gain * r["est"] * z - gt)[v].mean())
    return {"ckpt": loaded.path, "gain": gain, "aae_cm": float(np.mean(before)),
            "aae_corrected_cm": float(np.mean(after))}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--every", type=int, default=1, help="every Nth frame of the split")
    ap.add_argument("--image-scale", type=float, default=1.0, help="of the cropped image (1: 528x960)")
    ap.add_argument("--max-se", type=float, default=0.15, help="gate: largest standard error (cm/m)")
    ap.add_argument("--max-abs", type=float, default=1.2, help="gate: largest |est| (cm/m)")
    ap.add_argument("--ckpt", help="a geometry model to correct on the gated frames (needs --gain)")
    ap.add_argument("--gain", type=float, help="K of the correction K est z, fitted on training frames")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="write the per-frame rows and the summary as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    data = RSRDDataset(args.root, args.split, DataConfig(image_scale=args.image_scale))
    rows = measure(data, range(0, len(data), args.every))
    gated = [r for r in rows if "est" in r and r["se"] < args.max_se and abs(r["est"]) < args.max_abs]
    res = {"root": args.root, "split": args.split, "n_frames": len(rows),
           "with_two_lines": sum("est" in r for r in rows), "gated": len(gated)}
    if len(gated) >= 3:
        est, tilt = np.array([r["est"] for r in gated]), np.array([r["tilt_gt"] for r in gated])
        k = float(est @ tilt / (est @ est))
        res.update(corr=float(np.corrcoef(est, tilt)[0, 1]), gain=k, tilt_gt_sd=float(tilt.std()),
                   residual_sd=float(np.std(tilt - k * est)))
    if args.ckpt and gated:
        if args.gain is None:
            ap.error("--ckpt needs --gain (fit it on training frames)")
        res["model"] = model_aae(args.ckpt, args.root, args.split, gated, args.gain)
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({**res, "frames": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()

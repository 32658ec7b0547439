"""Figure: the deepest road feature of a split, as the GT, the shipped model and the stereo modes see it (docs/relief_stereo.png).

Of every frame of the split (default ``data/tx_test``), the GT less its own least-squares
plane over the valid cells (``bevgs.model.baselines.fit_planes``) is the road's relief;
the frame whose relief is deepest (largest |relief| of one valid cell) is drawn. The
search reads the GT files alone; the models then run on that one frame:

* the shipped model as ``bevgs eval --data ROOT`` runs it (its own input size), and
* the stereo mode, ``bevgs eval --data ROOT --sources right``: the same model's prediction
  on the road plane the sweep over the right image measures
  (``bevgs.model.sweep_plane.SweepPlaneGeometry``, default read-out ``direct``,
  full-resolution frame): the network's shape on the views' plane;
* the views' relief with no learning, ``bevgs eval --baseline sweep --sources right
  --sweep-readout relief`` (``bevgs.model.baselines.SweepRoad``, ``readout="relief"``): the
  plane and the shape about it (``bevgs.sweep.relief.align_relief``), both from the views;
* the mixed relief, ``SweepPlaneGeometry`` with ``readout="relief"`` and ``relief_head="none"``:
  on the views' plane, the mean of the network's relief and the views' (``MONO_RELIEF_WEIGHT``);
* the learned relief, the same with the shipped relief head (``bevgs.model.relief_head``), as
  ``bevgs eval --sources right --sweep-readout relief`` runs it;
* that fused with the drive's later frames' (up to 10 of its chunk, each read out the same way;
  ``bevgs.mapping.later``), as ``bevgs eval ... --later-frames 10`` scores it.

Top: the relief maps (each map less its own plane over the valid cells) of the GT, the
shipped model and the three stereo modes, the deepest cell marked; their titles give the
frame's AAE, plane-free AAE, relief gain (the least-squares slope of predicted on GT relief
over the cells with |GT relief| > 1 cm, ``bevgs.metrics.geometry.relief_regression``, as
``metrics.json``'s ``relief_gain`` pools it over a split) and relief correlation. Middle: the
elevations themselves (cm, planes kept: what the stereo modes change first is the plane)
along the grid row and the grid column through the deepest cell, with the car plane
(``bevgs.plane.car.car_plane_prior``) under them; beside them the numbers, printed as JSON too.

    OMP_NUM_THREADS=1 python studies/relief_figure.py [--data data/tx_test] [--split test]
        [--out docs/relief_stereo.png]

One thread, about a minute: the search reads GT files only, five models run on one frame and the
learned relief on its later frames.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from bevgs.data.manifest import nominal_camera_height
from bevgs.data.rsrd import RSRDDataset, load_gt
from bevgs.data.samples import GEOMETRY_KEYS, Samples
from bevgs.eval.geometry import sweep_samples
from bevgs.figures import elevation_extent
from bevgs.frames import GEOMETRY_GRID, valid_elevation_mask
from bevgs.mapping.later import PlacedFrame, fuse_later_frames
from bevgs.metrics.geometry import RELIEF_THRESHOLD_CM, relief_regression, relief_sums, sample_geometry_errors
from bevgs.model.baselines import SweepRoad, fit_planes
from bevgs.model.inputs import run_model
from bevgs.model.loading import load_model
from bevgs.model.sweep_plane import SweepPlaneGeometry
from bevgs.plane.car import car_plane_prior


def plane_relief(elevation: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[164, 64] ``elevation`` less its least-squares plane over ``valid`` (NaN outside it)."""
    e = torch.from_numpy(np.where(valid, elevation, 0.0).astype(np.float64))[None]
    plane = fit_planes(e, torch.from_numpy(valid)[None])[0].numpy()
    return np.where(valid, elevation - plane, np.nan)


def deepest_frame(ds: RSRDDataset) -> tuple[int, float, tuple[int, int]]:
    """(index, depth cm, (row, col)) of the frame whose GT relief has the largest |value| of a
    valid cell, from the GT files alone."""
    best = (-1, -1.0, (0, 0))
    for i, frame in enumerate(ds.frames):
        gt, mask = load_gt(ds.layout.gt_path(ds.split, frame.record["time"]))
        valid = valid_elevation_mask(gt, mask)
        if valid.sum() < 3:
            continue
        r = np.abs(plane_relief(gt.astype(np.float64), valid))
        cell = np.unravel_index(int(np.nanargmax(r)), r.shape)
        if r[cell] > best[1]:
            best = (i, float(r[cell]), (int(cell[0]), int(cell[1])))
    if best[0] < 0:
        raise SystemExit(f"{ds.layout.root}: no frame of split {ds.split!r} has 3 valid GT cells")
    return best


def scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict:
    """The frame's AAE, plane-free AAE, relief gain and correlation of ``pred``."""
    e = sample_geometry_errors(pred, gt, valid)
    gain, corr = relief_regression(relief_sums(pred, gt, valid))
    return {"aae_cm": e["aae_cm"], "plane_free_aae_cm": e["plane_free_aae_cm"], "bias_cm": e["bias_cm"],
            "relief_gain": gain, "relief_corr": corr}


def predict(model, sample: dict, out: dict | None = None) -> np.ndarray:
    """``model``'s elevation [164, 64] on one sample (its whole output into ``out`` where given)."""
    with torch.no_grad():
        o = run_model(model, default_collate([sample]))
    if out is not None:
        out.update(o)
    return o["elevation"][0].double().numpy()


def with_later_frames(ds: RSRDDataset, sweep_ds, index: int, model, elevation: np.ndarray,
                      uncertainty: np.ndarray, n: int = 10) -> tuple[np.ndarray, list]:
    """Frame ``index``'s ``elevation`` fused with up to ``n`` later frames of its chunk, each
    predicted by ``model`` on ``sweep_ds`` (``mapping.later``); and the later frames it took."""
    f0 = ds.frames[index]
    later = [j for j in range(index + 1, min(index + 1 + n, len(ds)))
             if (ds.frames[j].chunk, ds.frames[j].sequence) == (f0.chunk, f0.sequence)]

    def placed(j, e, u):
        cal = ds.calibration(ds.frames[j].record["time"])
        return PlacedFrame(e, u, ds.frames[j].record, cal.R, cal.T)

    frames = [placed(index, elevation, uncertainty)]
    for j in later:
        out: dict = {}
        e = predict(model, sweep_ds[j], out)
        frames.append(placed(j, e, out["uncertainty"][0].double().numpy()))
    fused = fuse_later_frames(frames, n, times=[ds.frames[j].record["time"] for j in [index, *later]])[0]
    return fused.elevation.astype(np.float64), fused.later


def _fmt(v, spec=".2f") -> str:
    return "n/a" if v is None else format(v + 0.0 if abs(v) >= 5e-3 else 0.0, spec)  # no "-0.00"


#: The figure's title of each model's map and line.
LABELS = {"mono": "mono (shipped model)", "stereo plane": "stereo, plane (direct)",
          "stereo views' relief": "stereo, views' relief (no learning)", "stereo mixed relief": "stereo, mixed relief",
          "stereo learned relief": "stereo, learned relief (head)",
          "stereo learned relief, later frames": "stereo, learned relief + later frames", "car plane": "car plane"}


def draw(path: Path, time: str, gt, valid, maps: dict, prior, cell, depth, numbers) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = GEOMETRY_GRID
    x, z = g.centres()
    row, col = cell
    n_maps = 1 + len(maps)
    fig = plt.figure(figsize=(4 * n_maps + 1, 13))
    outer = fig.add_gridspec(2, 1, height_ratios=[1.55, 1], hspace=0.3)
    top = outer[0].subgridspec(1, n_maps + 1, width_ratios=[1] * n_maps + [0.06], wspace=0.35)
    bottom = outer[1].subgridspec(1, 3, width_ratios=[1.35, 1, 1.05], wspace=0.25)
    reliefs = {"GT": plane_relief(gt, valid), **{k: plane_relief(v, valid) for k, v in maps.items()}}
    lim = float(np.ceil(np.nanmax(np.abs(reliefs["GT"]))))
    im = None
    for k, (name, r) in enumerate(reliefs.items()):
        ax = fig.add_subplot(top[0, k])
        im = ax.imshow(r, extent=elevation_extent(), origin="upper", cmap="RdBu_r", vmin=-lim, vmax=lim)
        ax.plot(x[row, col], z[row, col], "o", mfc="none", mec="k", ms=11, mew=1.5)
        ax.axhline(z[row, col], color="k", lw=0.6, ls=":")
        ax.axvline(x[row, col], color="k", lw=0.6, ls=":")
        ax.set_xlabel("x (m, right)")
        if k == 0:
            ax.set_ylabel("z (m, forward)")
            ax.set_title(f"GT relief\ndeepest {depth:.1f} cm\nat x {x[row, col]:+.2f} m, z {z[row, col]:.2f} m",
                         fontsize=10)
        else:
            n = numbers[name]
            ax.set_title(f"{LABELS[name]}\nAAE {n['aae_cm']:.2f} cm, plane-free {n['plane_free_aae_cm']:.2f} cm\n"
                         f"relief gain {_fmt(n['relief_gain'])} (r {_fmt(n['relief_corr'])})", fontsize=10)
    fig.colorbar(im, cax=fig.add_subplot(top[0, n_maps]), label="relief: elevation less its plane (cm)")
    lines = {"GT": ("k", "-", 2.2), "car plane": ("0.55", "--", 1.2)}
    colours = iter(["tab:blue", "tab:red", "tab:orange", "tab:green", "tab:purple", "tab:brown"])
    for name in maps:
        lines[name] = (next(colours), "-", 1.4)
    series = {"GT": np.where(valid, gt, np.nan), **maps, "car plane": prior}
    for k, (title, coord, values, label) in enumerate((
            (f"along the road: column {col} (x = {x[row, col]:+.2f} m)", z[:, col], lambda a: a[:, col],
             "z (m, forward)"),
            (f"across the road: row {row} (z = {z[row, col]:.2f} m)", x[row], lambda a: a[row], "x (m, right)"))):
        ax = fig.add_subplot(bottom[0, k])
        for name, a in series.items():
            c, ls, lw = lines[name]
            ax.plot(coord, values(a), color=c, ls=ls, lw=lw, label=LABELS.get(name, name))
        ax.axvline(z[row, col] if k == 0 else x[row, col], color="k", lw=0.6, ls=":")
        ax.set_xlabel(label)
        ax.set_ylabel("elevation (cm)")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    ax_text = fig.add_subplot(bottom[0, 2])
    ax_text.set_axis_off()
    width = max(len(n) for n in (*maps, "car plane"))
    rows = [f"frame {time}", f"deepest GT relief {depth:.2f} cm (row {row}, column {col})", "",
            f"{'':{width}} {'AAE':>5} {'bias':>6} {'plane-':>6} {'gain':>6} {'corr':>5}",
            f"{'':{width}} {'(cm)':>5} {'(cm)':>6} {'free':>6}", f"{'':{width}} {'':5} {'':6} {'(cm)':>6}"]
    for name in (*maps, "car plane"):
        n = numbers[name]
        rows.append(f"{name:{width}} {n['aae_cm']:5.2f} {n['bias_cm']:+6.2f} {n['plane_free_aae_cm']:6.2f} "
                    f"{_fmt(n['relief_gain']):>6} {_fmt(n['relief_corr']):>5}")
    rows += ["", f"gain, corr: over the {numbers['relief_cells']} cells with |GT relief| > "
                 f"{RELIEF_THRESHOLD_CM:g} cm",
             "relief: a map less its own plane (least squares, valid cells)",
             "profiles: elevations, planes kept",
             "stereo: the sweep over the right image; plane: the",
             "  network's shape on the views' plane; views' relief:",
             "  plane and shape from the views; mixed: the mean of",
             "  the network's relief and the views' on that plane;",
             "  learned: the two read by the relief head; later",
             "  frames: that fused with the next frames' shapes"]
    ax_text.text(0.0, 1.0, "\n".join(rows), va="top", family="monospace", fontsize=9, transform=ax_text.transAxes)
    fig.suptitle(f"The deepest road feature of the split (frame {time}): GT, the shipped model alone, and the stereo "
                 "sweep's plane, its relief, the two mixed and learned, and fused with the later frames", fontsize=13, y=0.96)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        fig.savefig(tmp, dpi=90, bbox_inches="tight")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="data/tx_test", help="dataset root in the RSRD layout (default data/tx_test)")
    ap.add_argument("--split", default="test", help="split to search (default test)")
    ap.add_argument("--out", default="docs/relief_stereo.png", help="figure (default docs/relief_stereo.png)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    loaded = load_model(None)
    cfg = loaded.config
    mono = (loaded.model.geometry if loaded.branch == "texture" else loaded.model).eval()
    ds = RSRDDataset(args.data, split=args.split, config=cfg.data)
    index, depth, cell = deepest_frame(ds)
    time = ds.frames[index].record["time"]
    print(f"deepest GT relief: frame {index} ({time}, {ds.frames[index].sequence}), {depth:.2f} cm at "
          f"row {cell[0]}, column {cell[1]}", flush=True)

    sample = Samples(ds, GEOMETRY_KEYS)[index]  # as 'bevgs eval' gives the shipped model its frames
    gt, valid = sample["ele_gt"].double().numpy(), sample["valid"].numpy()
    maps = {"mono": predict(mono, sample)}

    height = nominal_camera_height(args.data)
    input_size = tuple(cfg.data.input_size)  # the mono net's, before the scale below changes it
    stereo = SweepPlaneGeometry(mono, input_size, ("right",), height).eval()
    cfg.data.image_scale = 1.0  # the sweep matches the full-resolution frame; the mono net gets it resized
    ssample = sweep_samples(args.data, cfg, args.split, stereo.sweep)[index]
    if ssample["time"] != time:
        raise SystemExit(f"the sweep's frame {index} is {ssample['time']}, not {time}")
    maps["stereo plane"] = predict(stereo, ssample)
    log = stereo.log[-1] if stereo.log else {}
    views = SweepRoad(sources=("right",), readout="relief", height=height).eval()  # plane + the views' relief
    vout: dict = {}
    maps["stereo views' relief"] = predict(views, ssample, vout)
    relief_found = bool(vout["relief_found"][0])  # else both relief read-outs are the plane's
    mixed = SweepPlaneGeometry(mono, input_size, ("right",), height, readout="relief", relief_head="none").eval()
    maps["stereo mixed relief"] = predict(mixed, ssample)
    learned = SweepPlaneGeometry(mono, input_size, ("right",), height, readout="relief").eval()
    lout: dict = {}
    maps["stereo learned relief"] = predict(learned, ssample, lout)
    maps["stereo learned relief, later frames"], taken = with_later_frames(
        ds, sweep_samples(args.data, cfg, args.split, learned.sweep), index, learned,
        maps["stereo learned relief"], lout["uncertainty"][0].double().numpy())

    prior = car_plane_prior(sample["R_l2c"][None], sample["R_vert2cam"][None], height)[0].numpy()
    numbers = {name: scores(m, gt, valid) for name, m in maps.items()}
    numbers["car plane"] = scores(prior, gt, valid)
    numbers["relief_cells"] = int(relief_sums(gt, gt, valid)[0])
    draw(Path(args.out), time, gt, valid, maps, prior, cell, depth, numbers)
    report = {"data": args.data, "split": args.split, "frame": index, "time": time,
              "sequence": ds.frames[index].sequence, "deepest_cell": list(cell), "deepest_relief_cm": depth,
              "camera_height_m": height, "sweep_fallback": log.get("fallback"),
              "views_relief_found": relief_found, "later_frames_taken": taken, "scores": numbers}
    print(json.dumps(report, indent=2))
    print(f"figure: {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

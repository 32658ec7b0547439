"""Speed of the plane sweep: its fast and plain paths side by side, and what the multi-view
mode adds to a frame.

    python bench/sweep.py                         # 2 threads, RSRD's camera, random images
    python bench/sweep.py --threads 1 --repeats 5

Three timings, each the median of ``--repeats`` runs after one warm-up, in one process:

* ``cost_volume`` (the fast path) against ``sweep._reference.cost_volume_reference`` (the plain
  loop by cell) on the same crop of the grid (``--crop`` cells a side), the same hypotheses and
  images, and their ratio; the two are held together in values by tests/test_sweep.py;
* a whole frame of the no-learning sweep (``SweepRoad``, plane read-out, ``right``) at full
  resolution (528 x 960), and the shipped model's mono prediction at its input size;
* the shipped model on the sweep's plane (``SweepPlaneGeometry``), whose frame time against the
  mono prediction's is the multi-view mode's cost.

The images are random (the timings do not depend on the picture). Printed, and written to
``results/sweep.json`` (``_record``).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from _record import record, this_command
from bevgs import sweep as SW
from bevgs.frames import CELL, GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, Grid, vert2cam
from bevgs.model.baselines import SweepRoad
from bevgs.model.geometry import bin_centres
from bevgs.model.inputs import resized_prediction, run_model
from bevgs.model.loading import load_model
from bevgs.model.sweep_plane import SweepPlaneGeometry
from bevgs.rig import RSRD_RIG
from bevgs.sweep._reference import cost_volume_reference


def median_seconds(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def frame_batch(seed: int = 0) -> dict:
    """One full-resolution frame with a right image, RSRD's camera and a typical mount."""
    g = torch.Generator().manual_seed(seed)
    H, W = RSRD_RIG.crop_rows, RSRD_RIG.width
    Rv = torch.tensor(vert2cam(np.deg2rad(18.0), 0.0), dtype=torch.float32)[None]
    return {"image": torch.rand(1, 3, H, W, generator=g), "right_image": torch.rand(1, 3, H, W, generator=g),
            "K": torch.tensor(RSRD_RIG.K, dtype=torch.float32)[None], "R_vert2cam": Rv,
            "R_l2c": Rv @ torch.tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32),
            "baseline": torch.tensor([RSRD_RIG.baseline]), "time": ["0"]}


def bench_paths(batch: dict, crop: int, repeats: int) -> dict:
    """The fast and the plain cost volume on a ``crop`` x ``crop`` cell patch at 3.5 m."""
    grid = Grid(-crop * CELL / 2, 3.5, CELL, crop, crop)
    offsets = bin_centres(8, -2.0, 2.0)
    R, T = SW.stereo_pose(batch["baseline"])
    args = (batch["image"], [batch["right_image"]], batch["K"], batch["R_vert2cam"], batch["K"][:, None],
            R[:, None], T[:, None], torch.zeros(1, crop, crop), offsets, grid)
    with torch.no_grad():
        fast = median_seconds(lambda: SW.cost_volume(*args), repeats)
        plain = median_seconds(lambda: cost_volume_reference(*args), repeats)
    return {"crop_cells": crop, "hypotheses": int(offsets.numel()), "fast_s": fast, "reference_s": plain,
            "reference_over_fast": plain / fast}


def bench_frame(batch: dict, repeats: int) -> dict:
    """A whole frame: the sweep alone, the mono model, and the mono model on the sweep's plane."""
    loaded = load_model(None)
    mono = loaded.model.geometry if loaded.branch == "texture" else loaded.model
    size = tuple(loaded.config.data.input_size)
    sweep = SweepRoad(sources=("right",)).eval()
    both = SweepPlaneGeometry(mono, size, ("right",)).eval()
    with torch.no_grad():
        t_sweep = median_seconds(lambda: run_model(sweep, batch), repeats)
        t_mono = median_seconds(lambda: resized_prediction(mono, size, batch["image"], batch["K"],
                                                           batch["R_vert2cam"], batch["R_l2c"]), repeats)
        t_both = median_seconds(lambda: run_model(both, batch), repeats)
    return {"grid": list(GEOMETRY_GRID.shape), "hypotheses": int(sweep.offsets.numel()), "sweep_s": t_sweep,
            "mono_s": t_mono, "mono_input": list(size), "mono_on_sweep_plane_s": t_both,
            "multiview_over_mono": t_both / t_mono}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--crop", type=int, default=6, help="cells a side of the patch the two paths are timed on")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    batch = frame_batch()
    paths = bench_paths(batch, args.crop, args.repeats)
    print(f"cost volume on {args.crop}x{args.crop} cells, {paths['hypotheses']} hypotheses: fast "
          f"{1000 * paths['fast_s']:.1f} ms, reference {1000 * paths['reference_s']:.0f} ms "
          f"({paths['reference_over_fast']:.0f}x)")
    frame = bench_frame(batch, args.repeats)
    print(f"one frame ({args.threads} threads): sweep over right {frame['sweep_s']:.2f} s, mono model "
          f"{frame['mono_s']:.3f} s, mono on the sweep's plane {frame['mono_on_sweep_plane_s']:.2f} s "
          f"({frame['multiview_over_mono']:.1f}x the mono model)")
    record("sweep", {"threads": args.threads, "repeats": args.repeats, "paths": paths, "frame": frame},
           this_command())


if __name__ == "__main__":
    main()

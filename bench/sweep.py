"""Speed of the plane sweep: its fast and plain paths side by side, and what the multi-view
mode adds to a frame.

    python bench/sweep.py                         # 2 threads, RSRD's camera, random images
    python bench/sweep.py --threads 1 --repeats 5

Four timings, each the median of ``--repeats`` runs after one warm-up, in one process:

* ``cost_volume`` (the fast path) against ``sweep._reference.cost_volume_reference`` (the plain
  loop by cell) on the same crop of the grid (``--crop`` cells a side), the same hypotheses and
  images, and their ratio; the two are held together in values by tests/test_sweep.py;
* a whole frame of the no-learning sweep (``SweepRoad``, ``right``) at full resolution
  (528 x 960), with the score volume's plane and with the plane aligned directly
  (``sweep.direct``), and the shipped model's mono prediction at its input size;
* the shipped model on the views' plane (``SweepPlaneGeometry``, the direct plane by default,
  the score volume's, and the direct plane with the views' relief), whose frame time against
  the mono prediction's is the multi-view mode's cost;
* the direct plane over the previous frame (its pose aligned with it), on the road around the
  grid that a temporal view is aligned on (``sweep.free_pose.pose_roi``) and on the grid alone.

The cost volume's timings do not depend on the picture: its images are random. The direct
alignment's iterations do, so the frame is a textured plane seen by RSRD's rig (``plane_pair``,
a sum of sinusoids on the road, the right view 1 cm lower than the car plane says). Printed,
and written to ``results/sweep.json`` (``_record``).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from _record import median_seconds, record, this_command
from bevgs import sweep as SW
from bevgs.frames import CELL, GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, Grid, vert2cam
from bevgs.model.baselines import SweepRoad
from bevgs.model.geometry import bin_centres
from bevgs.model.inputs import resized_prediction, run_model
from bevgs.model.loading import load_model
from bevgs.model.sweep_plane import SweepPlaneGeometry
from bevgs.rig import RSRD_RIG
from bevgs.sweep._reference import cost_volume_reference


def frame_batch(seed: int = 0) -> dict:
    """One full-resolution frame with a right image, RSRD's camera and a typical mount."""
    g = torch.Generator().manual_seed(seed)
    H, W = RSRD_RIG.crop_rows, RSRD_RIG.width
    Rv = torch.tensor(vert2cam(np.deg2rad(18.0), 0.0), dtype=torch.float32)[None]
    return {"image": torch.rand(1, 3, H, W, generator=g), "right_image": torch.rand(1, 3, H, W, generator=g),
            "K": torch.tensor(RSRD_RIG.K, dtype=torch.float32)[None], "R_vert2cam": Rv,
            "R_l2c": Rv @ torch.tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32),
            "baseline": torch.tensor([RSRD_RIG.baseline]), "time": ["0"]}


#: How far behind the reference the previous frame's camera is (m): 8.5 m/s at 5 Hz.
PREV_BEHIND_M = 1.7


def plane_pair(batch: dict, seed: int = 0, lower_cm: float = 1.0) -> dict:
    """``batch`` with its images replaced by a textured road plane lower_cm below the camera's
    nominal height, seen by the left and right cameras and by the left camera of the previous
    frame, ``PREV_BEHIND_M`` behind (``prev_image``, its exact pose; each pixel's ray cut with
    the plane)."""
    rng = np.random.default_rng(seed)
    H, W = batch["image"].shape[-2:]
    K = batch["K"][0].double()
    Rv = batch["R_vert2cam"][0].double()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    waves = [(2 * np.pi / rng.uniform(0.01, 0.2), rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)) for _ in range(32)]
    out = dict(batch)
    behind = torch.tensor([0.0, 0.0, -PREV_BEHIND_M], dtype=torch.float64)  # the previous camera, vertical frame
    centres = (("image", torch.zeros(3, dtype=torch.float64)),
               ("right_image", Rv.T @ torch.tensor([float(batch["baseline"][0]), 0.0, 0.0], dtype=torch.float64)),
               ("prev_image", behind))
    for key, centre in centres:  # each camera's centre in the reference's vertical frame
        pix = torch.stack([u, v, torch.ones_like(u)], -1).reshape(-1, 3)
        rays = pix @ torch.linalg.inv(K).T @ Rv  # vertical frame, from the camera
        t = (1.1 + lower_cm / 100 - centre[1]) / rays[:, 1]
        x, z = centre[0] + t * rays[:, 0], centre[2] + t * rays[:, 2]
        acc = sum(np.sin(k * (np.cos(th) * x.numpy() + np.sin(th) * z.numpy()) + ph) for k, th, ph in waves)
        grey = np.where(t.numpy() > 0, 0.5 + 0.1 * acc / 4, 0.5).reshape(H, W)
        out[key] = torch.tensor(np.clip(grey, 0, 1), dtype=torch.float32)[None, None].expand(1, 3, H, W).contiguous()
    out.update(has_prev=torch.tensor([True]), prev_R=torch.eye(3)[None],  # p_prev = p - the prev centre (camera)
               prev_T=(-(Rv @ behind)).float()[None])
    return out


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
    direct = SweepRoad(sources=("right",), readout="direct").eval()
    both = SweepPlaneGeometry(mono, size, ("right",)).eval()
    both_volume = SweepPlaneGeometry(mono, size, ("right",), readout="plane").eval()
    both_relief = SweepPlaneGeometry(mono, size, ("right",), readout="relief").eval()
    road = plane_pair(batch)
    with torch.no_grad():
        t_sweep = median_seconds(lambda: run_model(sweep, batch), repeats)
        t_direct = median_seconds(lambda: run_model(direct, road), repeats)
        t_mono = median_seconds(lambda: resized_prediction(mono, size, batch["image"], batch["K"],
                                                           batch["R_vert2cam"], batch["R_l2c"]), repeats)
        t_both = median_seconds(lambda: run_model(both, road), repeats)
        t_both_volume = median_seconds(lambda: run_model(both_volume, batch), repeats)
        t_both_relief = median_seconds(lambda: run_model(both_relief, road), repeats)
        found = bool(run_model(direct, road)["visible"].any())
    return {"grid": list(GEOMETRY_GRID.shape), "hypotheses": int(sweep.offsets.numel()), "sweep_s": t_sweep,
            "direct_plane_s": t_direct, "direct_plane_found": found, "mono_s": t_mono, "mono_input": list(size),
            "mono_on_direct_plane_s": t_both, "multiview_over_mono": t_both / t_mono,
            "mono_on_volume_plane_s": t_both_volume, "volume_plane_over_mono": t_both_volume / t_mono,
            "mono_with_views_relief_s": t_both_relief, "relief_over_mono": t_both_relief / t_mono}


def bench_temporal(batch: dict, repeats: int) -> dict:
    """The direct plane over ``prev`` (its pose aligned too), on the road around the grid
    (``sweep.free_pose.pose_roi``) and on the grid alone, side by side."""
    from bevgs.sweep import free_pose

    road = plane_pair(batch)
    sweep = SweepRoad(sources=("prev",), readout="direct").eval()
    wide = (free_pose.POSE_ROI_HALF_WIDTH_M, free_pose.POSE_ROI_Z_MAX_M)
    times = {}
    with torch.no_grad():
        for name, roi in (("pose_roi", wide), ("grid_alone", (0.0, 0.0))):
            free_pose.POSE_ROI_HALF_WIDTH_M, free_pose.POSE_ROI_Z_MAX_M = roi
            try:
                times[name] = median_seconds(lambda: run_model(sweep, road), repeats)
            finally:
                free_pose.POSE_ROI_HALF_WIDTH_M, free_pose.POSE_ROI_Z_MAX_M = wide
        found = bool(run_model(sweep, road)["visible"].any())
    return {"prev_behind_m": PREV_BEHIND_M, "pose_roi_m": list(wide), "direct_plane_pose_roi_s": times["pose_roi"],
            "direct_plane_grid_alone_s": times["grid_alone"], "found": found,
            "pose_roi_over_grid_alone": times["pose_roi"] / times["grid_alone"]}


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
    print(f"one frame ({args.threads} threads): mono model {frame['mono_s']:.3f} s; the plane over right: "
          f"score volume {frame['sweep_s']:.2f} s, direct {frame['direct_plane_s']:.3f} s "
          f"(found: {frame['direct_plane_found']}); the mono model on the direct plane "
          f"{frame['mono_on_direct_plane_s']:.3f} s ({frame['multiview_over_mono']:.2f}x the mono model), on the "
          f"score volume's {frame['mono_on_volume_plane_s']:.2f} s ({frame['volume_plane_over_mono']:.1f}x); with the "
          f"views' relief {frame['mono_with_views_relief_s']:.2f} s ({frame['relief_over_mono']:.1f}x)")
    temporal = bench_temporal(batch, args.repeats)
    print(f"the plane over prev (its pose aligned too): {temporal['direct_plane_pose_roi_s']:.3f} s on the road "
          f"around the grid, {temporal['direct_plane_grid_alone_s']:.3f} s on the grid alone "
          f"({temporal['pose_roi_over_grid_alone']:.2f}x; found: {temporal['found']})")
    record("sweep", {"threads": args.threads, "repeats": args.repeats, "paths": paths, "frame": frame,
                     "temporal": temporal}, this_command())


if __name__ == "__main__":
    main()

"""Frame time of the stereo mode against the single image, as ``bevgs reconstruct`` runs them.

    python bench/stereo.py                      # 2 threads, 9 rounds
    python bench/stereo.py --threads 1 --repeats 15

Two runs side by side (``bench/model.py``'s ``side_by_side``), one of each per round, after one
warm-up round; times are the medians of the wall time and of the process's CPU time (all threads):

* ``mono``: ``infer.reconstruct.predict`` with the shipped full model (its inference copy:
  geometry, texture and Gaussians) on the frame at the model's input size;
* ``stereo``: the same, then the views' plane measured on the full-resolution pair
  (``infer.stereo.measure_stereo_plane``: the direct plane, ``--sources right``) and the
  reconstruction put on it (``apply_stereo_plane``: the weighed plane, the elevation, its sd
  and the Gaussians moved along their rays).

Their ratio is the multi-view mode's cost on a whole frame (the target: at most 1.5x). The
frame is ``bench/sweep.py``'s textured plane seen by RSRD's rig, so that the alignment
iterates as on a road; the geometry alone against its plane is ``bench/sweep.py``'s
``multiview_over_mono``. Printed, and written to ``results/stereo.json`` (``_record``).
"""

from __future__ import annotations

import argparse
import os

import torch
import torch.nn.functional as F

from _record import record, this_command
from bevgs.frames import StereoCamera, scale_intrinsics
from bevgs.infer.reconstruct import predict
from bevgs.infer.stereo import apply_stereo_plane, measure_stereo_plane
from bevgs.model.loading import load_model
from bevgs.rig import RSRD_RIG
from model import side_by_side
from sweep import frame_batch, plane_pair


def frame(config) -> dict:
    """The textured stereo pair at full resolution and the left image at the model's input size."""
    road = plane_pair(frame_batch())
    h, w = config.data.input_size
    full = road["image"]
    s = w / full.shape[-1]
    small = F.interpolate(full, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    K_full = road["K"][0].double().numpy()
    Rv = road["R_vert2cam"][0].double().numpy()
    return {"full": full, "right": road["right_image"], "small": small, "K_full": K_full, "R_vert2cam": Rv,
            "R_l2c": road["R_l2c"][0].double().numpy(),
            "camera": StereoCamera(scale_intrinsics(K_full, s), Rv, RSRD_RIG.baseline, w, h)}


def runs(model, f: dict):
    """(mono, stereo) callables of one frame; each returns its reconstruction."""
    def mono():
        return predict(model, f["small"], f["camera"], R_l2c=f["R_l2c"])

    def stereo():
        rec = mono()
        plane = measure_stereo_plane(f["full"], f["K_full"], f["R_vert2cam"], f["R_l2c"], right=f["right"],
                                     baseline_m=RSRD_RIG.baseline)
        rec.stereo = apply_stereo_plane(rec, plane)
        return rec
    return mono, stereo


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_model(None)
    f = frame(loaded.config)
    mono, stereo = runs(loaded.model, f)
    measured = stereo().stereo
    if not measured["measured"]:
        raise SystemExit(f"the bench frame's plane was not measured: {measured['frame']}")
    with torch.no_grad():
        t = side_by_side({"mono": mono, "stereo": stereo}, args.repeats, warmup=1)
    figures = {"threads": args.threads, "input": list(loaded.config.data.input_size),
               "full_resolution": list(f["full"].shape[-2:]), **t,
               "stereo_over_mono": t["stereo"]["median_s"] / t["mono"]["median_s"],
               "stereo_over_mono_cpu": t["stereo"]["cpu_median_s"] / t["mono"]["cpu_median_s"],
               "plane_shift_cm": measured["plane_shift_cm"]["mean"], "load_average": list(os.getloadavg())}
    print(f"one frame ({args.threads} threads, {args.repeats} rounds): mono {t['mono']['median_s']:.3f} s, "
          f"stereo {t['stereo']['median_s']:.3f} s: {figures['stereo_over_mono']:.2f}x "
          f"(CPU time {figures['stereo_over_mono_cpu']:.2f}x); the plane moved {figures['plane_shift_cm']:+.2f} cm")
    record('stereo', figures, this_command())


if __name__ == "__main__":
    main()

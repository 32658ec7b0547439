"""Speed of fusing each frame with its drive's later frames (``bevgs eval --later-frames``).

    python bench/later.py                 # a 10-frame straight drive, frames 0.7 m apart
    python bench/later.py --spacing 1.7 --repeats 5

Times ``mapping.later.fuse_later_frames`` over a drive of ``--frames`` frames driving north
at ``--spacing`` m a frame, each with every later frame it shares cells with, and one
``carry`` (one later frame read on a frame's grid) alone; medians of ``--repeats`` runs after
one warm-up. The work does not depend on the heights (random here), only on how many later
frames overlap, which is printed. Written to ``results/later.json`` (``_record``).
"""

from __future__ import annotations

import argparse

import numpy as np

from _record import median_seconds, record, this_command
from bevgs.frames import GEOMETRY_GRID, enu_to_lla
from bevgs.infer.camera_file import camera_mount
from bevgs.mapping.later import PlacedFrame, carry, fuse_later_frames

#: The mount's pitch (deg down) on an INS frame x right, y forward, z up (``camera_mount``).
PITCH_DEG = 18.0
#: Where the bench's drive starts (lon, lat deg, alt m).
ORIGIN = (121.0, 31.0, 10.0)


def straight_drive(n: int, spacing_m: float, seed: int = 0) -> list[PlacedFrame]:
    """``n`` frames driving north, ``spacing_m`` apart, with random heights and uncertainties."""
    R_l2c = camera_mount(np.deg2rad(PITCH_DEG), 0.0)
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(n):
        lon, lat, alt = enu_to_lla(np.array([0.0, k * spacing_m, 0.0]), *ORIGIN)
        record = {"time": f"20230101000000.{k:03d}", "lon": float(lon), "lat": float(lat), "alt": 1000.0 * float(alt),
                  "yaw": 0.0, "pitch": 0.0, "roll": 0.0, "path": "dense/2023-01-01-seq0000"}
        elevation = rng.normal(0.0, 1.0, GEOMETRY_GRID.shape).astype(np.float32)
        uncertainty = rng.uniform(0.2, 2.0, GEOMETRY_GRID.shape).astype(np.float32)
        frames.append(PlacedFrame(elevation, uncertainty, record, R_l2c, np.zeros(3)))
    return frames


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--spacing", type=float, default=0.7, help="m between frames (the test split's: 0.4-2.1)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    drive = straight_drive(args.frames, args.spacing)
    fused = fuse_later_frames(drive, args.frames)
    taken = [len(f.later) for f in fused]
    t_drive = median_seconds(lambda: fuse_later_frames(drive, args.frames), args.repeats)
    shape = drive[1].elevation
    t_carry = median_seconds(lambda: carry(drive[0], drive[1], shape), args.repeats)
    out = {"frames": args.frames, "spacing_m": args.spacing, "repeats": args.repeats,
           "later_frames_taken_per_frame": taken, "mean_taken": float(np.mean(taken)),
           "seconds_per_frame": t_drive / args.frames, "carry_s": t_carry}
    print(f"{args.frames} frames {args.spacing} m apart, {out['mean_taken']:.1f} later frames taken per frame: "
          f"{1000 * out['seconds_per_frame']:.1f} ms a frame; one carry {1000 * t_carry:.2f} ms")
    record("later", out, this_command())


if __name__ == "__main__":
    main()

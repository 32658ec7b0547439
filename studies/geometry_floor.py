"""Study: produced the camera-height floor (0.242 cm) and the suspension floor (0.919 cm) of docs/results.md.

What one image cannot tell: the camera-height floor of a synthetic dataset.

Not a speed benchmark but an accuracy bound. The GT elevation is relative to the
plane the nominal camera height below the camera, and no single image shows how
far the camera really is above the road (the road's texture scale is random), so
each frame's GT carries minus that offset in every cell:

* ``--pose rest`` (the default of ``bevgs synth``): the car rests on the road and
  the mount fixes the height, so the offset is the suspension bounce (plus the
  rig spread ``height_jitter``, 0 by default);
* ``--pose free``: the camera is 1.1 m +- ``height_jitter`` above the road per
  sequence, independently of the road.

A predictor that got every cell right except that offset would still have
AAE = mean |offset|. This script reports that floor next to the flat road's AAE
on the same split, and the ratio the two give.

For ``rest`` it also reports the suspension floor. The suspension pitches and rolls
the body about its rest on the road (``SUSPENSION_SIGMAS``): the INS sees that in the
body's attitude, but not that the road did not move with it, so the car plane is
tilted by those angles about the ground point under the camera. Unless the image
shows the camera's pitch against the road to a tenth of a degree, a predictor built
on the car plane keeps, in each cell (x right, z ahead, m),

    bounce + 100 (pitch z - roll x)   cm,

to first order in the angles; ``suspension_floor_aae_cm`` is its AAE over the
valid cells.

    python studies/geometry_floor.py ROOT [--split test]   # ROOT/synth.json gives the settings
    python studies/geometry_floor.py ROOT --seed 1 --frames 10   # datasets written before synth.json (free)
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bevgs.data import RSRDDataset
from bevgs.data.manifest import MANIFEST
from bevgs.data.synth import SynthConfig, config_from_manifest, suspension_motion
from bevgs.frames import GEOMETRY_GRID

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)


def synth_config(root: Path, args) -> SynthConfig:
    path = root / MANIFEST
    if path.is_file():
        return config_from_manifest(json.loads(path.read_text()), _count_sequences(root))
    if args.seed is None:
        raise SystemExit(f"{path} is missing: give --seed and --frames (and the other synth settings used)")
    return SynthConfig(sequences=_count_sequences(root), frames=args.frames, chunk=args.chunk, seed=args.seed,
                       height_jitter=args.height_jitter, pitch_range=tuple(args.pitch_range), pose="free")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--seed", type=int)
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--chunk", type=int, default=5)
    ap.add_argument("--height-jitter", type=float, default=0.02)
    ap.add_argument("--pitch-range", type=float, nargs=2, default=(16.0, 22.0))
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args()
    root = Path(args.root)
    ds = RSRDDataset(root, split=args.split)
    cfg = synth_config(root, args)
    motion = suspension_motion(cfg)
    x, z = GEOMETRY_GRID.centres()
    floor, flat, suspension = [], [], []
    for i in range(len(ds)):
        s = ds[i]
        valid = s["valid"].numpy().astype(bool)
        if not valid.any():
            continue
        bounce, pitch, roll = motion[str(s["time"])]
        floor.append(abs(bounce))
        flat.append(float(np.abs(s["ele_gt"].numpy()[valid]).mean()))
        suspension.append(float(np.abs(bounce + 100.0 * (pitch * z - roll * x))[valid].mean()))
    res = {"root": str(root), "split": args.split, "n_samples": len(floor),
           "pose": cfg.pose, "height_jitter_m": cfg.height_jitter, "floor_aae_cm": float(np.mean(floor)),
           "flat_aae_cm": float(np.mean(flat)), "floor_over_flat": float(np.mean(floor) / np.mean(flat))}
    if cfg.pose == "rest":
        res["suspension_floor_aae_cm"] = float(np.mean(suspension))
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    record("geometry_floor", res)


def _count_sequences(root: Path) -> int:
    """Sequences of the dataset (their content depends only on seed and index)."""
    names = {p.name for split in ("train", "test") if (root / split).is_dir()
             for p in (root / split).iterdir() if p.is_dir()}
    return len(names)


if __name__ == "__main__":
    main()

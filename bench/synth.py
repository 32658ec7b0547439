"""Speed of the synthetic generator: stereo frames per second at 960x540.

Times the whole per-frame work of ``bevgs synth`` (left + right ray casting, GT,
point cloud, JPEG/pickle/PCD writing) after one warm-up sequence, and writes JSON.
Several ``--appearance`` looks are timed side by side in one run, interleaved
over ``--repeats`` rounds (the machine's load then affects them alike), and their
speed ratios to the first look are reported. A look may name its pose model too,
``POSE/LOOK`` (default pose: ``rest``), e.g. the earlier default ``free/rsrd`` beside
the present ``rest/broad``.

    python bench/synth.py [--frames 10] [--sequences 1] [--appearance free/rsrd rest/broad] [--repeats 1]
                          [--threads 2] [--out bench/results/synth.json]
"""

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from _record import record
from bevgs.data.synth import SynthConfig, write_dataset


def _variant(name: str) -> dict:
    """SynthConfig settings of a ``LOOK`` or ``POSE/LOOK`` name."""
    pose, _, look = name.rpartition("/")
    return {"appearance": look, "pose": pose or "rest"}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10, help="frames per sequence")
    ap.add_argument("--sequences", type=int, default=1, help="sequences (each draws its own look)")
    ap.add_argument("--appearance", nargs="+", default=["rest/broad"],
                    help="looks to time (side by side), each LOOK or POSE/LOOK")
    ap.add_argument("--repeats", type=int, default=1, help="interleaved rounds over the looks")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--out", default="bench/results/synth.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    seconds = {look: 0.0 for look in args.appearance}
    with tempfile.TemporaryDirectory() as tmp:
        for look in args.appearance:
            write_dataset(Path(tmp) / f"warm_{look.replace('/', '_')}",
                          SynthConfig(sequences=1, frames=2, chunk=2, seed=99, **_variant(look)))
        for r in range(args.repeats):
            order = args.appearance if r % 2 == 0 else args.appearance[::-1]
            for look in order:
                cfg = SynthConfig(sequences=args.sequences, frames=args.frames, chunk=args.frames, seed=1,
                                  supersample=args.supersample, **_variant(look))
                t = time.perf_counter()
                write_dataset(Path(tmp) / f"run_{look.replace('/', '_')}_{r}", cfg)
                seconds[look] += time.perf_counter() - t
    frames = args.sequences * args.frames * args.repeats
    looks = {look: {"stereo_frames_per_second": frames / s, "seconds_per_frame": s / frames}
             for look, s in seconds.items()}
    first = args.appearance[0]
    result = {
        **looks[first], "appearance": first,
        "frames": frames, "sequences": args.sequences, "image": "960x540", "supersample": args.supersample,
        "threads": args.threads, "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(), "torch": torch.__version__,
    }
    if len(looks) > 1:
        result["looks"] = {look: {**v, f"speed_vs_{first}": v["stereo_frames_per_second"]
                                  / looks[first]["stereo_frames_per_second"]} for look, v in looks.items()}
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    record("synth", result)


if __name__ == "__main__":
    main()

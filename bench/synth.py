"""Speed of the synthetic generator: stereo frames per second at 960x540.

Times the whole per-frame work of ``bevgs synth`` (left + right ray casting, GT,
point cloud, JPEG/pickle/PCD writing) after one warm-up sequence, and writes JSON.

    python bench/synth.py [--frames 10] [--threads 2] [--out bench/results/synth.json]
"""

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import torch

from bevgs.data.synth import SynthConfig, write_dataset


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--supersample", type=int, default=1)
    ap.add_argument("--out", default="bench/results/synth.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        write_dataset(Path(tmp) / "warm", SynthConfig(sequences=1, frames=2, chunk=2, seed=99))
        cfg = SynthConfig(sequences=1, frames=args.frames, chunk=args.frames, seed=1, supersample=args.supersample)
        t = time.perf_counter()
        write_dataset(Path(tmp) / "run", cfg)
        seconds = time.perf_counter() - t
    result = {
        "stereo_frames_per_second": args.frames / seconds,
        "seconds_per_frame": seconds / args.frames,
        "frames": args.frames, "image": "960x540", "supersample": args.supersample,
        "threads": args.threads, "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(), "torch": torch.__version__,
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()

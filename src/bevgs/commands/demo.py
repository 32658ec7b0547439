"""``bevgs demo [--out DIR]``: the main job on the embedded default."""

from __future__ import annotations

from pathlib import Path


def register(sub):
    p = sub.add_parser("demo", help="run the whole pipeline on synthetic data and write a report",
                       description="Generate synthetic sequences, inspect them, evaluate the shipped model "
                                   "on them with every metric, reconstruct one frame, and write a report with "
                                   "every figure (demo_out/report.md).")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--sequences", type=int, default=3, help="synthetic sequences (default 3)")
    p.add_argument("--frames", type=int, default=6, help="frames per sequence (default 6)")
    p.add_argument("--seed", type=int, default=7, help="seed of the synthetic roads (default 7: not a training seed)")
    p.add_argument("--ckpt", help="model to run instead of the shipped one (.safetensors or a texture run)")
    p.add_argument("--video-frames", type=int, default=24)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import run_demo

    run_demo(Path(args.out), args.sequences, args.frames, args.seed, args.ckpt, args.video_frames)
    return 0

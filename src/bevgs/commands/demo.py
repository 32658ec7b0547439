"""``bevgs demo [--out DIR]``: the main job on the embedded default."""

from __future__ import annotations

from pathlib import Path


def register(sub):
    p = sub.add_parser("demo", help="run the whole pipeline on synthetic data and write a report",
                       description="Generate synthetic sequences, inspect them, and write a report "
                                   "with every figure.")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--sequences", type=int, default=2)
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import run_demo

    run_demo(Path(args.out), args.sequences, args.frames, args.seed)
    return 0

"""``bevgs inspect ROOT``: dataset statistics and calibration-check figures."""

from __future__ import annotations

import sys
from pathlib import Path

from ._types import arg_int


def register(sub):
    p = sub.add_parser("inspect", help="print dataset statistics and write check figures",
                       description="Print frames, sequences, splits, elevation range, valid-cell share "
                                   "and camera pitch/roll range; write the image with the projected ROI "
                                   "grid and the GT elevation map for a few frames (check a calibration).")
    p.add_argument("root", help="dataset root (RSRD layout)")
    p.add_argument("--out", help="figure folder (default ROOT/inspect)")
    p.add_argument("--figures", type=arg_int(0), default=3, help="frames to draw (default 3)")
    p.add_argument("--split", choices=["train", "test"],
                   help="split to draw figures from (default: train, or the first split the dataset has)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.inspect import dataset_statistics, figure_split, format_statistics, save_statistics, write_figures

    out = Path(args.out) if args.out else Path(args.root) / "inspect"
    stats = dataset_statistics(args.root)
    if not stats:
        raise ValueError(f"{args.root}: no filenames/train or filenames/test index found")
    print(format_statistics(stats))
    save_statistics(stats, out / "stats.json")
    split = figure_split(stats, args.split)
    paths = write_figures(args.root, out, split, args.figures) if args.figures > 0 else []
    print(f"statistics: {out / 'stats.json'}")
    for p in paths:
        print(f"figure: {p}")
    skipped = sum(s["skipped"] for s in stats.values())
    if skipped:
        print(f"bevgs inspect: error: {skipped} frame(s) skipped (reasons above); fix them before training or "
              "evaluating on this dataset", file=sys.stderr)
        return 2
    return 0

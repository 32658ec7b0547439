"""``bevgs preprocess ROOT``: build preprocessed/ GT from pcd/ point clouds."""

from __future__ import annotations

import json
import sys


def register(sub):
    p = sub.add_parser("preprocess", help="build ground-truth elevation maps from LiDAR point clouds",
                       description="Bin every indexed frame's point cloud into the [164, 64] grid "
                                   "(docs/rsrd_layout.md) and write preprocessed/<split>/<time>.pkl.")
    p.add_argument("root", help="dataset root (RSRD layout)")
    p.add_argument("--split", choices=["train", "test", "both"], default="both")
    p.add_argument("--keep-existing", action="store_true", help="do not overwrite existing GT files")
    p.set_defaults(func=run)


def run(args) -> int:
    from tqdm import tqdm

    from ..data.preprocess import preprocess_dataset

    splits = ("train", "test") if args.split == "both" else (args.split,)
    bar = tqdm(desc="preprocess", unit="frame")

    def progress(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    stats = preprocess_dataset(args.root, splits, overwrite=not args.keep_existing, progress=progress)
    bar.close()
    print(json.dumps({k: v for k, v in stats.items() if k != "skipped"} | {"skipped": len(stats["skipped"])},
                     indent=2))
    if stats["missing_pcd"]:
        print(f"note: {stats['missing_pcd']} indexed frame(s) have no point cloud and were not processed")
    for reason in stats["skipped"]:
        print(f"skipped: {reason}")
    if stats["skipped"]:
        print(f"bevgs preprocess: error: {len(stats['skipped'])} frame(s) skipped (listed above); their GT was "
              "not written", file=sys.stderr)
        return 2
    return 0

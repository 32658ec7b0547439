"""Study: produced the table of docs/results.md, "What the camera costs".

The same drives through two cameras: ``bevgs synth ... --camera drawn`` (each sequence's camera
as the ``broad`` look draws it: read noise 0.002-0.02, blur to 1.6 px, JPEG 70-97) and
``--camera clean`` (the same roads, light and exposure; read noise 0.0015, no blur, JPEG 97).
Each data set is scored as ``bevgs eval`` scores it (the command is run in this process, its
``metrics.json`` read back), for these rows:

* ``oracle``: each frame's plane fitted to its own GT (``--baseline plane-fit``);
* ``mono``: the shipped model on one image;
* ``sweep``: the no-learning sweep's plane and relief over ``right``
  (``--baseline sweep --sources right --sweep-readout relief``);
* ``stereo``: the shipped model with the views' relief and the relief head
  (``--sources right --sweep-readout relief``).

    OMP_WAIT_POLICY=passive python studies/camera_quality.py drawn=data/cam_drawn \\
        clean=data/cam_clean [more NAME=ROOT ...] [--out out/camera_quality] [--threads 1]

Printed as a table and written to ``results/camera_quality.json`` (``bench/_record.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bevgs.cli import main as bevgs

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record, this_command  # noqa: E402  (bench/_record.py)

ROWS = {
    "oracle": ["--baseline", "plane-fit"],
    "mono": [],
    "sweep": ["--baseline", "sweep", "--sources", "right", "--sweep-readout", "relief"],
    "stereo": ["--sources", "right", "--sweep-readout", "relief"],
}
FIGURES = ("aae_cm", "plane_free_aae_cm", "relief_gain", "relief_corr")


def score(root: str, row: str, out: Path, threads: int) -> dict:
    """The figures of ``bevgs eval`` for one row on one data set."""
    folder = out / f"{Path(root).name}_{row}"
    argv = ["eval", "--data", root, *ROWS[row], "--out", str(folder), "--overwrite", "--threads", str(threads),
            "--no-examples"]
    if bevgs(argv) != 0:
        raise SystemExit(f"bevgs {' '.join(argv)} failed")
    metrics = json.loads((folder / "metrics.json").read_text())
    figures = {k: metrics.get(k) for k in FIGURES}
    figures["spearman_rho"] = (metrics.get("uncertainty_calibration") or {}).get("spearman_rho")
    return figures


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sets", nargs="+", metavar="NAME=ROOT", help="the data sets to score, each named")
    ap.add_argument("--out", type=Path, default=Path("out/camera_quality"), help="the eval folders")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    sets = dict(s.split("=", 1) for s in args.sets)
    figures = {}
    for name, root in sets.items():
        rows = {row: score(root, row, args.out, args.threads) for row in ROWS}
        oracle = rows["oracle"]["plane_free_aae_cm"]
        for r in rows.values():
            r["plane_free_over_oracle"] = r["plane_free_aae_cm"] / oracle if oracle else None
        figures[name] = {"data": root, **rows}
    print(f"{'set':<10} {'row':<8} {'AAE':>7} {'plane-free':>10} {'/oracle':>8} {'gain':>6} {'corr':>6} {'rho':>6}")
    for name, rows in figures.items():
        for row in ROWS:
            r = rows[row]
            cells = [r["aae_cm"], r["plane_free_aae_cm"], r["plane_free_over_oracle"], r["relief_gain"],
                     r["relief_corr"], r["spearman_rho"]]
            print(f"{name:<10} {row:<8} " + " ".join(f"{v:>7.3f}" if v is not None else f"{'-':>7}" for v in cells))
    record("camera_quality", figures, this_command())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

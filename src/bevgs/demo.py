"""``bevgs demo``: the main job on the embedded default, end to end, with a report.

Stages (each prints progress and writes under OUT):
  1. ``data/``     synthetic sequences in RSRD layout (``bevgs synth``)
  2. ``inspect/``  dataset statistics and ROI/GT check figures (``bevgs inspect``)
  3. ``report.md`` a short report linking every figure
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from .io import atomic_write_text


def run_demo(out: Path, sequences: int = 2, frames: int = 6, seed: int = 0) -> Path:
    from tqdm import tqdm

    from .data.inspect import dataset_statistics, format_statistics, save_statistics, write_figures
    from .data.synth import SynthConfig, write_dataset

    out = Path(out)
    timings = {}
    t = time.perf_counter()
    print(f"[1/3] synthetic data -> {out / 'data'}")
    cfg = SynthConfig(sequences=sequences, frames=frames, chunk=max(1, frames // 2), seed=seed)
    bar = tqdm(total=sequences * frames, unit="frame", desc="synth")
    write_dataset(out / "data", cfg, lambda done, total, s: (setattr(bar, "n", done), bar.refresh()))
    bar.close()
    timings["synth_s"] = time.perf_counter() - t

    t = time.perf_counter()
    print(f"[2/3] dataset statistics and check figures -> {out / 'inspect'}")
    stats = dataset_statistics(out / "data")
    save_statistics(stats, out / "inspect" / "stats.json")
    figures = write_figures(out / "data", out / "inspect", "train", 2)
    timings["inspect_s"] = time.perf_counter() - t

    print(f"[3/3] report -> {out / 'report.md'}")
    lines = ["# bevgs demo report", "", "## Data", "", "```", format_statistics(stats), "```", "",
             "## Check figures (projected ROI grid on the GT surface; GT elevation)", ""]
    lines += [f"![{p.stem}]({p.relative_to(out)})" for p in figures]
    lines += ["", "## Timings", "", "```", json.dumps(timings, indent=2), "```", ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))
    print(f"report: {report}")
    for p in figures:
        print(f"figure: {p}")
    return report

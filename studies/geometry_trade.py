"""Study: produced the input size and channels table of docs/results.md (the cpu preset kept 264 x 480, C = 32).

The geometry branch's input size and channels against accuracy per hour of training.

For every point (image scale, C) of the study it measures the training step's time on
this machine (``bench/train.py``'s ``train_fps``, side by side in one run), gives each
point the same wall-clock budget in optimiser steps (``--minutes`` / seconds per step),
trains it from the ImageNet encoder (``bevgs train geometry``, one epoch with the LR
schedule over those steps), evaluates it on a test set (``bevgs eval``) and writes the
table. Steps are fixed from the timing run, so a run slowed by other jobs on the machine
still gets its fair share of training; ``train_min`` in the table is what it took.

    OMP_WAIT_POLICY=passive python studies/geometry_trade.py --data data/g_train --test data/f_test \
        --minutes 18 --points 0.5:32 0.5:64 0.75:32 1.0:32 --out out/trade [--threads 2]

Finished points (their eval's ``metrics.json`` exists) are not run again, so the study can
be resumed; ``--timing-only`` stops after the timing. Outputs: ``OUT/trade.json`` and
``OUT/trade.md``; runs in ``OUT/runs/``, evaluations in ``OUT/eval/``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

from bevgs.config import apply_overrides, get_preset
from bevgs.data.samples import open_samples
from bevgs.fileio import atomic_write_text
from bevgs.train.geometry import build_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from train import train_fps  # noqa: E402  (bench/train.py)
from _record import record  # noqa: E402  (bench/_record.py)


def point_config(scale: float, channels: int):
    return apply_overrides(get_preset("cpu"), {"data": {"image_scale": scale}, "model": {"channels": channels}})


def seconds_per_step(data: str, scale: float, channels: int, steps: int) -> float:
    cfg = point_config(scale, channels)
    cached = open_samples(data, cfg, "train", "geometry", cache=True, limit=cfg.train.batch_size * (steps + 2))
    fps = train_fps(build_model("bevgs", cfg), cached, cfg, steps, warmup=2)
    return cfg.train.batch_size / fps


def run(cmd: list[str], log: Path) -> None:
    print("+", " ".join(cmd), flush=True)
    with log.open("w") as f:
        subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("--data", required=True, help="training dataset root")
    ap.add_argument("--test", required=True, help="test dataset root (seeds the training never saw)")
    ap.add_argument("--test-split", default="test")
    ap.add_argument("--minutes", type=float, default=18.0, help="training budget of every point")
    ap.add_argument("--points", nargs="+", default=["0.5:32", "0.5:64", "0.75:32", "1.0:32"],
                    help="SCALE:C pairs (0.5 is 264x480, 0.75 396x720, 1.0 528x960)")
    ap.add_argument("--timing-steps", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--augment", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--eval-limit", type=int, help="evaluate only the first N test frames")
    ap.add_argument("--timing-only", action="store_true")
    ap.add_argument("--out", default="out/trade")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    (out / "eval").mkdir(parents=True, exist_ok=True)
    points = [(float(s), int(c)) for s, c in (p.split(":") for p in args.points)]
    timing_file = out / "timing.json"
    timing = json.loads(timing_file.read_text()) if timing_file.is_file() else {}
    for scale, C in points:  # all timings first, side by side, before any training
        key = f"s{scale}_c{C}"
        if key not in timing:
            timing[key] = seconds_per_step(args.data, scale, C, args.timing_steps)
            print(f"{key}: {timing[key]:.2f} s/step", flush=True)
            atomic_write_text(timing_file, json.dumps(timing, indent=2) + "\n")
    if args.timing_only:
        return
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "passive")}
    rows = []
    for scale, C in points:
        key = f"s{scale}_c{C}"
        steps = max(1, round(args.minutes * 60 / timing[key]))
        run_dir, eval_dir = out / "runs" / key, out / "eval" / key
        if not (eval_dir / "metrics.json").is_file():
            bevgs = [sys.executable, "-m", "bevgs.cli"]
            if not (run_dir / "run.json").is_file():
                run(bevgs + ["train", "geometry", "--data", args.data, "--preset", "cpu", "--out", str(run_dir),
                             "--image-scale", str(scale), "--channels", str(C), "--epochs", "1",
                             "--max-steps-per-epoch", str(steps), "--threads", str(args.threads),
                             "--val-split", "none"] + (["--augment"] if args.augment else []), out / f"{key}.train.log")
            run(bevgs + ["eval", "--data", args.test, "--split", args.test_split, "--ckpt", str(run_dir), "--out",
                         str(eval_dir), "--threads", str(args.threads), "--overwrite"]
                + (["--limit", str(args.eval_limit)] if args.eval_limit else []), out / f"{key}.eval.log")
        rows.append(row(scale, C, timing[key], run_dir, eval_dir))
    report = {"minutes": args.minutes, "data": args.data, "test": args.test, "threads": args.threads,
              "torch": torch.__version__, "rows": rows}
    atomic_write_text(out / "trade.json", json.dumps(report, indent=2) + "\n")
    atomic_write_text(out / "trade.md", table(rows))
    print(table(rows))
    record("geometry_trade", report)


def row(scale: float, C: int, s_step: float, run_dir: Path, eval_dir: Path) -> dict:
    m = json.loads((eval_dir / "metrics.json").read_text())
    r = json.loads((run_dir / "run.json").read_text())
    cfg = json.loads((run_dir / "config.json").read_text())
    H, W = point_config(scale, C).data.input_size
    cal = m.get("uncertainty_calibration") or {}
    return {"input": [H, W], "channels": C, "batch": cfg["train"]["batch_size"], "s_per_step": s_step,
            "steps": r["steps"], "train_min": r["train_time_s"] / 60, "parameters": r.get("parameters"),
            "aae_cm": m["aae_cm"], "rmse_cm": m["rmse_cm"], "mean_abs_bias_cm": m["mean_abs_bias_cm"],
            "plane_free_aae_cm": m["plane_free_aae_cm"], "spearman_rho": cal.get("spearman_rho"),
            "frame_spearman_rho": cal.get("frame_spearman_rho")}


def table(rows: list[dict]) -> str:
    f = lambda v, d=3: "-" if v is None else f"{v:.{d}f}"  # noqa: E731
    lines = ["| input | C | s/step (timed) | steps | train min | AAE (cm) | RMSE (cm) | mean abs bias (cm) | "
             "plane-free AAE (cm) | rho | rho within frames |", "|" + "---|" * 11]
    for r in rows:
        lines.append(f"| {r['input'][0]}x{r['input'][1]} | {r['channels']} | {f(r['s_per_step'], 2)} | {r['steps']} | "
                     f"{f(r['train_min'], 1)} | {f(r['aae_cm'])} | {f(r['rmse_cm'])} | {f(r['mean_abs_bias_cm'])} | "
                     f"{f(r['plane_free_aae_cm'])} | {f(r['spearman_rho'], 2)} | {f(r['frame_spearman_rho'], 2)} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()

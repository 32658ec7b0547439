"""Training speed of the geometry branch, and whether the data pipeline keeps up.

Measures, on one dataset and machine, side by side in one run:

* ``pipeline_decode``: frames/s the training loader delivers when it decodes the
  JPEGs (the first epoch: ``open_samples`` without a warm cache);
* ``pipeline_cached``: frames/s from the in-memory cache of decoded, resized
  images (every later epoch);
* ``train``: training frames/s of full optimiser steps (forward, loss with the
  calibration term, backward, AdamW), after warm-up steps;

and the ratios pipeline / train (the loader must deliver several times what the
model consumes, so training never waits for data).

    python bench/train.py --data data/f_train [--preset cpu] [--steps 6] [--batch 4] [--threads 2]
    python bench/train.py --data data/f_train --channels 48 --image-scale 0.75   # a trade-study point
"""

import argparse
import json
import os
import platform
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from _record import record
from bevgs.config import apply_overrides, get_preset
from bevgs.data.samples import open_samples
from bevgs.train.geometry import GeometryTask, build_model


def pipeline_fps(dataset, frames: int, batch: int) -> float:
    loader = DataLoader(dataset, batch_size=batch, shuffle=False)
    n, t = 0, time.perf_counter()
    for b in loader:
        n += b["image"].shape[0]
        if n >= frames:
            break
    return n / (time.perf_counter() - t)


def train_fps(model, dataset, cfg, steps: int, warmup: int) -> float:
    task = GeometryTask(cfg.train.bin_weight, cfg.train.shape_weight)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    loader = DataLoader(dataset, batch_size=cfg.train.batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(0))
    model.train()
    it, done, t = iter(loader), 0, None
    for step in range(warmup + steps):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        if step == warmup:
            t = time.perf_counter()
        loss, _ = task.loss(model, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step >= warmup:
            done += batch["image"].shape[0]
    return done / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="dataset root (RSRD layout) with a train split")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--arch", default="bevgs")
    ap.add_argument("--prior", choices=["car-plane", "none"])
    ap.add_argument("--channels", type=int)
    ap.add_argument("--image-scale", type=float)
    ap.add_argument("--batch", type=int)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--pipeline-frames", type=int, default=48)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="bench/results/train.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = apply_overrides(get_preset(args.preset), {
        "data": {"image_scale": args.image_scale},
        "model": {"geometry_prior": args.prior, "channels": args.channels},
        "train": {"batch_size": args.batch}})
    cached = open_samples(args.data, cfg, "train", "geometry", cache=True)
    n = min(args.pipeline_frames, len(cached))
    decode = pipeline_fps(cached, n, cfg.train.batch_size)  # fills the cache
    from_cache = pipeline_fps(cached, n, cfg.train.batch_size)
    model = build_model(args.arch, cfg)
    train = train_fps(model, cached, cfg, args.steps, args.warmup)
    result = {
        "data": args.data, "preset": cfg.preset, "arch": args.arch, "prior": cfg.model.geometry_prior,
        "input": list(cfg.data.input_size), "channels": cfg.model.channels, "batch": cfg.train.batch_size,
        "pipeline_decode_fps": decode, "pipeline_cached_fps": from_cache, "train_fps": train,
        "decode_over_train": decode / train, "cached_over_train": from_cache / train,
        "parameters": sum(p.numel() for p in model.parameters()), "steps": args.steps, "threads": args.threads,
        "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "torch": torch.__version__,
    }
    print(json.dumps(result, indent=2))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    record("train", result)


if __name__ == "__main__":
    main()

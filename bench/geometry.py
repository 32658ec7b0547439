"""Speed of the geometry branch: parameters and inference FPS at both presets.

    python bench/geometry.py                      # this machine: CUDA if present, else CPU
    python bench/geometry.py --device cpu --threads 2 --iters 10
    python bench/geometry.py --device cuda --dtype float16 --batch 1 8

Inference is the full forward pass (image in [0, 1] -> elevation and
uncertainty maps), in eval mode under ``torch.inference_mode``, on random input
with RSRD intrinsics and a typical pose, after warm-up iterations; CUDA timings
are synchronised. FPS = batch * iterations / seconds. The paper reports 26.3 FPS
for the whole BEV-GS model (both branches) at 528 x 960 on an A100, and about 8M
parameters. Results are printed as a table and written as JSON with the
conditions (device, threads, dtype, batch, torch version).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from _record import record
from bevgs import __version__
from bevgs.config import get_preset
from bevgs.frames import scale_intrinsics, vert2cam
from bevgs.fileio import atomic_write_text
from bevgs.model import build_geometry_model, count_parameters
from bevgs.rig import RSRD_RIG

DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def bench_one(arch: str, preset: str, batch: int, device: torch.device, dtype: torch.dtype, warmup: int,
              iters: int, min_seconds: float) -> dict:
    cfg = get_preset(preset)
    cfg.model.pretrained = False  # weights do not change the speed
    H, W = cfg.data.input_size
    model = build_geometry_model(arch, cfg.model, (H, W)).to(device).eval()
    K = torch.tensor(scale_intrinsics(RSRD_RIG.K, cfg.data.image_scale), dtype=torch.float32).expand(batch, 3, 3)
    R = torch.tensor(vert2cam(np.deg2rad(18.0), 0.0), dtype=torch.float32).expand(batch, 3, 3)
    x = torch.rand(batch, 3, H, W)
    K, R, x = K.to(device).contiguous(), R.to(device).contiguous(), x.to(device)
    autocast = dtype != torch.float32

    def step():
        with torch.inference_mode(), torch.autocast(device.type, dtype=dtype, enabled=autocast):
            out = model(x, K, R)
        return out["elevation"]

    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    for _ in range(warmup):
        step()
    sync()
    n, t0 = 0, time.perf_counter()
    while n < iters or time.perf_counter() - t0 < min_seconds:
        step()
        n += 1
    sync()
    dt = time.perf_counter() - t0
    mem = torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None
    return {"arch": arch, "preset": preset, "input": f"{H}x{W}", "batch": batch, "iterations": n,
            "seconds": round(dt, 3), "ms_per_batch": round(1000 * dt / n, 2), "fps": round(batch * n / dt, 2),
            "parameters": count_parameters(model), "peak_cuda_mib": round(mem, 1) if mem else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--presets", nargs="+", default=["cpu", "paper"], choices=["cpu", "paper"])
    p.add_argument("--arch", nargs="+", default=["bevgs"], choices=["bevgs", "roadbev"])
    p.add_argument("--batch", nargs="+", type=int, default=[1])
    p.add_argument("--dtype", default="float32", choices=sorted(DTYPES), help="autocast dtype (float32: none)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--iters", type=int, default=10, help="minimum timed iterations")
    p.add_argument("--min-seconds", type=float, default=0.0, help="keep timing at least this long")
    p.add_argument("--out", default="bench/results/geometry.json", help="JSON output")
    args = p.parse_args(argv)

    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    dtype = DTYPES[args.dtype]
    if device.type == "cpu" and dtype == torch.float16:
        p.error("float16 autocast is for CUDA; use bfloat16 or float32 on the CPU")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else (platform.processor() or platform.machine())
    conditions = {"device": str(device), "device_name": name, "threads": torch.get_num_threads(), "dtype": args.dtype,
                  "torch": torch.__version__, "bevgs": __version__, "python": platform.python_version(),
                  "mode": "eval, inference_mode, random input, full forward (elevation + uncertainty)"}
    print(json.dumps(conditions))
    rows = []
    for preset in args.presets:
        for arch in args.arch:
            for b in args.batch:
                r = bench_one(arch, preset, b, device, dtype, args.warmup, args.iters, args.min_seconds)
                rows.append(r)
                print(f"{arch:8s} {preset:6s} {r['input']:>8s} batch {b:3d}: {r['ms_per_batch']:9.2f} ms/batch "
                      f"{r['fps']:8.2f} FPS  {r['parameters'] / 1e6:.2f}M params", flush=True)
    atomic_write_text(Path(args.out), json.dumps({"conditions": conditions, "results": rows}, indent=2) + "\n")
    print(f"written {args.out}")
    record("geometry", {"conditions": conditions, "results": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())

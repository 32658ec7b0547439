"""Prediction speed of the full model (geometry + texture + Gaussians, ready to render):
eager PyTorch against onnxruntime, at the cpu and paper presets, batch 1, float32.

    python bench/model.py                          # both presets, both runtimes
    python bench/model.py --presets cpu --profile  # and where the eager time goes
    python bench/model.py --out bench_model.json

The cpu preset runs the shipped model, the paper preset an untrained model of its
shapes (speed does not depend on the weights). The input is the fixed check input of
the ONNX export (``bevgs.deploy.onnx_export.check_inputs``). Times are the median wall
time over ``--repeats`` runs after ``--warmup`` runs; FPS = 1 / median. The conditions
(threads, CPU, load average before and after, versions) are recorded beside them. On a
shared machine run it as ``OMP_WAIT_POLICY=passive python bench/model.py``.

``--profile`` times the eager model's parts with forward hooks: the encoders, the
height fusion (3D convolutions), the decoders, the SH head; ``sampling`` is every call
of the view transform's bilinear sampling (``sample_features``: the geometry anchors,
the texture query, the colour skip); ``other`` is what is left (the prior, the
soft-argmax, the Gaussians).

Goals (issue: real-time CPU inference, 2 cores): cpu preset >= 10 FPS, paper preset >= 2 FPS.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from bevgs.config import get_preset
from bevgs.deploy.onnx_export import check_inputs, export_onnx
from bevgs.model import load_model
from bevgs.model.loading import build_full_model

INPUTS = ("image", "K", "R_vert2cam", "R_l2c")


def model_of(preset: str):
    """(model in eval mode, config): the shipped model for cpu, an untrained one otherwise."""
    if preset == "cpu":
        loaded = load_model(None)
        return loaded.model.eval(), loaded.config
    cfg = get_preset(preset)
    torch.manual_seed(0)
    return build_full_model(cfg).eval(), cfg


def timed(fn, repeats: int, warmup: int) -> dict:
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        runs.append(time.perf_counter() - t)
    med = statistics.median(runs)
    return {"median_s": med, "min_s": min(runs), "fps": 1.0 / med, "runs": len(runs)}


def eager_fn(model, inputs):
    def run():
        with torch.inference_mode():
            return model(inputs["image"], inputs["K"], inputs["R_vert2cam"], R_l2c=inputs["R_l2c"])
    return run


def onnx_fn(path: Path, inputs, threads: int):
    from bevgs.deploy import OnnxModel

    m = OnnxModel(path, threads=threads)
    feeds = [inputs[k].numpy() for k in INPUTS[:3 + len(m.extra_inputs)]]
    return lambda: m.run(*feeds)


PARTS = {"geometry encoder": "geometry.encoder", "height fusion": "geometry.fusion",
         "geometry decoder": "geometry.decoder", "texture encoder": "texture.encoder",
         "texture decoder": "texture.decoder", "SH head": "texture.head"}


@contextmanager
def part_timers(model, totals: dict):
    """Forward hooks adding each part's wall time to ``totals``; ``sampling`` wraps sample_features."""
    import bevgs.model.geometry as geometry
    import bevgs.model.texture as texture

    handles, starts = [], {}
    for name, path in PARTS.items():
        mod = model.get_submodule(path)
        handles.append(mod.register_forward_pre_hook(lambda m, a, n=name: starts.__setitem__(n, time.perf_counter())))
        handles.append(mod.register_forward_hook(
            lambda m, a, o, n=name: totals.__setitem__(n, totals.get(n, 0.0) + time.perf_counter() - starts[n])))
    original = geometry.sample_features

    def sampling(*a, **k):
        t = time.perf_counter()
        out = original(*a, **k)
        totals["sampling"] = totals.get("sampling", 0.0) + time.perf_counter() - t
        return out

    geometry.sample_features = texture.sample_features = sampling
    try:
        yield
    finally:
        geometry.sample_features = texture.sample_features = original
        for h in handles:
            h.remove()


def profile(model, inputs, repeats: int) -> dict:
    run = eager_fn(model, inputs)
    run()
    totals: dict = {}
    with part_timers(model, totals):
        t = time.perf_counter()
        for _ in range(repeats):
            run()
        total = (time.perf_counter() - t) / repeats
    parts = {k: v / repeats for k, v in totals.items()}
    parts["other"] = total - sum(parts.values())
    return {"total_s": total, "parts_s": parts, "share": {k: v / total for k, v in parts.items()}}


def conditions(threads: int) -> dict:
    import onnxruntime

    return {"threads": threads, "torch_threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "load_average": list(os.getloadavg()), "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__, "python": sys.version.split()[0], "batch": 1, "dtype": "float32",
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY")}


def bench_preset(preset: str, runtimes, repeats: int, warmup: int, threads: int, want_profile: bool) -> dict:
    model, cfg = model_of(preset)
    inputs = check_inputs(tuple(cfg.data.input_size))
    n_gauss = cfg.model.gaussian_grid.nz * cfg.model.gaussian_grid.nx
    res = {"input": list(cfg.data.input_size), "gaussians": n_gauss,
           "parameters": sum(p.numel() for p in model.parameters())}
    if "eager" in runtimes:
        res["eager"] = timed(eager_fn(model, inputs), repeats, warmup)
    if "onnx" in runtimes:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"{preset}.onnx"
            meta = export_onnx(model, cfg, path)
            res["onnx"] = {**timed(onnx_fn(path, inputs, threads), repeats, warmup), "parity": meta["parity"]}
    if "eager" in res and "onnx" in res:
        res["onnx_speedup"] = res["eager"]["median_s"] / res["onnx"]["median_s"]
    if want_profile:
        res["profile"] = profile(model, inputs, max(1, repeats // 2))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--runtimes", nargs="+", default=["eager", "onnx"], choices=["eager", "onnx"])
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch and onnxruntime threads")
    ap.add_argument("--profile", action="store_true", help="where the eager time goes")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    report = {"conditions": conditions(args.threads), "results": {}}
    for preset in args.presets:
        r = bench_preset(preset, args.runtimes, args.repeats, args.warmup, args.threads, args.profile)
        report["results"][preset] = r
        line = ", ".join(f"{rt} {r[rt]['fps']:.2f} FPS ({1e3 * r[rt]['median_s']:.0f} ms)" for rt in args.runtimes)
        print(f"{preset}: {r['input'][1]}x{r['input'][0]}, {r['gaussians']} Gaussians: {line}", flush=True)
        if "profile" in r:
            for k, v in sorted(r["profile"]["parts_s"].items(), key=lambda kv: -kv[1]):
                print(f"  {k:18s} {1e3 * v:7.1f} ms  {100 * r['profile']['share'][k]:5.1f} %")
    report["conditions"]["load_average_after"] = list(os.getloadavg())
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

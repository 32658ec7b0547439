"""Prediction speed of the full model (geometry + texture + Gaussians, ready to render):
eager PyTorch, its inference copy and onnxruntime, at the cpu and paper presets, batch 1,
float32.

    python bench/model.py                          # both presets, every runtime
    python bench/model.py --presets cpu --profile  # and where the eager time goes
    python bench/model.py --runtimes eager fast    # the plain modules beside the inference copy
    python bench/model.py --out bench_model.json

Runtimes: ``eager`` the model's own modules; ``fast`` its inference copy
(``bevgs.model.inference.fuse_for_inference``, what ``bevgs reconstruct`` runs: BatchNorms
folded, channels_last, the lean height fusion, the split SH head); ``onnx`` the exported
graph on onnxruntime (``--onnx-spinning``: with its threads spinning, onnxruntime's own
default).

The cpu preset runs the shipped model, the paper preset an untrained model of its
shapes (speed does not depend on the weights). The input is the fixed check input of
the ONNX export (``bevgs.deploy.onnx_export.check_inputs``). The runtimes run side by
side, one run of each in turn, ``--repeats`` times after ``--warmup`` rounds; times are the
median wall time (FPS = 1 / median) and the median CPU time of the process (all threads:
less moved by other work on a shared machine than the wall time). ``speedup`` is the eager
median over each runtime's. The largest differences of the fast copy's outputs from the
eager model's are recorded beside its times. The conditions (threads, CPU, load average
before and after, versions) are recorded too. On a shared machine run it as
``OMP_WAIT_POLICY=passive python bench/model.py``.

``--profile`` times the parts of each eager runtime (``eager``, ``fast``) with forward
hooks, in CPU time: the encoders, the height fusion (3D convolutions), the decoders, the
SH head (with its up-sampling); ``sampling`` is every call of the view transform's
bilinear sampling (``sample_features``: the geometry anchors, the texture query, the
colour skip); ``other`` is what is left (the prior, the soft-argmax, the image patches,
the colour skip's base colour, the Gaussians).

Goals (issue: real-time CPU inference, 2 cores): cpu preset >= 10 FPS, paper preset >= 2 FPS.

Measured (2 cores shared with a training run, load average 3.1-3.7, OMP_WAIT_POLICY=passive,
torch 2.14.1, onnxruntime 1.32.0; medians, side by side):

* cpu preset (12.2 GFLOP a frame), 10 rounds: eager 537 ms (1.86 FPS), fast 387 ms
  (2.58 FPS, x1.39; CPU time x1.40), onnx 555 ms (x0.97). fast - eager, largest:
  elevation 2.4e-6 cm, uncertainty 3.6e-6 cm, SH 1.8e-5. CPU ms by part, eager -> fast:
  texture decoder 119 -> 70, SH head 98 -> 50, encoders 78 -> 49 and 74 -> 48, sampling
  43 -> 45, geometry decoder 38 -> 41 (GroupNorm: nothing to fold), height fusion
  35 -> 23, other 42 -> 58 (the DC step moved out of the head, the channels_last inputs);
  total 527 -> 383.
* paper preset (373 GFLOP a frame, 3 rounds): eager 10.7 s, fast 6.6 s (x1.62). Half of
  that is the page faults of glibc handing large blocks back to the kernel: with
  ``MALLOC_MMAP_THRESHOLD_=4294967296 MALLOC_TRIM_THRESHOLD_=68719476736`` in the
  environment eager takes 5.8 s and fast 4.4 s (x1.34).
* onnxruntime: threads spinning (its default) 761 ms, sleeping 564 ms (x1.35, now the
  default of ``OnnxModel``); the inference copy exported gives the same time as the
  model's own graph (563 ms), onnxruntime making its own fusions.
* Tried and left out: ``torch.compile`` (inductor) of the copy, 102 s to compile, 446 ms
  against 369 ms eager; TorchScript freeze + ``optimize_for_inference``, slower per part
  (texture decoder 126 ms against 72); activations inside oneDNN's convolutions
  (``torch.ops.mkldnn._convolution_pointwise``), 1 % in the whole model (the encoders
  4 %), not worth a private operator; 3x3 patches gathered at the points instead of
  unfolding the image, 3-10x slower in eager PyTorch than unfold + grid_sample; a
  channels_last patch map for grid_sample, slower on the real (coherent) points; weights
  prepacked for oneDNN, 3 % on an encoder.

Neither goal is in reach of the same weights on 2 cores: 10 FPS at the cpu preset is
122 GFLOP/s of small and depthwise convolutions, 2 FPS at the paper preset 745 GFLOP/s.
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

from _record import record
from bevgs.config import get_preset
from bevgs.deploy.onnx_export import check_inputs, export_onnx
from bevgs.model import load_model
from bevgs.model.inference import fuse_for_inference
from bevgs.model.loading import build_full_model

INPUTS = ("image", "K", "R_vert2cam", "R_l2c")
RUNTIMES = ("eager", "fast", "onnx")


def model_of(preset: str):
    """(model in eval mode, config): the shipped model for cpu, an untrained one otherwise."""
    if preset == "cpu":
        loaded = load_model(None)
        return loaded.model.eval(), loaded.config
    cfg = get_preset(preset)
    torch.manual_seed(0)
    return build_full_model(cfg).eval(), cfg


def side_by_side(fns: dict, repeats: int, warmup: int) -> dict:
    """{name: timings} of each ``fns[name]()``, run in turn (one of each per round)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall, cpu = {k: [] for k in fns}, {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t, c = time.perf_counter(), time.process_time()
            fn()
            wall[k].append(time.perf_counter() - t)
            cpu[k].append(time.process_time() - c)
    out = {}
    for k in fns:
        med = statistics.median(wall[k])
        out[k] = {"median_s": med, "min_s": min(wall[k]), "fps": 1.0 / med, "cpu_median_s": statistics.median(cpu[k]),
                  "runs": repeats}
    return out


def eager_fn(model, inputs):
    def run():
        with torch.inference_mode():
            return model(inputs["image"], inputs["K"], inputs["R_vert2cam"], R_l2c=inputs["R_l2c"])
    return run


def onnx_fn(path: Path, inputs, threads: int, spinning: bool):
    from bevgs.deploy import OnnxModel

    m = OnnxModel(path, threads=threads, spinning=spinning)
    feeds = [inputs[k].numpy() for k in INPUTS[:3 + len(m.extra_inputs)]]
    return lambda: m.run(*feeds)


def differences(fast: dict, plain: dict) -> dict:
    """Largest absolute difference of the fast copy's outputs from the model's."""
    return {k: float((fast[k] - plain[k]).abs().max()) for k in ("elevation", "uncertainty", "sh")}


PARTS = {"geometry encoder": "geometry.encoder", "height fusion": "geometry.fusion",
         "geometry decoder": "geometry.decoder", "texture encoder": "texture.encoder",
         "texture decoder": "texture.decoder", "SH head": "texture.head"}


def part(model, path: str):
    """The submodule ``path`` names; in the inference copy the texture branch's own modules
    sit one level down (``texture.texture``), beside its SH head."""
    try:
        return model.get_submodule(path)
    except AttributeError:
        return model.get_submodule(path.replace("texture.", "texture.texture.", 1))


@contextmanager
def part_timers(model, totals: dict):
    """Forward hooks adding each part's CPU time to ``totals``; ``sampling`` wraps sample_features."""
    import bevgs.model.geometry as geometry
    import bevgs.model.texture as texture

    handles, starts = [], {}
    clock = time.process_time
    for name, path in PARTS.items():
        mod = part(model, path)
        handles.append(mod.register_forward_pre_hook(lambda m, a, n=name: starts.__setitem__(n, clock())))
        handles.append(mod.register_forward_hook(
            lambda m, a, o, n=name: totals.__setitem__(n, totals.get(n, 0.0) + clock() - starts[n])))
    original = geometry.sample_features

    def sampling(*a, **k):
        t = clock()
        out = original(*a, **k)
        totals["sampling"] = totals.get("sampling", 0.0) + clock() - t
        return out

    geometry.sample_features = texture.sample_features = sampling
    try:
        yield
    finally:
        geometry.sample_features = texture.sample_features = original
        for h in handles:
            h.remove()


def profile(model, inputs, repeats: int) -> dict:
    """CPU seconds of each part of one prediction (``PARTS``, sampling, other)."""
    run = eager_fn(model, inputs)
    run()
    totals: dict = {}
    with part_timers(model, totals):
        t = time.process_time()
        for _ in range(repeats):
            run()
        total = (time.process_time() - t) / repeats
    parts = {k: v / repeats for k, v in totals.items()}
    parts["other"] = total - sum(parts.values())
    return {"total_cpu_s": total, "parts_cpu_s": parts, "share": {k: v / total for k, v in parts.items()}}


def conditions(threads: int) -> dict:
    import onnxruntime

    return {"threads": threads, "torch_threads": torch.get_num_threads(), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "load_average": list(os.getloadavg()), "torch": torch.__version__,
            "onnxruntime": onnxruntime.__version__, "python": sys.version.split()[0], "batch": 1, "dtype": "float32",
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY")}


def bench_preset(preset: str, runtimes, repeats: int, warmup: int, threads: int, want_profile: bool,
                 spinning: bool = False) -> dict:
    model, cfg = model_of(preset)
    inputs = check_inputs(tuple(cfg.data.input_size))
    n_gauss = cfg.model.gaussian_grid.nz * cfg.model.gaussian_grid.nx
    res = {"input": list(cfg.data.input_size), "gaussians": n_gauss,
           "parameters": sum(p.numel() for p in model.parameters())}
    models, fns = {}, {}
    if "eager" in runtimes:
        models["eager"] = model
    if "fast" in runtimes:
        t = time.perf_counter()
        models["fast"] = fuse_for_inference(model)
        res["fuse_s"] = time.perf_counter() - t
    fns.update({k: eager_fn(m, inputs) for k, m in models.items()})
    with tempfile.TemporaryDirectory() as tmp:
        if "onnx" in runtimes:
            path = Path(tmp) / f"{preset}.onnx"
            res["onnx_parity"] = export_onnx(model, cfg, path)["parity"]
            fns["onnx"] = onnx_fn(path, inputs, threads, spinning)
        res.update(side_by_side(fns, repeats, warmup))
    if "fast" in models:
        res["fast_differences"] = differences(fns["fast"](), eager_fn(model, inputs)())
    if "eager" in res:
        res["speedup"] = {k: res["eager"]["median_s"] / res[k]["median_s"] for k in fns if k != "eager"}
        res["cpu_speedup"] = {k: res["eager"]["cpu_median_s"] / res[k]["cpu_median_s"] for k in fns if k != "eager"}
    if want_profile:
        res["profile"] = {k: profile(m, inputs, max(1, repeats // 2)) for k, m in models.items()}
    return res


def print_profile(profiles: dict) -> None:
    names = list(profiles)
    first = profiles[names[0]]["parts_cpu_s"]
    print("  CPU ms by part   " + "".join(f"{n:>10s}" for n in names))
    for k in sorted(first, key=lambda k: -first[k]):
        print(f"  {k:16s} " + "".join(f"{1e3 * profiles[n]['parts_cpu_s'].get(k, 0.0):10.1f}" for n in names))
    print(f"  {'total':16s} " + "".join(f"{1e3 * profiles[n]['total_cpu_s']:10.1f}" for n in names))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
    ap.add_argument("--runtimes", nargs="+", default=list(RUNTIMES), choices=RUNTIMES)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=os.cpu_count(), help="torch and onnxruntime threads")
    ap.add_argument("--onnx-spinning", action="store_true", help="onnxruntime's threads spin between operators")
    ap.add_argument("--profile", action="store_true", help="where the eager time goes")
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    report = {"conditions": conditions(args.threads), "results": {}}
    for preset in args.presets:
        r = bench_preset(preset, args.runtimes, args.repeats, args.warmup, args.threads, args.profile,
                         args.onnx_spinning)
        report["results"][preset] = r
        line = ", ".join(f"{rt} {r[rt]['fps']:.2f} FPS ({1e3 * r[rt]['median_s']:.0f} ms, cpu "
                         f"{1e3 * r[rt]['cpu_median_s']:.0f} ms)" for rt in args.runtimes)
        print(f"{preset}: {r['input'][1]}x{r['input'][0]}, {r['gaussians']} Gaussians: {line}", flush=True)
        if "speedup" in r:
            print("  speedup over eager: " + ", ".join(f"{k} x{v:.2f} (cpu x{r['cpu_speedup'][k]:.2f})"
                                                    for k, v in r["speedup"].items()))
        if "fast_differences" in r:
            print(f"  fast - eager, largest: {r['fast_differences']}")
        if "profile" in r:
            print_profile(r["profile"])
    report["conditions"]["load_average_after"] = list(os.getloadavg())
    print(f"load average {report['conditions']['load_average']} -> {report['conditions']['load_average_after']}")
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    record("model", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

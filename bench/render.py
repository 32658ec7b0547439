"""Renderer speed: every available backend on the paper and cpu preset road scenes.

    python bench/render.py                       # both presets, all backends here
    python bench/render.py --presets paper --repeats 5 --out bench_render.json

Scenes: grid Gaussians on a synthetic bumpy road (``bevgs.render.testing.road_scene``)
seen by the RSRD-like camera: the paper preset is 512 x 1312 = 671,744 Gaussians at
960 x 528; the cpu preset 256 x 656 = 167,936 Gaussians at 480 x 264.

Measured, per backend: ``forward`` (rendering, no gradient: inference / evaluation) and
``forward_backward`` (render, then back-propagate a loss into every Gaussian input:
means, quats, scales, opacities, SH). Times are the minimum wall time over ``--repeats`` runs
after one warm-up (the ``torch`` reference: one run, no warm-up, as it takes seconds),
with the process CPU time of that run and the load average (the machine may be shared).
Ratios are against the ``torch`` reference measured in the same run.

On a shared machine (other jobs on the same cores) run it as
``OMP_WAIT_POLICY=passive python bench/render.py``: OpenMP threads that spin at
barriers while a sibling thread is descheduled make both torch and numba 2-8x slower.

Targets (render issues): cpu >= 20x torch for forward+backward at the paper preset; cpu
paper-preset forward <= 0.1 s on 2 cores (issue #15; it was 0.18-0.24 s on an idle 2-core
machine before the forward-only path, ``bevgs.render._cpu_forward``); gsplat on a GPU:
the paper reports 2061 FPS.

Measured for issue #15, cpu backend, the code before and after the forward-only path run
in alternating processes (4 each, minimum of 5 runs) on 2 cores that a 2-process
background job kept busy (1-minute load average 4.2-4.8, so wall time equalled CPU time):
paper forward 0.239 -> 0.173 s, forward+backward 0.764 -> 0.688 s; cpu preset forward
0.061 -> 0.043 s, forward+backward 0.195 -> 0.178 s. The 0.1 s target was not reached
under that load. Images and gradients are bit for bit those of the code before.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from _record import record
from bevgs.render import available_backends, opencv_to_pixel_centre_K, rasterize
from bevgs.render.testing import road_scene


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def _time(fn, repeats: int, warmup: int, device: str) -> dict:
    for _ in range(warmup):
        fn()
    _sync(device)
    runs, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        runs.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    # process CPU seconds (all threads) of the fastest run: less sensitive than wall time
    # to other jobs on a shared machine; wall ~ cpu / cores when the cores are free.
    best = runs.index(min(runs))
    return {"min_s": runs[best], "median_s": statistics.median(runs), "cpu_s": cpu[best],
            "runs": len(runs)}


def bench_preset(preset: str, backends: list[str], repeats: int) -> dict:
    gaussians, cam = road_scene(preset)
    out = {"n_gaussians": len(gaussians), "width": cam.width, "height": cam.height,
           "backends": {}}
    for backend in backends:
        device = "cuda" if backend == "gsplat" else "cpu"
        g = gaussians.to(device)
        viewmat = torch.tensor(cam.viewmat_left(), dtype=torch.float32, device=device)
        K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32, device=device)
        params = [g.means, g.quats, g.scales, g.opacities, g.sh]
        target = torch.rand(cam.height, cam.width, 3, device=device,
                            generator=torch.Generator(device).manual_seed(0))

        def forward():
            with torch.no_grad():
                return rasterize(*params, viewmat, K, cam.width, cam.height, backend=backend)

        def forward_backward():
            leaves = [p.detach().requires_grad_() for p in params]
            rgb, _ = rasterize(*leaves, viewmat, K, cam.width, cam.height, backend=backend)
            (rgb - target).abs().mean().backward()
            return leaves

        slow = backend == "torch"
        r, w = (1, 0) if slow else (repeats, 1)
        rgb, alpha = forward()
        res = {"forward": _time(forward, r, w, device),
               "forward_backward": _time(forward_backward, r, w, device),
               "coverage": float((alpha > 0.5).float().mean())}
        res["forward_fps"] = 1.0 / res["forward"]["min_s"]
        out["backends"][backend] = res
        print(f"  {preset:5s} {backend:6s} forward {res['forward']['min_s']:8.3f} s   "
              f"forward+backward {res['forward_backward']['min_s']:8.3f} s", flush=True)
    ref = out["backends"].get("torch")
    if ref:
        for res in out["backends"].values():
            res["speedup_forward"] = ref["forward"]["min_s"] / res["forward"]["min_s"]
            res["speedup_forward_backward"] = (ref["forward_backward"]["min_s"]
                                               / res["forward_backward"]["min_s"])
    return out


def table(result: dict) -> str:
    lines = ["| preset | backend | forward (s) | fwd+bwd (s) | forward FPS | fwd x torch | "
             "fwd+bwd x torch |", "|---|---|---|---|---|---|---|"]
    for preset, p in result["presets"].items():
        for backend, r in p["backends"].items():
            lines.append(
                f"| {preset} ({p['n_gaussians']:,} G, {p['width']}x{p['height']}) | {backend} | "
                f"{r['forward']['min_s']:.3f} | {r['forward_backward']['min_s']:.3f} | "
                f"{r['forward_fps']:.1f} | {r.get('speedup_forward', float('nan')):.1f} | "
                f"{r.get('speedup_forward_backward', float('nan')):.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--presets", nargs="+", default=["paper", "cpu"], choices=["paper", "cpu"])
    ap.add_argument("--backends", nargs="+", default=None,
                    help="default: every backend available here (torch, cpu, gsplat with CUDA)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", type=Path, default=None, help="write the JSON here")
    ap.add_argument("--threads", type=int, default=None,
                    help="CPU threads for torch and numba (default: their defaults, all cores)")
    args = ap.parse_args(argv)
    backends = args.backends or available_backends()
    import numba

    if args.threads:
        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)

    result = {
        "machine": {"platform": platform.platform(), "processor": platform.processor(),
                    "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "numba_threads": numba.get_num_threads(),
                    "load_average": os.getloadavg(),
                    "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
                    "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
                    "torch": torch.__version__},
        "presets": {},
    }
    for preset in args.presets:
        result["presets"][preset] = bench_preset(preset, backends, args.repeats)
    paper = result["presets"].get("paper", {}).get("backends", {})
    if "cpu" in paper:
        result["targets"] = {
            "cpu_forward_at_most_0.1s": paper["cpu"]["forward"]["min_s"] <= 0.1,
        }
        if "torch" in paper:
            speedup = paper["cpu"]["speedup_forward_backward"]
            result["targets"]["cpu_fwd_bwd_20x_torch"] = speedup >= 20
    if "gsplat" in paper:
        fps = paper["gsplat"]["forward_fps"]
        result.setdefault("targets", {})["gsplat_forward_fps_paper_reports_2061"] = fps
    result["machine"]["load_average_after"] = os.getloadavg()
    print(table(result))
    for name, value in result.get("targets", {}).items():
        print(f"target {name}: {value}")
    print("load average before / after: {} / {}".format(
        *(", ".join(f"{x:.2f}" for x in result["machine"][k])
          for k in ("load_average", "load_average_after"))))
    text = json.dumps(result, indent=2)
    if args.out:
        from bevgs.fileio import atomic_write_text

        atomic_write_text(args.out, text + "\n")
    else:
        print(text)
    record("render", result)
    return 0


if __name__ == "__main__":
    sys.exit(main())

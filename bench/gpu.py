"""On a GPU: the paper preset's prediction FPS and gsplat's rendering FPS, beside the
cpu backend on the same scene. The paper reports 26 FPS (prediction) and 2061 FPS
(rendering) on an A100.

    python bench/gpu.py --out gpu.json                 # everything, a few minutes
    python bench/gpu.py --quick                        # fewer repeats

Measured, each after warm-up, with ``torch.cuda.synchronize`` around every timed run:

* ``predict``: the full paper-preset model (geometry + texture + Gaussians, an untrained
  model of its shapes: speed does not depend on the weights), batch 1, float32 and
  float16 autocast, in ``torch.inference_mode``; FPS = 1 / median;
* ``render``: the forward pass of the paper-preset road scene (671,744 Gaussians at
  960 x 528, ``bevgs.render.testing.road_scene``) with gsplat on the GPU, and with the
  cpu backend (numba) on this machine's cores for the ratio;
* the parity of the two renderers on that scene (largest absolute RGB difference).

It needs CUDA and gsplat (``pip install bevgs[gpu]``) and says so, exiting with status 2,
when they are missing. The conditions (GPU, driver, versions, CPU cores) are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from _record import record

PAPER_FPS = {"predict": 26.0, "render": 2061.0}


def timed(fn, repeats: int, warmup: int, cuda: bool) -> dict:
    sync = torch.cuda.synchronize if cuda else (lambda: None)
    for _ in range(warmup):
        fn()
    sync()
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        runs.append(time.perf_counter() - t)
    med = statistics.median(runs)
    return {"median_s": med, "min_s": min(runs), "fps": 1.0 / med, "runs": repeats}


def bench_predict(repeats: int) -> dict:
    from bevgs.config import get_preset
    from bevgs.deploy.onnx_export import check_inputs
    from bevgs.model.loading import build_full_model

    cfg = get_preset("paper")
    torch.manual_seed(0)
    model = build_full_model(cfg).cuda().eval()
    x = {k: v.cuda() for k, v in check_inputs(tuple(cfg.data.input_size)).items()}

    def run(dtype=None):
        with torch.inference_mode(), torch.autocast("cuda", dtype=dtype or torch.float16, enabled=dtype is not None):
            return model(x["image"], x["K"], x["R_vert2cam"], R_l2c=x["R_l2c"])

    return {"input": list(cfg.data.input_size), "float32": timed(run, repeats, 3, True),
            "float16_autocast": timed(lambda: run(torch.float16), repeats, 3, True)}


def bench_render(repeats: int) -> dict:
    from bevgs.render import opencv_to_pixel_centre_K, rasterize
    from bevgs.render.testing import road_scene

    gaussians, cam = road_scene("paper")
    out, images = {"gaussians": len(gaussians), "width": cam.width, "height": cam.height}, {}
    for backend, device in (("gsplat", "cuda"), ("cpu", "cpu")):
        g = gaussians.to(device)
        V = torch.tensor(cam.viewmat_left(), dtype=torch.float32, device=device)
        K = torch.tensor(opencv_to_pixel_centre_K(cam.K), dtype=torch.float32, device=device)

        def forward():
            with torch.no_grad():
                return rasterize(g.means, g.quats, g.scales, g.opacities, g.sh, V, K, cam.width, cam.height,
                                 backend=backend)

        images[backend] = forward()[0].float().cpu()
        out[backend] = timed(forward, repeats if backend == "gsplat" else max(3, repeats // 10), 2, device == "cuda")
    out["gsplat_over_cpu"] = out["cpu"]["median_s"] / out["gsplat"]["median_s"]
    out["max_rgb_difference"] = float((images["gsplat"] - images["cpu"]).abs().max())
    return out


def conditions() -> dict:
    import platform

    import gsplat

    p = torch.cuda.get_device_properties(0)
    return {"gpu": p.name, "gpu_memory_gib": round(p.total_memory / 2 ** 30, 1), "cuda": torch.version.cuda,
            "torch": torch.__version__, "gsplat": getattr(gsplat, "__version__", "?"), "cpu_cores": os.cpu_count(),
            "cpu": platform.processor() or platform.machine(), "python": sys.version.split()[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=50)
    ap.add_argument("--quick", action="store_true", help="10 repeats")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("bench/gpu.py needs a CUDA GPU; none is visible here", file=sys.stderr)
        return 2
    try:
        import gsplat  # noqa: F401
    except ImportError:
        print("bench/gpu.py needs gsplat: pip install bevgs[gpu]", file=sys.stderr)
        return 2
    repeats = 10 if args.quick else args.repeats
    report = {"conditions": conditions(), "paper_reports_fps": PAPER_FPS}
    report["predict"] = bench_predict(repeats)
    p = report["predict"]
    print(f"predict (paper preset): {p['float32']['fps']:.1f} FPS float32, "
          f"{p['float16_autocast']['fps']:.1f} FPS float16 autocast (the paper: 26)", flush=True)
    report["render"] = r = bench_render(repeats)
    print(f"render (paper preset, {r['gaussians']:,} Gaussians): gsplat {r['gsplat']['fps']:.0f} FPS "
          f"(the paper: 2061), cpu backend {r['cpu']['fps']:.1f} FPS, {r['gsplat_over_cpu']:.0f}x; "
          f"largest RGB difference {r['max_rgb_difference']:.2e}", flush=True)
    text = json.dumps(report, indent=2)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    record("gpu", report)
    return 0


if __name__ == "__main__":
    sys.exit(main())

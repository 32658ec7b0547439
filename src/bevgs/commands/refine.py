"""``bevgs refine``: test-time optimisation of predicted Gaussians on their own frame."""

from __future__ import annotations

from pathlib import Path

from ._args import set_threads
from ._types import arg_float, arg_int


def register(sub):
    p = sub.add_parser(
        "refine", help="test-time optimisation of a frame's predicted Gaussians (writes PLY + PSNR curve)",
        description="Predict a frame with a full model (texture run), then optimise its Gaussians' SH (DC lr "
                    "0.05, degree 1 lr 0.001), rotations (0.001) and opacities (0.001, as logits) with the colour "
                    "loss on the current left image only. After every iteration the next frame (and the right "
                    "image) are rendered and scored with PSNR over the splatted region. Writes, per frame, "
                    "predicted.ply, refined.ply (3DGS layout), curve.json/curve.csv/curve.png, and summary.json "
                    "(mean curve over the frames, ms per iteration).")
    p.add_argument("--ckpt", help="texture run directory (checkpoints/last.pt), checkpoint file or .safetensors "
                                  "model file (default: the shipped model)")
    p.add_argument("--data", required=True, help="dataset root in the RSRD layout")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--split", default="test")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--index", type=arg_int(0), default=None, help="first frame of the split to refine (default 0)")
    sel.add_argument("--time", help="the frame with this time stamp")
    p.add_argument("--frames", type=arg_int(1), default=1, help="refine this many frames from --index on (each on its own)")
    p.add_argument("--iterations", type=arg_int(0, 100000), default=60, help="optimisation steps (default 60)")
    p.add_argument("--report-at", default="30,60,90", help="iterations whose PSNR is printed (comma separated)")
    p.add_argument("--lr-sh0", type=arg_float(0.0, 10.0), default=0.05)
    p.add_argument("--lr-sh-rest", type=arg_float(0.0, 10.0), default=0.001)
    p.add_argument("--lr-rotation", type=arg_float(0.0, 10.0), default=0.001)
    p.add_argument("--lr-opacity", type=arg_float(0.0, 10.0), default=0.001)
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--threads", type=arg_int(1, 1024), help="torch CPU threads")
    p.add_argument("--no-ply", action="store_true", help="do not write the PLY files")
    p.set_defaults(func=run)


def _curve_figure(curves: dict):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    for name, ys in curves.items():
        ax.plot(range(len(ys)), ys, label=name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("PSNR (dB), splatted region")
    ax.set_title("Test-time optimisation")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


def run(args) -> int:
    import matplotlib.pyplot as plt
    import numpy as np

    import torch
    from torch.utils.data import default_collate

    from ..data.samples import open_samples
    from ..device import move_to, resolve_device
    from ..fileio import atomic_save_figure, atomic_write_csv, atomic_write_json
    from ..infer.refine import RefineConfig, refine_sample
    from ..model import load_model
    from ..model.inputs import run_model
    from ..render import save_ply

    set_threads(args)
    device = resolve_device(args.device)
    loaded = load_model(args.ckpt, device=device, branch="texture")
    model, cfg = loaded.model, loaded.config
    ds = open_samples(args.data, cfg, args.split, "texture", with_next=True)
    if args.time is not None:
        times = [ds.base.frames[i].record["time"] for i in range(len(ds))]
        if args.time not in times:
            raise ValueError(f"no frame with time {args.time!r} in the {args.split} split")
        start = times.index(args.time)
    else:
        start = args.index or 0
    if not 0 <= start < len(ds):
        raise ValueError(f"--index {start} is outside the {args.split} split ({len(ds)} frames)")
    stop = min(len(ds), start + max(1, args.frames))
    rc = RefineConfig(iterations=args.iterations, lr_sh0=args.lr_sh0, lr_sh_rest=args.lr_sh_rest,
                      lr_rotation=args.lr_rotation, lr_opacity=args.lr_opacity, l1_weight=cfg.train.l1_weight)
    from ..data.safe_paths import rsrd_time

    out = Path(args.out)
    per_frame, curves = [], {}
    for i in range(start, stop):
        s = ds[i]
        name = str(s["time"])
        def progress(rec, name=name):
            if rec["iteration"] % 10 == 0 or rec["iteration"] == args.iterations:
                ps = "  ".join(f"{k[5:]} {v:.2f}" for k, v in rec.items() if k.startswith("psnr_"))
                print(f"{name} iteration {rec['iteration']:3d}: loss {rec['loss']:.4f}  PSNR {ps}  "
                      f"({rec['ms']:.0f} ms)", flush=True)

        res = refine_sample(model, s, rc, device=device, callback=progress)
        d = out / rsrd_time(name, "index record")  # a folder named by the frame's time: a plain name
        atomic_write_json(d / "curve.json", {"time": name, "ms_per_iteration": res.ms_per_iteration,
                                              "curve": res.curve}, indent=1)
        keys = list(res.curve[0])
        atomic_write_csv(d / "curve.csv", keys, ([r[k] for k in keys] for r in res.curve), float_format=".6g")
        views = [k[5:] for k in res.curve[0] if k.startswith("psnr_")]
        fig = _curve_figure({v: [r[f"psnr_{v}"] for r in res.curve] for v in views})
        atomic_save_figure(d / "curve.png", fig)
        plt.close(fig)
        if not args.no_ply:
            with torch.no_grad():
                o = run_model(model, move_to(default_collate([s]), device))
            save_ply(d / "predicted.ply", o["gaussians"].scene(0))
            save_ply(d / "refined.ply", res.gaussians)
        per_frame.append({"time": name, "ms_per_iteration": res.ms_per_iteration, "curve": res.curve})
        for v in views:
            curves.setdefault(v, []).append([r[f"psnr_{v}"] for r in res.curve])
        msg = "  ".join(f"{v} {res.curve[0][f'psnr_{v}']:.2f} -> {res.curve[-1][f'psnr_{v}']:.2f} dB" for v in views)
        print(f"{name}: {msg}  ({res.ms_per_iteration:.0f} ms/iteration)")
    mean = {v: np.nanmean(np.array(c), axis=0).tolist() for v, c in curves.items()}
    report_at = [0] + [int(x) for x in args.report_at.split(",") if x.strip() and int(x) <= args.iterations]
    summary = {"checkpoint": loaded.path, "split": args.split, "frames": [f["time"] for f in per_frame],
               "iterations": args.iterations, "learning_rates": {"sh0": rc.lr_sh0, "sh_rest": rc.lr_sh_rest,
                                                                 "rotation": rc.lr_rotation, "opacity": rc.lr_opacity},
               "ms_per_iteration": float(np.mean([f["ms_per_iteration"] for f in per_frame])),
               "mean_psnr_curve": mean,
               "psnr_at": {v: {str(k): mean[v][k] for k in report_at} for v in mean},
               "n_frames_per_view": {v: len(c) for v, c in curves.items()}}
    atomic_write_json(out / "summary.json", summary)  # strict JSON: a missing value is null, never NaN
    fig = _curve_figure(mean)
    atomic_save_figure(out / "curve.png", fig)
    plt.close(fig)
    for v in mean:
        print(f"mean {v} PSNR over {len(curves[v])} frames: " +
              ", ".join(f"{k} it {mean[v][k]:.2f}" for k in report_at))
    print(f"{summary['ms_per_iteration']:.0f} ms per iteration; report: {out / 'summary.json'}")
    return 0

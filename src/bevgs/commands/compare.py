"""``bevgs compare``: the geometry comparison table (BEV-GS vs the baselines), in one command.

With ``--train`` it first trains every learned model (``bevgs`` and
``roadbev``) with the same preset and budget into ``OUT/runs/<arch>``
(resuming an unfinished run, keeping a finished one), then evaluates them and
the baselines on the same split. Without ``--train`` it evaluates the runs
given by ``--run NAME=RUN_DIR``. Beside them it evaluates the parameter-free
baselines of ``--baselines`` (default: flat, car-plane, plane-fit, warp; the
plane fit is an oracle, the warp adds novel-view PSNR/SSIM; ``sweep`` adds the no-learning
plane sweep, one row per ``--sweep-sources`` set), and ``--sources`` each learned run again on the
plane those views measure (``bevgs eval --sources``). It writes ``OUT/comparison.{md,json,csv}``,
``OUT/segment_aae.png`` (all models) and each model's full report under
``OUT/eval/<name>/``.
"""

from __future__ import annotations

import json
from pathlib import Path

from ._args import OLD_TRACK_FLAG, add_budget_arguments, add_plane_argument, overrides_from_args, set_threads
from ._types import arg_int, arg_limit
from .eval import sweep_sources

LEARNED = ("bevgs", "roadbev")
LABELS = {"bevgs": "BEV-GS geometry", "roadbev": "RoadBEV-style head"}
BASELINE_NAMES = ("flat", "car-plane", "plane-fit", "warp")
#: Baselines a comparison may add beyond the default ones: the plane sweep (slower: it matches
#: the full-resolution views of its sources).
EXTRA_BASELINES = ("sweep",)
#: Baselines that read the car plane's mount (and so take ``--plane``).
MOUNTED_BASELINES = ("car-plane", "warp")


def later_suffix(later_frames: int) -> str:
    """What a row's name adds for its ``--later-frames`` (nothing for each frame alone)."""
    return f"+later{later_frames}" if later_frames else ""


def plane_suffix(plane: str) -> str:
    """What a row's name adds for its ``--plane`` (nothing for the car plane)."""
    return "" if plane == "car" else f"+{plane}"


def register(sub):
    p = sub.add_parser("compare", help="write the geometry comparison table (BEV-GS vs baselines)",
                       description=__doc__.split("\n\n", 1)[1].replace("``", "'"))
    p.add_argument("--data", required=True, help="dataset root in the RSRD layout")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--run", action="append", default=[], metavar="NAME=RUN",
                   help="a trained geometry run to include (repeatable), e.g. bevgs=runs/geo")
    p.add_argument("--train", action="store_true",
                   help="train bevgs and roadbev with the same budget into OUT/runs/ first")
    p.add_argument("--preset", choices=["cpu", "paper"], default=None,
                   help="preset for --train and the flat road (default: the runs' preset, else cpu)")
    p.add_argument("--split", default="test", help="evaluation split (default test)")
    p.add_argument("--baselines", default=",".join(BASELINE_NAMES),
                   help="comma-separated parameter-free baselines to add as rows (default: all of "
                        f"{','.join(BASELINE_NAMES)}; 'none' for none; 'sweep' adds the plane sweep)")
    p.add_argument("--sweep-sources", action="append", default=[], type=sweep_sources, metavar="SOURCES",
                   help="with the sweep baseline: the views of one sweep row, comma-separated (right, prev, next); "
                        "repeat for more rows (default: one row, right)")
    p.add_argument("--sources", action="append", default=[], type=sweep_sources, metavar="SOURCES",
                   help="every learned run also on the plane the views of SOURCES measure ('bevgs eval --ckpt RUN "
                        "--sources SOURCES'), as an extra row; repeat for more rows")
    p.add_argument("--sweep-readout", choices=["plane", "cells", "direct", "relief"],
                   help="the sweep rows' read-out and the --sources rows' (as 'bevgs eval --sweep-readout'; default: "
                        "plane for the sweep rows, direct for the --sources rows)")
    p.add_argument("--relief-head", metavar="FILE|none",
                   help="the --sources rows with --sweep-readout relief: the learned read-out of the two reliefs "
                        "(as 'bevgs eval --relief-head'; default: the shipped one)")
    p.add_argument("--later-frames", type=arg_int(1, 100), metavar="N",
                   help="the --sources rows and the sweep rows also with each frame's shape fused with up to N later "
                        "frames' of its drive ('bevgs eval --later-frames'; recorded drives), as extra rows")
    p.add_argument("--camera-height", type=arg_limit("camera_height_m"),
                   help="car-plane/warp: the rig's nominal camera height in m (default: the dataset's, else 1.1)")
    add_plane_argument(p, "the extra rows' car-plane prior", old=OLD_TRACK_FLAG,
                       extra="; but car: every run and baseline that reads the car plane's mount is also evaluated "
                             "with it ('bevgs eval --plane'), as extra rows, and with track the runs of --train are "
                             "trained with it ('bevgs train geometry --plane track')")
    p.add_argument("--eval-batch-size", type=arg_int(1, 4096), default=4)
    p.add_argument("--no-examples", action="store_true", help="skip the per-model best/median/worst figures")
    add_budget_arguments(p)
    p.set_defaults(func=run)


def _views(r) -> str:
    cells = []
    for view in ("right", "next"):
        v = r.get(view) or {}
        cells.append(f"{v['psnr']:.2f} / {v['ssim']:.3f}" if v.get("psnr") is not None else "-")
    return " | ".join(cells)


def _table(rows) -> str:
    head = "| model | AAE (cm) | RMSE (cm) | >5mm (%) | AAE / flat | mean abs bias (cm) | plane-free AAE (cm) " \
           "| relief gain / corr | rho (uncertainty, error) | right PSNR / SSIM | next PSNR / SSIM | params | epochs " \
           "| train time |\n" \
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
    flat = next((r["aae_cm"] for r in rows if r["arch"] == "flat"), None)
    lines = []
    for r in rows:
        rel = f"{100 * r['aae_cm'] / flat:.0f} %" if flat else "-"
        t = r.get("train_time_s")
        tt = f"{t / 60:.1f} min" if t else "-"
        params = f"{r['parameters'] / 1e6:.2f}M" if r.get("parameters") else "0"
        diag = " | ".join(f"{r[k]:.3f}" if r.get(k) is not None else "-"
                          for k in ("mean_abs_bias_cm", "plane_free_aae_cm"))
        diag += " | " + " / ".join(f"{r[k]:.2f}" if r.get(k) is not None else "-" for k in ("relief_gain", "relief_corr"))
        diag += f" | {r['spearman_rho']:.2f}" if r.get("spearman_rho") is not None else " | -"
        lines.append(f"| {r['label']} | {r['aae_cm']:.3f} | {r['rmse_cm']:.3f} | {r['over_5mm_pct']:.1f} | {rel} "
                     f"| {diag} | {_views(r)} | {params} | {r.get('epochs') or '-'} | {tt} |")
    return head + "\n".join(lines) + "\n"


def run(args) -> int:
    import sys

    import matplotlib.pyplot as plt
    import torch

    from ..config import apply_overrides, get_preset, load_config
    from ..device import resolve_device
    from ..eval import run_geometry_eval
    from ..eval.geometry import PLANE_LABELS
    from ..eval.report import segment_figure
    from ..fileio import atomic_save_figure, atomic_write_csv, atomic_write_text
    from ..train import train_geometry

    set_threads(args)
    if args.relief_head and args.sweep_readout != "relief":
        raise ValueError("--relief-head is the relief read-out's: give --sweep-readout relief")
    out = Path(args.out)
    device = resolve_device(args.device)
    runs: dict[str, Path] = {}
    for spec in args.run:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ValueError(f"--run wants NAME=RUN_DIR, got {spec!r}")
        runs[name] = Path(path)
    if args.train:
        for arch in LEARNED:
            run_dir = out / "runs" / arch
            cfg = load_config(run_dir) if (run_dir / "config.json").is_file() else get_preset(args.preset or "cpu")
            apply_overrides(cfg, overrides_from_args(args, "geometry"))
            print(f"== training {arch} into {run_dir}")
            train_geometry(args.data, cfg, run_dir, arch=arch, resume=True, device=str(device),
                           cache=not args.no_cache, limit=args.limit, argv=["bevgs", *sys.argv[1:]])
            runs.setdefault(arch, run_dir)
    baselines = [] if args.baselines == "none" else [b.strip() for b in args.baselines.split(",") if b.strip()]
    unknown = sorted(set(baselines) - set(BASELINE_NAMES) - set(EXTRA_BASELINES))
    if unknown:
        raise ValueError(f"unknown baselines {unknown}; expected some of {list(BASELINE_NAMES + EXTRA_BASELINES)} "
                         "or 'none'")
    if args.sweep_sources and "sweep" not in baselines:
        raise ValueError("--sweep-sources sets the rows of the sweep baseline: add 'sweep' to --baselines")
    if not runs and not baselines:
        raise ValueError("nothing to compare: give --run NAME=RUN, --train, or --baselines")
    presets = {load_config(r).preset for r in runs.values() if (Path(r) / "config.json").is_file()}
    if len(presets) > 1:
        raise ValueError(f"the runs use different presets {sorted(presets)}; compare like with like")
    preset = args.preset or (presets.pop() if presets else "cpu")

    rows = []
    planes = ["car"] + ([args.plane] if args.plane != "car" else [])
    learned = [(name, run_dir, plane) for name, run_dir in runs.items() for plane in planes
               if plane == "car" or _reads_the_mount(run_dir)]
    for name, run_dir, plane in learned:
        rep = run_geometry_eval(args.data, out / "eval" / (name + plane_suffix(plane)), ckpt=run_dir,
                                preset=preset, split=args.split, device=device, batch_size=args.eval_batch_size,
                                examples=not args.no_examples, plane=plane)
        info = {}
        if (Path(run_dir) / "run.json").is_file():
            info = json.loads((Path(run_dir) / "run.json").read_text())
        ck = torch.load(rep["checkpoint"], map_location="cpu", weights_only=True)
        rows.append({"name": name + plane_suffix(plane), "arch": rep["arch"],
                     "label": LABELS.get(name, name) + PLANE_LABELS.get(plane, ""), **_pick(rep),
                     "parameters": sum(v.numel() for k, v in ck["model"].items()
                                       if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))),
                     "epochs": rep["epoch"], "train_time_s": rep.get("train_time_s"),
                     "train_command": " ".join(info.get("command", [])) or None, "run": str(run_dir)})
    readout = {"readout": args.sweep_readout} if args.sweep_readout else None
    learned_readout = {**readout, "relief_head": args.relief_head} if args.relief_head else readout
    later = [0] + ([args.later_frames] if args.later_frames else [])
    for name, run_dir in runs.items():
        for sources, n in [(s, n) for s in args.sources for n in later]:
            row = f"{name}@{'+'.join(sources)}" + later_suffix(n)
            rep = run_geometry_eval(args.data, out / "eval" / row, ckpt=run_dir, preset=preset, split=args.split,
                                    device=device, batch_size=args.eval_batch_size, examples=not args.no_examples,
                                    sources=sources, sweep_options=learned_readout, later_frames=n)
            own = next((r for r in rows if r["name"] == name), {})
            rows.append({**_baseline_row(row, rep["arch"], rep), "parameters": own.get("parameters"),
                         "epochs": own.get("epochs"), "train_time_s": own.get("train_time_s"), "run": str(run_dir)})
    for name, plane in [(b, t) for b in baselines for t in planes if t == "car" or b in MOUNTED_BASELINES]:
        sweeps = [(s, n) for s in (args.sweep_sources or [("right",)]) for n in (later if plane == "car" else [0])]
        for sources, n in (sweeps if name == "sweep" else [(None, 0)]):
            row = name + (f"-{'+'.join(sources)}" if sources else "") + plane_suffix(plane) + later_suffix(n)
            rep = run_geometry_eval(args.data, out / "eval" / row, baseline=name,
                                    preset=preset, split=args.split, device=device, batch_size=args.eval_batch_size,
                                    examples=not args.no_examples, camera_height=args.camera_height, plane=plane,
                                    sources=sources, sweep_options=readout if name == "sweep" else None,
                                    later_frames=n)
            rows.append(_baseline_row(row, name, rep))

    n = {r["n_samples"] for r in rows}
    md = (f"Geometry on the '{args.split}' split of {args.data} (preset {preset}, "
          f"{'/'.join(str(v) for v in sorted(n))} frames), per-sample metrics averaged (docs/formulas.md).\n\n"
          + _table(rows)
          + "\nThe plane fit is an oracle (it is fitted to each frame's own GT): it says how much of an error is "
            "the road's shape rather than its plane. Novel views are scored over the splatted pixels of a model, "
            "over the road patch the warp reaches for the warp.\n")
    cmds = [f"- {r['label']}: `{r['train_command']}`" for r in rows if r.get("train_command")]
    if cmds:
        md += "\nTraining commands:\n" + "\n".join(cmds) + "\n"
    md += f"\nTable command: `bevgs {' '.join(sys.argv[1:])}`\n"
    atomic_write_text(out / "comparison.md", md)
    atomic_write_text(out / "comparison.json", json.dumps({"preset": preset, "split": args.split, "rows": rows},
                                                          indent=2) + "\n")
    atomic_write_csv(out / "comparison.csv",
                     ["name", "aae_cm", "rmse_cm", "over_5mm_pct", "n_samples", "parameters", "epochs", "train_time_s",
                      "right_psnr", "right_ssim", "next_psnr", "next_ssim"],
                     ([r["name"], r["aae_cm"], r["rmse_cm"], r["over_5mm_pct"], r["n_samples"], r["parameters"],
                       r["epochs"] or None, r["train_time_s"] or None,
                       *((r.get(v) or {}).get(k) for v in ("right", "next") for k in ("psnr", "ssim"))] for r in rows),
                     formats={"over_5mm_pct": ".4f", "train_time_s": ".1f"})
    fig = segment_figure({r["label"]: r["segment_aae_cm"] for r in rows})
    atomic_save_figure(out / "segment_aae.png", fig)
    plt.close(fig)
    print(md)
    return 0


def _baseline_row(row: str, name: str, rep: dict) -> dict:
    """The comparison row of a baseline's evaluation report."""
    return {"name": row, "arch": name, "label": rep["label"], **_pick(rep), "parameters": 0, "epochs": None,
            "train_time_s": None, "train_command": None, "run": None,
            **{v: rep[v] for v in ("right", "next") if v in rep},
            **({"sweep_seconds_per_frame": rep["sweep"]["seconds_per_frame"],
                "sweep_frames_fallback": rep["sweep"]["n_frames_fallback"]} if "sweep" in rep else {})}


def _reads_the_mount(run_dir) -> bool:
    """Whether the geometry run's model takes the mount (the car-plane prior of the bevgs head)."""
    from ..model.inputs import reads_the_mount
    from ..model import load_model

    return reads_the_mount(load_model(run_dir, branch="geometry").model)


def _pick(rep: dict) -> dict:
    """The row's metrics from an evaluation report; ``spearman_rho`` that of its uncertainty
    (with the track plane's sd, in a track row) against |error|, None for none."""
    return {**{k: rep.get(k) for k in ("aae_cm", "rmse_cm", "over_5mm_pct", "n_samples", "segment_aae_cm",
                                        "mean_abs_bias_cm", "plane_free_aae_cm", "relief_gain", "relief_corr")},
            "spearman_rho": (rep.get("uncertainty_calibration") or {}).get("spearman_rho")}

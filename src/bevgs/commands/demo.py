"""``bevgs demo [--out DIR]``: the main job on the embedded default, end to end, with a report.

Stages (each prints progress and writes under OUT):
  1. ``data/``         synthetic sequences in RSRD layout (``bevgs synth``)
  2. ``inspect/``      dataset statistics and ROI/GT check figures (``bevgs inspect``)
  3. ``eval/``         the shipped model on the test split: AAE, RMSE, >5mm, distance-wise
                       AAE, novel-view PSNR/SSIM/LPIPS (``bevgs eval``)
  4. ``eval_sources/`` the same model on the road plane the sweep over the right image (``right/``:
                       stereo) and over the previous frame (``prev/``: temporal) measures, and with
                       the stereo pair's relief read out by the relief head (``right_relief/``;
                       ``right_relief_later/``: fused with the drive's later frames),
                       geometry only (``bevgs eval --sources right``, ``--sources right
                       --sweep-readout relief`` with and without ``--later-frames 10``,
                       ``--sources prev``, no example figures)
  5. ``reconstruct/``  one test frame reconstructed (``bevgs reconstruct``)
  6. ``map/``          the test sequence fused into one road map (``bevgs map``; ``bevgs view`` shows it)
  7. ``report.md``     a short report with every figure, and mono, stereo and temporal side by side
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_text
from ._types import arg_int


def register(sub):
    p = sub.add_parser("demo", help="run the whole pipeline on synthetic data and write a report",
                       description="Generate synthetic sequences, inspect them, evaluate the shipped model "
                                   "on them with every metric, reconstruct one frame, and write a report with "
                                   "every figure (demo_out/report.md).")
    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--sequences", type=arg_int(1, 1000), default=3, help="synthetic sequences (default 3)")
    p.add_argument("--frames", type=arg_int(2, 10000), default=6, help="frames per sequence (default 6)")
    p.add_argument("--seed", type=arg_int(0, 2 ** 32 - 1), default=7, help="seed of the synthetic roads (default 7: not a training seed)")
    p.add_argument("--ckpt", help="model to run instead of the shipped one (.safetensors or a texture run)")
    p.add_argument("--video-frames", type=arg_int(1, 10000), default=24)
    p.set_defaults(func=run)


def run(args) -> int:
    run_demo(Path(args.out), args.sequences, args.frames, args.seed, args.ckpt, args.video_frames)
    return 0


STAGES = 7
#: Stage 4's evaluations: (report row, folder under ``eval_sources/``, ``--sources``,
#: ``--sweep-readout``, ``--later-frames``): the views' plane, on the stereo pair their relief
#: read out by the shipped relief head too, and that fused with the drive's later frames.
SOURCE_ROWS = (("stereo (right)", "right", ("right",), "direct", 0),
               ("stereo + relief (right, relief head)", "right_relief", ("right",), "relief", 0),
               ("recorded drive: stereo + relief + later frames", "right_relief_later", ("right",), "relief", 10),
               ("temporal (prev)", "prev", ("prev",), "direct", 0))


def _stage(k: int, text: str) -> None:
    print(f"[{k}/{STAGES}] {text}", flush=True)


def run_demo(out: Path, sequences: int = 3, frames: int = 6, seed: int = 7, ckpt: str | None = None,
             video_frames: int = 24) -> Path:
    from tqdm import tqdm

    from ..data.inspect import dataset_statistics, save_statistics, write_figures
    from ..data.synth import SynthConfig, write_dataset

    out = Path(out)
    timings = {}
    t = time.perf_counter()
    _stage(1, f"synthetic data ({sequences} sequences x {frames} frames) -> {out / 'data'}")
    cfg = SynthConfig(sequences=sequences, frames=frames, chunk=max(1, frames // 2), seed=seed, test_fraction=0.5)
    bar = tqdm(total=sequences * frames, unit="frame", desc="synth")
    write_dataset(out / "data", cfg, lambda done, total, s: (setattr(bar, "n", done), bar.refresh()))
    bar.close()
    timings["synth_s"] = time.perf_counter() - t

    t = time.perf_counter()
    _stage(2, f"dataset statistics and check figures -> {out / 'inspect'}")
    stats = dataset_statistics(out / "data")
    save_statistics(stats, out / "inspect" / "stats.json")
    figures = write_figures(out / "data", out / "inspect", "test", 1)
    timings["inspect_s"] = time.perf_counter() - t

    from ..model import shipped_model_path

    metrics = summary = by_source = None
    if ckpt is None and not shipped_model_path().is_file():
        print(f"no shipped model in this installation ({shipped_model_path()}): skipping evaluation and "
              "reconstruction; pass --ckpt MODEL to run them")
    else:
        t = time.perf_counter()
        _stage(3, f"evaluating the {'shipped model' if ckpt is None else ckpt} on the test split -> {out / 'eval'}")
        from ..eval import run_full_eval

        metrics = run_full_eval(out / "data", out / "eval", ckpt)
        timings["eval_s"] = time.perf_counter() - t

        t = time.perf_counter()
        _stage(4, f"the same model on the plane the sweep over the right image / the previous frame measures "
                  f"-> {out / 'eval_sources'}")
        by_source = _sources_eval(out / "data", out / "eval_sources", ckpt)
        timings["eval_sources_s"] = time.perf_counter() - t

        t = time.perf_counter()
        _stage(5, f"reconstructing one test frame -> {out / 'reconstruct'}")
        summary = _reconstruct_one(out / "data", out / "reconstruct", ckpt, video_frames)
        timings["reconstruct_s"] = time.perf_counter() - t

        t = time.perf_counter()
        _stage(6, f"fusing the test sequence into one road map -> {out / 'map'}")
        from .map import demo_map

        demo_map(out / "data", out / "map", ckpt)
        timings["map_s"] = time.perf_counter() - t

    _stage(7, f"report -> {out / 'report.md'}")
    report = _write_report(out, stats, figures, metrics, summary, timings, by_source)
    print(f"report: {report}")
    if metrics is not None:
        print(f"evaluation: {out / 'eval' / 'metrics.json'}")
        print(f"reconstruction: {out / 'reconstruct'} (elevation.npy, gaussians.ply, renders, fly_forward.mp4)")
    return report


def _reconstruct_one(data_root: Path, out: Path, ckpt, video_frames: int) -> dict:
    from ..data import RSRDDataset
    from ..infer.camera_file import camera_from_rsrd
    from ..infer.reconstruct import load_user_image, predict, prepare_input, write_outputs, write_summary
    from ..model import load_model

    ds = RSRDDataset(data_root, "test")
    frame = ds.frames[0]
    time_ = frame.record["time"]
    spec = camera_from_rsrd(ds.layout.calib_path(time_[:8]), frame.record)
    loaded = load_model(ckpt)
    model, cfg = loaded.model, loaded.config
    image_path = ds.layout.image_path("test", frame.sequence, time_)
    x, camera, note = prepare_input(load_user_image(image_path), spec, cfg)
    rec = predict(model, x, camera, R_l2c=spec.R_l2c)
    real = {"left": x[0].permute(1, 2, 0).numpy()}
    xr, _, _ = prepare_input(load_user_image(ds.layout.image_path("test", frame.sequence, time_, "right")), spec, cfg)
    real["right"] = xr[0].permute(1, 2, 0).numpy()
    written = write_outputs(rec, out, real, video_frames=video_frames)
    gt = ds[0]
    err = np.abs(rec.elevation - gt["ele_gt"].numpy())[gt["valid"].numpy() & np.isfinite(rec.elevation)]
    meta = {"image": str(image_path), "input": note, "model": loaded.describe(), "preset": cfg.preset,
            "camera": spec.to_dict(), "aae_cm_this_frame": float(err.mean()) if err.size else None}
    write_summary(out, rec, meta, written)
    return json.loads((out / "summary.json").read_text())


def _sources_eval(data_root: Path, out: Path, ckpt) -> dict[str, dict]:
    """Source -> ``metrics.json`` of ``bevgs eval --sources SOURCE --no-examples`` of the model
    (default the shipped one) on the test split, in ``out/SOURCE``."""
    from ..eval import run_geometry_eval
    from ..model import shipped_model_path

    model = str(shipped_model_path()) if ckpt is None else ckpt
    return {folder: run_geometry_eval(data_root, out / folder, model, sources=sources, examples=False,
                                      sweep_options=None if readout == "direct" else {"readout": readout},
                                      later_frames=later)
            for _, folder, sources, readout, later in SOURCE_ROWS}


def _fell_back(m: dict) -> str:
    """'k of n': the frames of a ``--sources`` evaluation that kept the mono prediction."""
    sw = m.get("sweep") or m.get("multiview") or {}
    k = sw.get("n_frames_fallback")
    return "n/a" if k is None else f"{k} of {m['n_samples']}"


def sources_report_lines(out: Path, metrics: dict, by_source: dict | None) -> list[str]:
    """The report's table of the model alone (mono) and on the plane of each source's sweep."""
    if not by_source:
        return []
    rel = lambda p: Path(p).relative_to(out).as_posix()  # noqa: E731
    lines = ["## Mono, stereo and temporal", "",
             "The model alone (mono, `eval/`), and its prediction less its own plane on the road plane that the "
             "sweep over the right image (stereo) or the previous frame (temporal) measures (`bevgs eval "
             "--sources right|prev`, geometry only, `eval_sources/`); on the stereo pair also with the shape "
             "about that plane, read out from the model's and the views' by the relief head (`--sweep-readout "
             "relief`), and that shape fused with the drive's later frames' (`--later-frames 10`: each frame "
             "is scored with the next frames' view of its far rows, as a recorded drive has them). The "
             "plane-free AAE is the error left once "
             "each frame's plane is right; the relief gain is the least-squares slope of the predicted relief "
             "(a map less its own plane) on the GT's over the cells whose GT relief exceeds "
             f"{metrics.get('relief_threshold_cm', 1.0):g} cm, the relief correlation their Pearson correlation. "
             "A frame no source measures (the first frame of a chunk has no previous frame) falls back to the "
             "mono prediction.", "",
             "| | AAE (cm) | plane-free AAE (cm) | relief gain | relief corr | frames that fell back |",
             "|---|---|---|---|---|---|",
             f"| mono | {_fmt(metrics.get('aae_cm'))} | {_fmt(metrics.get('plane_free_aae_cm'))} | "
             f"{_fmt(metrics.get('relief_gain'))} | {_fmt(metrics.get('relief_corr'))} | n/a |"]
    for name, folder, *_ in SOURCE_ROWS:
        m = by_source.get(folder)
        if m is None:
            continue
        lines.append(f"| [{name}]({rel(out / 'eval_sources' / folder / 'metrics.json')}) | {_fmt(m.get('aae_cm'))} | "
                     f"{_fmt(m.get('plane_free_aae_cm'))} | {_fmt(m.get('relief_gain'))} | "
                     f"{_fmt(m.get('relief_corr'))} | {_fell_back(m)} |")
    return lines + [""]


def _fmt(v, spec=".3f"):
    return "n/a" if v is None else format(v, spec)


def _map_lines(out: Path) -> list[str]:
    from .map import map_report_lines

    return map_report_lines(out)


def _write_report(out: Path, stats, figures, metrics, summary, timings,
                  by_source: dict | None = None) -> Path:
    from ..data.inspect import format_statistics

    rel = lambda p: Path(p).relative_to(out).as_posix()  # noqa: E731
    ev = out / "eval"
    lines = ["# bevgs demo report", "",
             "Synthetic roads in the RSRD layout, the shipped cpu-preset model, the paper's metrics.", "",
             "## Data", "", "```", format_statistics(stats), "```", ""]
    lines += [f"![{Path(p).stem}]({rel(p)})" for p in figures]
    if metrics is None:
        lines += ["", "No model was run: this installation has no shipped model (pass --ckpt MODEL).", "",
                  "## Timings (s)", "", "```", json.dumps({k: round(v, 1) for k, v in timings.items()}, indent=2),
                  "```", ""]
        report = out / "report.md"
        atomic_write_text(report, "\n".join(lines))
        return report
    lines += ["", f"## Geometry on the test split ({metrics['n_samples']} frames)", "",
              "| AAE (cm) | RMSE (cm) | >5mm (%) |", "|---|---|---|",
              f"| {_fmt(metrics['aae_cm'])} | {_fmt(metrics['rmse_cm'])} | {_fmt(metrics['over_5mm_pct'], '.1f')} |", "",
              "Distance-wise AAE (near -> far, 15 segments of 33 cm): "
              + ", ".join(_fmt(v, ".2f") for v in metrics["segment_aae_cm"]), ""]
    for name in ("segment_aae.png",):
        if (ev / name).is_file():
            lines.append(f"![distance-wise AAE]({rel(ev / name)})")
    lines += [""] + [f"![{p.stem}]({rel(p)})" for p in sorted((ev / "examples").glob("*.png"))]
    lines += [""] + sources_report_lines(out, metrics, by_source)
    lines += ["", "## Novel views", "", "| view | PSNR (dB) | SSIM | LPIPS |", "|---|---|---|---|"]
    reasons = set()
    for view in ("right", "next"):
        v = metrics.get(view) or {}
        if v.get("lpips") is None and v.get("lpips_unavailable"):
            reasons.add(v["lpips_unavailable"])
        lines.append(f"| {view} | {_fmt(v.get('psnr'), '.2f')} | {_fmt(v.get('ssim'))} | {_fmt(v.get('lpips'))} |")
    lines += [""] + [f"LPIPS not computed: {r}" for r in sorted(reasons)]
    rec = out / "reconstruct"
    lines += ["", "## One frame reconstructed", "",
              f"Elevation range {summary['elevation_cm']['min']:.2f} .. {summary['elevation_cm']['max']:.2f} cm; "
              f"AAE on this frame {_fmt(summary.get('aae_cm_this_frame'))} cm; prediction "
              f"{summary['timings_s']['predict_s'] * 1000:.0f} ms.", ""]
    for name, title in (("elevation.png", "elevation"), ("uncertainty.png", "uncertainty"),
                        ("surface.png", "3D surface"), ("render_right.png", "right view: real | rendered"),
                        ("render_next.png", "next frame (1 m ahead), rendered"), ("render_bev.png", "bird's-eye view"),
                        ("fly_forward.gif", "fly-forward")):
        if (rec / name).is_file():
            lines.append(f"![{title}]({rel(rec / name)})")
    lines += ["", f"Video: [{rel(rec / 'fly_forward.mp4')}]({rel(rec / 'fly_forward.mp4')}); Gaussians: "
              f"[{rel(rec / 'gaussians.ply')}]({rel(rec / 'gaussians.ply')}) (standard 3DGS PLY)", "",
              *_map_lines(out), "## Timings (s)", "", "```", json.dumps({k: round(v, 1) for k, v in timings.items()},
                                                                     indent=2), "```", ""]
    report = out / "report.md"
    atomic_write_text(report, "\n".join(lines))
    return report

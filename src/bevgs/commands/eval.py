"""``bevgs eval``: the paper's geometry metrics for a trained run or a baseline."""

from __future__ import annotations

from ._args import OLD_LANE_PITCH, OLD_TRACK_PLANE, add_plane_argument, set_threads
from ._types import arg_float, arg_int, arg_limit
from .train import image_scale


def register(sub):
    p = sub.add_parser("eval", help="evaluate a run (AAE, RMSE, >5mm, distance-wise AAE; novel-view PSNR/SSIM/LPIPS for a full model)",
                       description="Evaluate a geometry checkpoint on a split with the paper's protocol "
                                   "(per-sample metrics over valid cells, then averaged). Writes "
                                   "metrics.json, per_sample.csv, segment_aae.png and examples/ "
                                   "(best, median, worst frame) into --out.")
    p.add_argument("--data", required=True, help="dataset root in the RSRD layout")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--ckpt", help="run directory (uses checkpoints/last.pt), checkpoint file or .safetensors "
                                    "model file (default: the shipped model)")
    src.add_argument("--baseline", choices=["flat", "car-plane", "plane-fit", "warp", "sweep"],
                     help="evaluate a parameter-free baseline instead, from the dataset's own files: flat (H = 0); "
                          "car-plane (the plane the nominal camera height below the camera along the car's up axis, "
                          "from calibration + INS); plane-fit (each frame's least-squares plane of its own GT: an "
                          "oracle); warp (the car plane, plus the right and next views warped from the left image "
                          "through it); sweep (the road's height measured without learning by a plane sweep around "
                          "the car plane over the views of --sources, on the full-resolution images)")
    p.add_argument("--sources", type=sweep_sources,
                   help="sweep: the views matched against the left image, comma-separated: right (the stereo "
                        "partner), prev, next (the drive's previous / following frame, through the INS records); "
                        "default right. A frame without one falls back to "
                        "the others or the car plane, and metrics.json says which and why. A multi-view model "
                        "(--ckpt of 'bevgs train multiview'): some of the sources it takes (default all of them), "
                        "or 'none' for its mono prediction. Any other model (the shipped one without --ckpt): its "
                        "prediction less its own plane, on the plane the sweep over these sources measures "
                        "(bevgs.model.sweep_plane; geometry only)")
    p.add_argument("--novel-views", action="store_true",
                   help="with --sources and a full model: its geometry on the views' plane at the model's input "
                        "scale, and the novel views rendered from the Gaussians on that surface and scored (right, "
                        "next; beside the warp), as 'bevgs eval' scores a full model")
    p.add_argument("--sweep-cache",
                   help="multi-view model (a 'bevgs train multiview' run): keep the sweep's features of each frame "
                        "in this folder and reuse them in later evaluations of the same split (they do not depend "
                        "on the learned head)")
    p.add_argument("--sweep-window", type=sweep_windows,
                   help="sweep: ZNCC window side in 3 cm cells, odd (default 7); several comma-separated are averaged "
                        "(multi-scale)")
    p.add_argument("--sweep-step", type=arg_float(0.01, 5.0), help="sweep: height hypothesis step in cm (default 0.5, "
                                                                "the geometry head's offset bins)")
    p.add_argument("--sweep-span", type=arg_float(1.0, 40.0), help="sweep: hypotheses span this many cm around the car "
                                                               "plane (default 20)")
    p.add_argument("--pose-refinement", action="store_true",
                   help="sweep: refine the rotation of prev/next's INS relative pose from the images before the "
                        "sweep (off by default: on the synthetic drives the INS's relative attitude is the better)")
    p.add_argument("--sweep-readout", choices=["plane", "cells", "direct", "relief"],
                   help="sweep: plane (the baseline's default): the score volume's best plane; cells: each cell's "
                        "best hypothesis in a band around that plane; direct (the default of a model with --sources): "
                        "the plane aligned directly on every pixel that sees the grid, no score volume; relief: that "
                        "plane and the shape about it aligned the same way (a model's relief is then the mean of "
                        "its own and the views'; slower)")
    p.add_argument("--relief-head", metavar="FILE|none",
                   help="a model with --sources and --sweep-readout relief: the learned read-out that mixes its "
                        "relief and the views' (a 'bevgs train relief-head' file; default: the shipped one; none: "
                        "their mean, no learning)")
    p.add_argument("--later-frames", type=arg_int(0, 100), default=0, metavar="N",
                   help="recorded drives: fuse each frame's shape (its heights less its own plane) with those of up "
                        "to N later frames of its drive, which see its far rows from nearer, carried onto its grid "
                        "through the INS records, before scoring (bevgs.mapping.later; the frame keeps its own plane; "
                        "a drive's last frame has none). A geometry evaluation: with a full model, give --sources "
                        "and no --novel-views. metrics.json says which frames each took and what the frames scored "
                        "without them (later_frames). Default 0: each frame alone")
    p.add_argument("--camera-height", type=arg_limit("camera_height_m"),
                   help="car-plane/warp: the rig's nominal camera height in m (default: the dataset's synth.json, "
                        "else 1.1 as RSRD)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier result in --out (the files bevgs wrote there are removed first)")
    p.add_argument("--preset", choices=["cpu", "paper"],
                   help="with --ckpt: refuse a checkpoint of another preset; with --baseline: input size")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--batch-size", type=arg_int(1), default=4)
    p.add_argument("--threads", type=arg_int(1), help="torch CPU threads")
    p.add_argument("--limit", type=arg_int(1), help="evaluate only the first N frames")
    add_plane_argument(p, "the model's car-plane prior (or the car-plane/warp baseline)",
                       old={**OLD_LANE_PITCH, **OLD_TRACK_PLANE},
                       extra="; with the priors of the model's config (bevgs.plane; the baselines: the defaults)")
    p.add_argument("--view-scale", type=image_scale,
                   help="full model or the warp baseline: render and score the novel views at this scale of the "
                        "528 x 960 cropped frame (0.5: 264 x 480, 0.75: 396 x 720, 1: 528 x 960) instead of the "
                        "input size; PSNR and SSIM compare between models only at one size")
    p.add_argument("--no-examples", action="store_true", help="skip the best/median/worst figures")
    p.add_argument("--lpips-weights", help="full model: local copy of torchvision's AlexNet ImageNet weights for "
                                           "LPIPS (default: the torch hub cache; never downloaded)")
    p.set_defaults(func=run)


def sweep_sources(text: str) -> tuple[str, ...]:
    """``--sources`` -> source names (``bevgs.sweep.parse_sources``), an argparse error otherwise."""
    import argparse

    from ..sweep import parse_sources

    if text.strip().lower() == "none":
        return ()
    try:
        return parse_sources(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def sweep_windows(text: str) -> tuple[int, ...]:
    """``--sweep-window 3`` or ``3,7`` -> (3,) or (3, 7): odd window sides in cells."""
    import argparse

    try:
        out = tuple(int(w) for w in text.split(",") if w.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"window sides are odd whole numbers of cells, got {text!r}") from None
    if not out or any(w < 1 or w % 2 == 0 for w in out):
        raise argparse.ArgumentTypeError(f"window sides are odd whole numbers of cells (1, 3, 5, ...), got {text!r}")
    return out


def sweep_options_of(args) -> dict | None:
    """``SweepRoad`` keyword arguments from the ``--sweep-*`` options (None when none is given)."""
    opts = {}
    if args.sweep_window:
        opts["window"] = args.sweep_window
    if args.sweep_step is not None:
        opts["step_cm"] = args.sweep_step
    if args.sweep_span is not None:
        opts["span_cm"] = args.sweep_span
    if args.pose_refinement:
        opts["refine_pose"] = True
    if args.sweep_readout:
        opts["readout"] = args.sweep_readout
    if getattr(args, "relief_head", None):
        if args.sweep_readout != "relief":
            raise ValueError("--relief-head is the relief read-out's: give --sweep-readout relief")
        opts["relief_head"] = args.relief_head
    return opts or None


def run(args) -> int:
    from ..outdir import result_folder

    with result_folder(args.out, "eval", args.overwrite):
        return _evaluate(args)


def _empty_note(r: dict) -> None:
    """Say which frames had no valid GT cell (they are left out of the averages)."""
    if r.get("n_skipped_empty"):
        print(f"note: {r['n_skipped_empty']} frame(s) have no valid GT cell and are not in the averages "
              "(their rows in per_sample.csv are empty); check their point clouds")


def _sweep_note(r: dict) -> None:
    sw = r.get("sweep")
    if not sw:
        return
    print(f"  sweep over {'+'.join(sw['sources'])}: {sw['cells_measured_pct']:.1f} % of the cells measured, "
          f"{sw['seconds_per_frame']:.2f} s per frame")
    if sw["n_frames_fallback"]:
        by = ", ".join(f"{k} on {v}" for k, v in sw["fallback_by_source"].items())
        print(f"  {sw['n_frames_fallback']} frame(s) fell back ({by}); metrics.json lists them and why (sweep)")


def _multiview_note(r: dict) -> None:
    mv = r.get("multiview")
    if mv:
        print(f"  multi-view model (takes {'+'.join(mv['model_sources'])}) with {'+'.join(mv['sources']) or 'no source (mono)'}: "
              f"{mv['seconds_per_frame']:.2f} s per frame; {mv['n_frames_fallback']} frame(s) lacked a source")


def _later_note(r: dict) -> None:
    lf = r.get("later_frames")
    if lf:
        b = lf["before"]
        print(f"  later frames: up to {lf['max_frames']} per frame, taken on {lf['n_frames_with_later']} of "
              f"{r['n_samples']} frames; each frame alone: AAE {b['aae_cm']:.3f} cm, relief gain / corr "
              f"{_two(b['relief_gain'])} / {_two(b['relief_corr'])}")


def _two(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _tilt_note(r: dict) -> None:
    lp = r.get("lane_pitch")
    if lp:
        print(f"  lane pitch: usable on {lp['used']} of {lp['frames']} frames ({lp['with_two_lines']} with two lines "
              "or more), given to the car-plane prior there")
    tp = r.get("track_plane")
    if tp:
        print(f"  track plane ({tp['mode']}): other frames in reach on {tp['used']} of {tp['frames']} frames, "
              "their tilt and offset given to the car-plane prior there")


def _evaluate(args) -> int:
    from ..device import resolve_device
    from ..eval import run_full_eval, run_geometry_eval
    from ..model.checkpoint import load_checkpoint
    from ..model.loading import model_source

    set_threads(args)
    if not args.baseline and args.sources and args.ckpt is None:
        from ..model.model_file import shipped_model_path

        args.ckpt = str(shipped_model_path())  # the shipped model on the plane the sweep measures
    if args.novel_views and not args.sources:
        raise ValueError("--novel-views renders a model's geometry on the views' plane: give --sources")
    if not args.baseline and (not args.sources or args.novel_views):
        full = model_source(args.ckpt) != "checkpoint" or load_checkpoint(args.ckpt).get("branch") == "texture"
        if args.novel_views and not full:
            raise ValueError("--novel-views needs a full model (the shipped one, a model file or a texture run)")
        if full and args.later_frames and args.novel_views:
            raise ValueError("--later-frames fuses the frames' geometry after the model ran, and the novel views "
                             "are rendered from it unfused: drop --novel-views (the geometry alone is scored)")
        if full and args.later_frames:
            from ..model.model_file import shipped_model_path

            args.ckpt = args.ckpt or str(shipped_model_path())
            print("note: --later-frames scores the full model's geometry alone (no novel views)")
        elif full:  # a full model (shipped, model file, texture run): geometry + novel views
            r = run_full_eval(args.data, args.out, args.ckpt, preset=args.preset, split=args.split,
                              device=resolve_device(args.device), batch_size=args.batch_size, limit=args.limit,
                              lpips_weights=args.lpips_weights, plane=args.plane, view_scale=args.view_scale,
                              sources=args.sources if args.novel_views else None,
                              sweep_options=sweep_options_of(args))
            _sweep_note(r)
            print(f"BEV-GS ({r['texture_arch']}) on {r['split']} ({r['n_samples']} frames): AAE {r['aae_cm']:.3f} cm")
            _empty_note(r)
            _tilt_note(r)
            print("  novel views scored at {} x {}".format(*r["novel_view_size"]))
            for view in ("right", "next"):
                v = r[view]
                lp = f"{v['lpips']:.3f}" if v["lpips"] is not None else "n/a (" + v["lpips_unavailable"] + ")"
                ps = f"{v['psnr']:.2f} dB" if v["psnr"] is not None else "n/a"
                ss = f"{v['ssim']:.3f}" if v["ssim"] is not None else "n/a"
                print(f"  {view:5s} view ({v['n_samples']} frames): PSNR {ps}, SSIM {ss}, LPIPS {lp}")
            for view in ("right", "next"):
                w = r["warp"][view]
                if w["psnr"] is not None:
                    print(f"  warp baseline, {view:5s} view, same pixels ({100 * w.get('coverage', 0):.0f} % reached): "
                          f"PSNR {w['psnr']:.2f} dB, SSIM {w['ssim']:.3f}; the model over these pixels: "
                          f"PSNR {r[view]['psnr_common']:.2f} dB, SSIM {r[view]['ssim_common']:.3f}")
            print(f"report: {args.out}/metrics.json")
            return 0
    r = run_geometry_eval(args.data, args.out, ckpt=args.ckpt, baseline=args.baseline, preset=args.preset,
                          split=args.split, device=resolve_device(args.device), batch_size=args.batch_size,
                          limit=args.limit, examples=not args.no_examples, camera_height=args.camera_height,
                          plane=args.plane, view_scale=args.view_scale, sources=args.sources,
                          sweep_options=sweep_options_of(args), sweep_cache=args.sweep_cache,
                          later_frames=args.later_frames)
    print(f"{r.get('label', r['arch'])} on {r['split']} ({r['n_samples']} frames): AAE {r['aae_cm']:.3f} cm, "
          f"RMSE {r['rmse_cm']:.3f} cm, >5mm {r['over_5mm_pct']:.1f} %")
    _sweep_note(r)
    _multiview_note(r)
    _later_note(r)
    _empty_note(r)
    _tilt_note(r)
    if "novel_view_size" in r:
        print("  novel views scored at {} x {}".format(*r["novel_view_size"]))
    for view in ("right", "next"):
        if view in r:
            v = r[view]
            ps = f"{v['psnr']:.2f} dB" if v["psnr"] is not None else "n/a"
            ss = f"{v['ssim']:.3f}" if v["ssim"] is not None else "n/a"
            print(f"  {view:5s} view ({v['n_samples']} frames): PSNR {ps}, SSIM {ss}")
    print(f"report: {args.out}/metrics.json")
    return 0

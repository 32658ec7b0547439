"""``bevgs calibrate MODEL --data ROOT --out OUT``: refit the priors of the planes a model's prior
is built from (``bevgs.plane.fit``: the config's ``plane`` section) and its spread to its errors
(``bevgs.eval.spread``) on frames it was trained on, and write the model again with both."""

from __future__ import annotations

import json
from pathlib import Path

from ._args import OLD_TRACK_PLANE, add_plane_argument, set_threads
from ._types import arg_int

#: Frames read by default, spread evenly over the split.
DEFAULT_FRAMES = 480


def register(sub):
    p = sub.add_parser("calibrate", help="fit a geometry model's plane priors and uncertainty to training frames",
                       description="On frames of --split spread evenly over it, refit the priors of the planes the "
                                   "model's car-plane prior is built from (the config's plane section: the spread of "
                                   "the car plane's tilt, the track plane's sd scales and roll, the lane tilt's error "
                                   "floor; bevgs.plane.fit) against the GT, then run the model there with them and "
                                   "fit the factor that makes its uncertainty (with --plane track: its spread and "
                                   "the track plane's sd together) the rms of its errors, and write the model with "
                                   "both to --out: a checkpoint (.pt) for a run or checkpoint, a model file "
                                   "(.safetensors beside its .json) for a model file or the shipped model. Fit on "
                                   "frames the model was trained on, with the plane it will be run with.")
    p.add_argument("model", help="geometry or texture run directory, checkpoint file, .safetensors model file, "
                                 "or 'shipped'")
    p.add_argument("--data", required=True, help="dataset root in the RSRD layout (the model's training data)")
    p.add_argument("--split", default="train", help="split to read (default train)")
    p.add_argument("--frames", type=arg_int(1), default=DEFAULT_FRAMES,
                   help=f"frames to read, spread evenly over the split (default {DEFAULT_FRAMES})")
    p.add_argument("--out", required=True, help="the calibrated model: .pt (from a run or checkpoint) or "
                                                ".safetensors (from a model file)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--batch-size", type=arg_int(1), default=4)
    p.add_argument("--threads", type=arg_int(1), help="torch CPU threads")
    add_plane_argument(p, "the model's car-plane prior in the spread's fit", old=OLD_TRACK_PLANE)
    p.add_argument("--keep-plane", action="store_true",
                   help="keep the model's plane priors (its config's plane section) and fit the spread alone")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.samples import open_samples
    from ..device import resolve_device
    from ..eval.spread import calibrate_spread, spread_frames
    from ..model import load_model
    from ..model.inputs import require_mount
    from ..model.loading import model_source
    from ..plane.fit import fit_plane_config
    from ..plane.samples import plane_samples

    set_threads(args)
    ckpt = None if args.model == "shipped" else args.model
    source = model_source(ckpt)
    if source == "onnx model":
        raise ValueError(f"{args.model}: an ONNX graph is calibrated through its model: calibrate the run or "
                         "model file, then export it again")
    out = Path(args.out)
    want = ".pt" if source == "checkpoint" else ".safetensors"
    if out.suffix != want:
        raise ValueError(f"--out {out}: a {'run or checkpoint' if want == '.pt' else 'model file'} is written as "
                         f"a {want} file")
    loaded = load_model(ckpt, device=resolve_device(args.device))
    model = getattr(loaded.model, "geometry", loaded.model)  # a full model's geometry branch
    cfg = loaded.config
    if args.plane != "car":
        require_mount(model, f"--plane {args.plane}")
    dataset = open_samples(args.data, cfg, args.split, "geometry")
    plane_fit = None
    if not args.keep_plane:
        plane_fit = fit_plane_config(args.data, args.split, cfg, spread_frames(len(dataset), args.frames))
        cfg.plane = plane_fit.config
        print(_plane_note(plane_fit))
    if args.plane != "car":
        dataset = plane_samples(args.plane, dataset, args.data, args.split, cfg)
    fit = calibrate_spread(model, dataset, cfg.model.spread_scale, args.frames, resolve_device(args.device),
                           args.batch_size)
    record = {**fit.to_dict(), "data": str(args.data), "split": args.split, "plane": args.plane,
              "track_plane": {"track": "drive", "track-past": "past"}.get(args.plane), "source": loaded.path}
    plane_record = None if plane_fit is None else {**plane_fit.to_dict(), "data": str(args.data), "split": args.split}
    written = _write(loaded, source, record, out, plane_record)
    with_plane = f", with the {args.plane} plane" if args.plane != "car" else ""
    print(f"{fit.frames} frames of {args.split} ({fit.cells} cells{with_plane}): "
          f"errors rms {fit.rms_error_cm:.3f} cm, spread rms {fit.rms_spread_cm:.3f} cm, plane sd rms "
          f"{fit.rms_plane_sd_cm:.3f} cm -> spread x {fit.factor:.3f} (spread_scale {fit.spread_scale:.4f}); "
          f"rho of the uncertainty and |error| {_f(fit.rho_before)} -> {_f(fit.rho_after)}")
    for p in written:
        print(f"wrote {p}")
    return 0


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _plane_note(fit) -> str:
    """What the plane priors' refit found (``bevgs.plane.fit.PlaneFit``), in one line and one per kept field."""
    c = fit.config
    lines = [f"plane priors from {fit.frames} frames ({fit.track_frames} with the track in reach, "
             f"{fit.lane_frames} with a usable lane tilt): pitch {c.pitch_prior_cm_per_m:.3f} cm/m, track sd scale "
             f"{c.track_sd_scale:.3f} (past {c.track_sd_scale_past:.3f}), roll {c.roll_prior_cm_per_m:.3f} cm/m, "
             f"lane SE floor {c.se_floor_cm_per_m:.3f} cm/m"]
    lines += [f"  kept {name}: {why}" for name, why in fit.kept.items()]
    return "\n".join(lines)


def _write(loaded, source: str, record: dict, out: Path, plane_record: dict | None = None) -> list[Path]:
    """The model of ``loaded`` with ``spread_scale`` set and ``record`` kept as
    ``spread_calibration``, and, given ``plane_record`` (``PlaneFit.to_dict``), its config's
    ``plane`` section set and the record kept as ``plane_calibration``: its checkpoint
    copied, or its model file's weights copied beside new metadata."""
    from ..fileio import atomic_write_bytes, atomic_write_text

    out.parent.mkdir(parents=True, exist_ok=True)
    if source == "checkpoint":
        import torch

        from ..model.checkpoint import save_checkpoint

        payload = torch.load(loaded.path, map_location="cpu", weights_only=True)
        payload["config"]["model"]["spread_scale"] = record["spread_scale"]
        payload["meta"] = {**payload.get("meta", {}), "spread_calibration": record}
        if plane_record is not None:
            payload["config"]["plane"] = plane_record["config"]
            payload["meta"]["plane_calibration"] = plane_record
        save_checkpoint(out, payload)
        return [out]
    from ..model.model_file import read_model_meta

    weights = Path(loaded.path).with_suffix(".safetensors")
    meta = read_model_meta(weights)
    meta["config"]["model"]["spread_scale"] = record["spread_scale"]
    meta["spread_calibration"] = record
    if plane_record is not None:
        meta["config"]["plane"] = plane_record["config"]
        meta["plane_calibration"] = plane_record
    atomic_write_bytes(out, weights.read_bytes())
    atomic_write_text(out.with_suffix(".json"), json.dumps(meta, indent=2) + "\n")
    return [out, out.with_suffix(".json")]

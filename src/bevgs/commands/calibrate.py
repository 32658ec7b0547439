"""``bevgs calibrate MODEL --data ROOT --out OUT``: fit a geometry model's spread to its errors
on frames it was trained on (``bevgs.eval.spread``) and write the model again with it."""

from __future__ import annotations

import json
from pathlib import Path

from ._args import add_track_plane_argument, set_threads
from ._types import arg_int

#: Frames read by default, spread evenly over the split.
DEFAULT_FRAMES = 480


def register(sub):
    p = sub.add_parser("calibrate", help="fit a geometry model's uncertainty to its errors on training frames",
                       description="Run the model over frames of --split spread evenly over it, fit the factor that "
                                   "makes its uncertainty (with --track-plane: its spread and the track plane's sd "
                                   "together) the rms of its errors there, and write the model with its spread "
                                   "scaled by it to --out: a checkpoint (.pt) for a run or checkpoint, a model file "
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
    add_track_plane_argument(p, "the model")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..data.samples import open_samples
    from ..device import resolve_device
    from ..eval.spread import calibrate_spread
    from ..eval.tilt import tilted_samples
    from ..model import load_model
    from ..model.loading import model_source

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
    dataset = open_samples(args.data, cfg, args.split, "geometry")
    tilt = None if not args.track_plane else "track" if args.track_plane == "drive" else "track-past"
    if tilt:
        dataset = tilted_samples(tilt, dataset, args.data, args.split, cfg, model, "this model")
    fit = calibrate_spread(model, dataset, cfg.model.spread_scale, args.frames, resolve_device(args.device),
                           args.batch_size)
    record = {**fit.to_dict(), "data": str(args.data), "split": args.split, "track_plane": args.track_plane,
              "source": loaded.path}
    written = _write(loaded, source, record, out)
    print(f"{fit.frames} frames of {args.split} ({fit.cells} cells{', with the track plane' if tilt else ''}): "
          f"errors rms {fit.rms_error_cm:.3f} cm, spread rms {fit.rms_spread_cm:.3f} cm, plane sd rms "
          f"{fit.rms_plane_sd_cm:.3f} cm -> spread x {fit.factor:.3f} (spread_scale {fit.spread_scale:.4f}); "
          f"rho of the uncertainty and |error| {_f(fit.rho_before)} -> {_f(fit.rho_after)}")
    for p in written:
        print(f"wrote {p}")
    return 0


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _write(loaded, source: str, record: dict, out: Path) -> list[Path]:
    """The model of ``loaded`` with ``spread_scale`` set and ``record`` kept as
    ``spread_calibration``: its checkpoint copied, or its model file's weights copied
    beside new metadata."""
    from ..fileio import atomic_write_bytes, atomic_write_text

    out.parent.mkdir(parents=True, exist_ok=True)
    if source == "checkpoint":
        import torch

        from ..model.checkpoint import save_checkpoint

        payload = torch.load(loaded.path, map_location="cpu", weights_only=True)
        payload["config"]["model"]["spread_scale"] = record["spread_scale"]
        payload["meta"] = {**payload.get("meta", {}), "spread_calibration": record}
        save_checkpoint(out, payload)
        return [out]
    from ..model.model_file import read_model_meta

    weights = Path(loaded.path).with_suffix(".safetensors")
    meta = read_model_meta(weights)
    meta["config"]["model"]["spread_scale"] = record["spread_scale"]
    meta["spread_calibration"] = record
    atomic_write_bytes(out, weights.read_bytes())
    atomic_write_text(out.with_suffix(".json"), json.dumps(meta, indent=2) + "\n")
    return [out, out.with_suffix(".json")]

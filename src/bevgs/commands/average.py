"""``bevgs average CKPT CKPT ... --out OUT.pt`` (or ``bevgs average RUN --last K --out OUT.pt``):
the mean of several checkpoints' weights as one checkpoint (``bevgs.model.checkpoint.average_checkpoints``)."""

from __future__ import annotations

from pathlib import Path

from ._types import arg_int


def register(sub):
    p = sub.add_parser("average", help="average the weights of several checkpoints of one model",
                       description="Write the mean of the weights of several checkpoints of one model (e.g. the "
                                   "last epochs of a run) as one checkpoint, which eval, calibrate, export and "
                                   "--init read. It holds no optimiser state: it is not resumed. Checkpoints whose "
                                   "branch, architecture, preset, model settings or input size differ are refused.")
    p.add_argument("checkpoints", nargs="+", help="checkpoint files (RUN/checkpoints/epoch_NNN.pt), or with --last "
                                                  "one run directory")
    p.add_argument("--last", type=arg_int(2), help="average the run's K newest epoch checkpoints")
    p.add_argument("--out", required=True, help="the averaged checkpoint (.pt)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..model.checkpoint import average_checkpoints, epoch_checkpoints, save_checkpoint

    out = Path(args.out)
    if out.suffix != ".pt":
        raise ValueError(f"--out {out}: the average is a checkpoint, written as a .pt file")
    paths = [Path(p) for p in args.checkpoints]
    if args.last is not None:
        if len(paths) != 1:
            raise ValueError(f"--last K takes one run directory, got {len(paths)} paths")
        if not paths[0].is_dir():
            raise ValueError(f"--last K: {paths[0]} is not a run directory")
        found = epoch_checkpoints(paths[0])
        if len(found) < args.last:
            raise ValueError(f"{paths[0]} has {len(found)} epoch checkpoints, fewer than --last {args.last}")
        paths = found[-args.last:]
    payload = average_checkpoints(paths)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(out, payload)
    for s in payload["meta"]["averaged_from"]:
        print(f"  {s['path']}  (epoch {s['epoch']}, step {s['step']})")
    print(f"wrote {out}: the mean of {len(paths)} checkpoints' weights")
    return 0

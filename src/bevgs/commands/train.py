"""``bevgs train geometry|texture|multiview|relief-head``: train a branch of BEV-GS (multiview: the
multi-view geometry's head, ``bevgs.train.multiview``; relief-head: the learned relief read-out,
``bevgs.train.relief_head``).

In several processes: ``torchrun --nproc_per_node N -m bevgs.cli train ...``, or
``--nproc N``, which starts torchrun on this machine with the same command line
(``bevgs.train.distributed``). ``--batch-size`` is then the global batch.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ._args import (OLD_TRACK_FLAG, add_budget_arguments, add_plane_argument, add_texture_arguments,
                    overrides_from_args, set_threads, val_split)
from ._types import arg_field, arg_float, arg_int


def register(sub):
    p = sub.add_parser("train", help="train a branch of the model (geometry, texture)",
                       description="Train one branch of BEV-GS. Each run directory holds config.json, "
                                   "checkpoints/ (one per epoch, last.pt), stats/curves.json, tb/ "
                                   "(TensorBoard, when installed) and run.json.")
    branches = p.add_subparsers(dest="branch", metavar="BRANCH")
    branches.required = True
    g = branches.add_parser("geometry", help="train the geometry branch (or a baseline) on elevation maps",
                            description="Train the geometry branch: smooth-L1 on valid cells, AdamW, linear LR "
                                        "decay to lr/20, gradient clipping, checkpoint every epoch.")
    g.add_argument("--data", required=True, help="dataset root in the RSRD layout (real or 'bevgs synth')")
    g.add_argument("--preset", choices=["cpu", "paper"], help="model and training preset (default cpu; "
                                                              "with --resume: the run's)")
    g.add_argument("--out", required=True, help="run directory")
    g.add_argument("--arch", default="bevgs", choices=["bevgs", "roadbev"],
                   help="bevgs: the paper's geometry branch; roadbev: the RoadBEV-style baseline head")
    g.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    g.add_argument("--init", help="start from the weights of this run or checkpoint, or of a model file's geometry "
                                  "branch ('shipped': the shipped model's); same preset and --arch; fine-tuning: "
                                  "optimiser and LR schedule start fresh")
    g.add_argument("--val-split", default="test", help="split watched after every epoch ('none' to skip); "
                                                       "it never selects the checkpoint")
    g.add_argument("--prior", choices=["car-plane", "none"],
                   help="plane prior of the bevgs head (default car-plane: H = car plane + plane correction + "
                        "offsets, anchors around the car plane; none: the paper's exact head, scalar H_ref)")
    g.add_argument("--max-steps-per-epoch", type=arg_int(1), help="cap optimiser steps per epoch (quick runs)")
    g.add_argument("--bin-weight", type=arg_field("train", "bin_weight"),
                   help="weight of the offset bins' cross-entropy on the GT, which calibrates the uncertainty "
                        "(default: the preset's 0.1; 0: the paper's loss)")
    g.add_argument("--shape-weight", type=arg_field("train", "shape_weight"),
                   help="weight of the shape term, the smooth-L1 of the elevation error less its own plane, "
                        "which teaches the offsets the road's shape whatever the plane's error "
                        "(default: the preset's 1.0; 0: the paper's loss)")
    g.add_argument("--relief-weight", type=arg_field("train", "relief_weight"),
                   help="weigh each cell of the shape term by 1 + W x its GT relief (cm, the GT less its own "
                        "plane, counted up to 5 cm), so that potholes and humps count by their depth "
                        "(default 0: unweighted)")
    add_plane_argument(g, "each training frame's car-plane prior", planes=("car", "track"), old=OLD_TRACK_FLAG,
                       extra="; track: the mount turned by the road tilt the drive's other poses show "
                             "(bevgs.plane.track), as 'bevgs eval --plane track' gives it (the config's "
                             "train.track_plane)")
    g.add_argument("--channels", type=int,
                   help="C, the feature channels of both encoders (default: the preset's; cpu 32, paper 128)")
    g.add_argument("--image-scale", type=image_scale,
                   help="resize factor of the cropped image, in (0, 1] (default: the preset's; cpu 0.5, i.e. "
                        "264x480 inputs; 0.75: 396x720; 1: 528x960)")
    add_budget_arguments(g)
    g.add_argument("--override", action="store_true",
                   help="with --resume: accept settings other than the run's (batch size, lr, ...); the changes "
                        "are recorded in run.json")
    add_nproc_argument(g)
    g.set_defaults(func=run_geometry)
    add_multiview_parser(branches)
    add_relief_head_parser(branches)
    t = branches.add_parser(
        "texture", help="train the texture branch (geometry frozen) with the colour loss",
        description="Train the texture branch on a frozen geometry run: each step renders the predicted grid "
                    "Gaussians into the left and right images and applies 0.5 L1 + 0.5 (1 - SSIM) over the "
                    "splatted pixels. Same optimiser, LR schedule, checkpoints and resume as geometry training; "
                    "novel-view PSNR/SSIM (right image, next frame) of the validation split after every epoch.")
    add_texture_arguments(t)
    t.add_argument("--override", action="store_true",
                   help="with --resume: accept settings other than the run's (batch size, lr, ...); the changes "
                        "are recorded in run.json")
    add_nproc_argument(t)
    t.set_defaults(func=run_texture)


def _add_out_and_mono(p) -> None:
    """--out and --geometry of a head trained on a frozen mono net's cache."""
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--geometry", default="shipped",
                   help="the mono geometry net, frozen: 'shipped' (the shipped model's geometry branch) or a "
                        "geometry run or checkpoint")


def _add_resume_and_threads(p) -> None:
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.add_argument("--threads", type=arg_int(1), help="torch CPU threads")


def add_multiview_parser(branches) -> None:
    m = branches.add_parser(
        "multiview", help="train the multi-view geometry's head (frozen mono net + raw-pixel sweep) on a cache",
        description="Train the learned multi-view geometry (bevgs.model.multiview): the mono net's outputs, the "
                    "prior and the plane sweep's features over right / prev / next are computed once per training "
                    "frame and cached under OUT/cache/ (resumable), then the small fusion head alone is trained on "
                    "the cache (source dropout, smooth L1 + bin cross-entropy, AdamW); checkpoints every epoch, "
                    "best.pt by the held-out drives' AAE.")
    m.add_argument("--data", required=True, help="dataset root in the RSRD layout (its train split)")
    _add_out_and_mono(m)
    m.add_argument("--sources", default="right,prev,next",
                   help="the views the model takes, comma-separated (right, prev, next; default all three)")
    m.add_argument("--epochs", type=arg_int(1), default=30, help="epochs over the cache (default 30)")
    m.add_argument("--limit", type=arg_int(1),
                   help="cache and train on the first N frames only (taken drive by drive in rounds)")
    m.add_argument("--batch-size", type=arg_int(1), default=4, help="batch size (default 4)")
    m.add_argument("--lr", type=arg_float(0.0, 1.0, open_lo=True), default=2e-3, help="AdamW learning rate, cosine decay to lr/20 (default 2e-3)")
    m.add_argument("--drop", type=arg_float(0.0, 1.0), default=0.4,
                   help="probability each source is left out of a training sample (default 0.4)")
    m.add_argument("--val-drives", type=arg_int(0), default=2,
                   help="drives held out of training for validation and best.pt (default 2: the first two)")
    m.add_argument("--width", type=arg_int(8), default=48, help="the head's channels (default 48)")
    m.add_argument("--blocks", type=arg_int(1), default=5,
                   help="the head's residual blocks (3x3, dilations 1, 2, 4, ...; default 5)")
    m.add_argument("--patience", type=arg_int(1), help="stop after this many epochs without a better validation")
    _add_resume_and_threads(m)
    m.set_defaults(func=run_multiview)


def run_multiview(args) -> int:
    from ..train.multiview import train_multiview

    set_threads(args)
    res = train_multiview(args.data, args.out, geometry=args.geometry, sources=args.sources, epochs=args.epochs,
                          limit=args.limit, resume=args.resume, batch_size=args.batch_size, lr=args.lr,
                          drop=args.drop, val_drives=args.val_drives, patience=args.patience,
                          width=args.width, blocks=args.blocks,
                          argv=["bevgs", *sys.argv[1:]])
    best = res["best"] or {}
    print(f"trained {res['epochs']} epochs ({res['steps']} steps, {res['train_time_s']:.0f} s; cache "
          f"{res['cache_seconds']:.0f} s); best epoch {best.get('epoch')}: {Path(args.out) / 'checkpoints' / 'best.pt'}")
    return 0


def add_relief_head_parser(branches) -> None:
    r = branches.add_parser(
        "relief-head", help="train the learned relief read-out (the views' relief and the mono net's, mixed)",
        description="Train the relief head (bevgs.model.relief_head): the relief read-out without learning "
                    "(the mono net frozen, the views' plane and relief aligned on the images) is run once per "
                    "training frame and cached under OUT/cache/ (resumable), then the small BEV network alone is "
                    "trained on the cache (L1 + Laplace NLL, AdamW); the head with the best validation AAE (the "
                    "held-out drives) is OUT/relief_head.safetensors, for 'bevgs eval --sources S --sweep-readout "
                    "relief --relief-head'.")
    r.add_argument("--data", required=True, action="append",
                   help="dataset root in the RSRD layout (its train split); repeat for more datasets")
    _add_out_and_mono(r)
    r.add_argument("--sources", default="right",
                   help="the views whose relief the head learns to read, comma-separated (default right)")
    r.add_argument("--epochs", type=arg_int(1), default=30, help="epochs over the cache (default 30)")
    r.add_argument("--batch-size", type=arg_int(1), default=8, help="batch size (default 8)")
    r.add_argument("--lr", type=arg_float(0.0, 1.0, open_lo=True), default=2e-3,
                   help="AdamW learning rate, cosine decay to lr/20 (default 2e-3)")
    r.add_argument("--val-drives", type=arg_int(0), default=2,
                   help="drives held out of training for validation (default 2: the first two by name)")
    r.add_argument("--seed", type=arg_int(0), default=0, help="seed of the initialisation and the batches")
    _add_resume_and_threads(r)
    r.set_defaults(func=run_relief_head)


def run_relief_head(args) -> int:
    from ..train.relief_head import train_relief_head

    set_threads(args)
    res = train_relief_head(args.data[0], args.out, sources=args.sources, geometry=args.geometry,
                            epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, val_drives=args.val_drives,
                            seed=args.seed, resume=args.resume, extra_data=tuple(args.data[1:]),
                            argv=["bevgs", *sys.argv[1:]])
    best = res["best"] or {}
    val = best.get("val_aae_cm", float("nan"))
    print(f"trained {res['epochs_done']} epochs on {res['train_frames']} frames (cache {res['cache_seconds']:.0f} s); "
          f"best epoch {best.get('epoch')} (validation AAE {val:.4f} cm): {res['head']}")
    return 0


def image_scale(text: str) -> float:
    """argparse type of ``--image-scale``: a float in (0, 1]."""
    value = float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def add_nproc_argument(p) -> None:
    p.add_argument("--nproc", type=arg_int(1, 1024),
                   help="train in N processes on this machine (DistributedDataParallel, started through torchrun: "
                        "one per GPU on CUDA, gloo on the CPU); --batch-size is the global batch, split evenly "
                        "over them. For several machines run torchrun yourself (README)")


def torchrun_args(nproc: int, argv: list[str]):
    """torchrun's options for ``python -m bevgs.cli argv`` in ``nproc`` processes on this machine.

    ``argv`` is set after parsing: torchrun's own parser would take bevgs options for
    abbreviations of its own (``--nproc`` for ``--nproc-per-node``)."""
    from torch.distributed.run import parse_args

    args = parse_args(["--standalone", "--nproc-per-node", str(nproc), "-m", "bevgs.cli"])
    args.training_script_args = list(argv)
    return args


def start_torchrun(args) -> int:
    """Run torchrun (``torch.distributed.run``) with ``args`` here -> the exit status of the
    first process that failed (each has printed its error), else 0."""
    from torch.distributed.elastic.multiprocessing.errors import ChildFailedError
    from torch.distributed.run import run

    try:
        run(args)
    except ChildFailedError as e:
        code = e.get_first_failure()[1].exitcode
        return code if code > 0 else 1
    return 0


def launch(args) -> int | None:
    """``--nproc N``: run this command line under torchrun (its exit status), or None to
    train in this process (no ``--nproc``, N = 1, or this is one of torchrun's processes)."""
    n = getattr(args, "nproc", None)
    if n is None:
        return None
    if n < 1:
        raise ValueError(f"--nproc {n}: expected at least 1 process")
    if "LOCAL_WORLD_SIZE" in os.environ:  # started by torchrun, maybe by --nproc itself
        if int(os.environ["LOCAL_WORLD_SIZE"]) != n:
            raise ValueError(f"--nproc {n}, but torchrun started {os.environ['LOCAL_WORLD_SIZE']} processes on "
                             "this machine; under torchrun leave --nproc out")
        return None
    if n == 1:
        return None
    return start_torchrun(torchrun_args(n, sys.argv[1:]))


def geometry_config(out: Path, preset: str | None, resume: bool):
    """A geometry run's starting config: the run's own on resume, else the preset (default cpu)."""
    from ..config import get_preset, load_config

    if resume and (out / "config.json").is_file():
        cfg = load_config(out)
        if preset and preset != cfg.preset:
            raise ValueError(f"{out} was trained with preset {cfg.preset!r}, not {preset!r}")
        return cfg
    return get_preset(preset or "cpu")


def run_geometry(args) -> int:
    return _run(args, _train_geometry)


def run_texture(args) -> int:
    return _run(args, _train_texture)


def _run(args, train) -> int:
    """``train(args, device)`` in this process (one of torchrun's, in its process group), or
    the command line again under torchrun for ``--nproc``."""
    from ..train import distributed
    from ..train.resume import allow_overrides

    status = launch(args)
    if status is not None:
        return status
    set_threads(args)
    with allow_overrides(args.override), distributed.session(args.device) as device:
        res = train(args, device)
        if distributed.is_main():
            print(f"trained {res.epochs} epochs ({res.step} steps, {res.train_time_s:.0f} s); "
                  f"checkpoint: {Path(args.out) / 'checkpoints' / 'last.pt'}")
    return 0


def _train_geometry(args, device):
    from ..config import apply_overrides
    from ..train import train_geometry

    out = Path(args.out)
    cfg = apply_overrides(geometry_config(out, args.preset, args.resume), overrides_from_args(args, "geometry"))
    return train_geometry(args.data, cfg, out, arch=args.arch, resume=args.resume, device=device,
                          val_split=val_split(args), cache=not args.no_cache, limit=args.limit,
                          argv=["bevgs", *sys.argv[1:]], init=args.init,
                          max_steps_per_epoch=args.max_steps_per_epoch)


def _train_texture(args, device):
    from ..train import train_texture

    return train_texture(args.data, args.geometry, Path(args.out), texture_arch=args.arch,
                         overrides=overrides_from_args(args, "texture"), resume=args.resume, device=device,
                         val_split=val_split(args), cache=not args.no_cache, limit=args.limit,
                         val_limit=args.val_limit, max_steps_per_epoch=args.max_steps_per_epoch,
                         argv=["bevgs", *sys.argv[1:]], init=args.init)

"""``bevgs train texture``: the texture branch on a frozen geometry run (registered by ``train``)."""

from __future__ import annotations

import sys
from pathlib import Path


def add_texture_arguments(p, arch: bool = True) -> None:
    """Options shared by ``bevgs train texture`` and ``bevgs ablate``."""
    from .train import add_budget_arguments

    p.add_argument("--data", required=True, help="dataset root in the RSRD layout (real or 'bevgs synth')")
    p.add_argument("--geometry", help="trained geometry run (or checkpoint) to freeze; its config (input size, "
                                      "channels) is the texture run's starting point. Not needed with --resume")
    p.add_argument("--out", required=True, help="run directory")
    if arch:
        p.add_argument("--arch", default="bevgs", choices=["bevgs", "shared", "anchors"],
                       help="bevgs: the paper's texture branch; shared: E_g's features drive it (ablation); "
                            "anchors: no elevation guidance (ablation)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    if arch:
        p.add_argument("--init", help="start the texture branch from this texture run's weights (same preset "
                                      "and --arch; fine-tuning: optimiser and LR schedule start fresh)")
    p.add_argument("--val-split", default="test", help="split whose novel views are scored after every epoch "
                                                       "('none' to skip); it never selects the checkpoint")
    p.add_argument("--val-limit", type=int, help="score only the first N frames of the validation split")
    p.add_argument("--texture-factor", type=int, help="texture grid cells per geometry cell, per axis "
                                                      "(default: the preset's; 4 in the paper, 1 in cpu)")
    p.add_argument("--gaussian-upsample", type=int, help="Gaussian grid cells per texture cell, per axis (2)")
    p.add_argument("--gaussian-scale", type=float, help="isotropic Gaussian scale (m); default the preset's")
    p.add_argument("--texture-backbone", help="timm name of E_t (default mobilenetv3_large_100)")
    p.add_argument("--max-steps-per-epoch", type=int, help="cap optimiser steps per epoch (quick runs)")
    add_budget_arguments(p)


def overrides_from(args) -> dict:
    """The command line's config overrides, as ``train_texture`` takes them."""
    model = {"texture_factor": args.texture_factor, "gaussian_upsample": args.gaussian_upsample,
             "gaussian_scale": args.gaussian_scale, "texture_backbone": args.texture_backbone}
    if getattr(args, "no_pretrained", False):
        model["texture_pretrained"] = False
    train = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": args.lr, "seed": args.seed,
             "grad_clip": args.grad_clip, "num_workers": args.workers}
    if args.amp:
        train["amp"] = True
    for name, v in list(model.items()) + list(train.items()):
        if name in ("texture_factor", "gaussian_upsample", "epochs", "batch_size") and v is not None and v < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")
    return {"model": model, "train": train}


def register_texture(branches) -> None:
    t = branches.add_parser(
        "texture", help="train the texture branch (geometry frozen) with the colour loss",
        description="Train the texture branch on a frozen geometry run: each step renders the predicted grid "
                    "Gaussians into the left and right images and applies 0.5 L1 + 0.5 (1 - SSIM) over the "
                    "splatted pixels. Same optimiser, LR schedule, checkpoints and resume as geometry training; "
                    "novel-view PSNR/SSIM (right image, next frame) of the validation split after every epoch.")
    add_texture_arguments(t)
    t.set_defaults(func=run_texture)


def run_texture(args) -> int:
    from ..train.texture import train_texture
    from .train import set_threads

    set_threads(args)
    if getattr(args, "backbone", None):
        raise ValueError("--backbone names E_g, which is frozen here; use --texture-backbone for E_t")
    out = Path(args.out)
    res = train_texture(args.data, args.geometry, out, texture_arch=args.arch, overrides=overrides_from(args),
                        resume=args.resume, device=args.device,
                        val_split=None if args.val_split == "none" else args.val_split, cache=not args.no_cache,
                        limit=args.limit, val_limit=args.val_limit, max_steps_per_epoch=args.max_steps_per_epoch,
                        argv=["bevgs", *sys.argv[1:]], init=args.init)
    print(f"trained {res.epochs} epochs ({res.step} steps, {res.train_time_s:.0f} s); "
          f"checkpoint: {out / 'checkpoints' / 'last.pt'}")
    return 0

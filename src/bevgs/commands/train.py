"""``bevgs train BRANCH``: train a branch of BEV-GS (``geometry`` now; ``texture`` plugs in here later)."""

from __future__ import annotations

from pathlib import Path


def add_budget_arguments(p) -> None:
    """Options that override the preset's training budget (shared with ``bevgs compare``)."""
    p.add_argument("--epochs", type=int, help="epochs (default: the preset's)")
    p.add_argument("--batch-size", type=int, help="batch size (default: the preset's)")
    p.add_argument("--lr", type=float, help="maximum learning rate; decays linearly to lr/20")
    p.add_argument("--seed", type=int, help="random seed (model init and shuffling)")
    p.add_argument("--grad-clip", type=float, help="max gradient norm, 0 disables")
    p.add_argument("--amp", action="store_true", help="mixed precision (CUDA only)")
    p.add_argument("--workers", type=int, help="data-loader worker processes")
    p.add_argument("--backbone", help="timm name of the encoder E_g (default tf_efficientnet_lite0)")
    p.add_argument("--no-pretrained", action="store_true", help="random encoder weights instead of ImageNet")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--no-cache", action="store_true", help="do not keep decoded samples in memory")
    p.add_argument("--limit", type=int, help="use only the first N training frames (quick runs)")
    p.add_argument("--augment", action="store_true",
                   help="photometric augmentation of training frames (exposure, contrast, colour, gamma, "
                        "blur, noise; the same on every image of a sample)")


def apply_budget(cfg, args):
    """Copy the command-line overrides into ``cfg`` (a Config); returns it."""
    for name, field in (("epochs", "epochs"), ("batch_size", "batch_size"), ("lr", "lr"), ("seed", "seed"),
                        ("grad_clip", "grad_clip"), ("workers", "num_workers")):
        v = getattr(args, name, None)
        if v is not None:
            setattr(cfg.train, field, v)
    if getattr(args, "amp", False):
        cfg.train.amp = True
    if getattr(args, "backbone", None):
        cfg.model.geometry_backbone = args.backbone
    if getattr(args, "no_pretrained", False):
        cfg.model.pretrained = False
    if getattr(args, "augment", False):
        cfg.data.augment = True
    if cfg.train.epochs < 1 or cfg.train.batch_size < 1:
        raise ValueError("--epochs and --batch-size must be positive")
    return cfg


def set_threads(args) -> None:
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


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
    g.add_argument("--init", help="start from the weights of this run or checkpoint (same preset and --arch; "
                                  "fine-tuning: optimiser and LR schedule start fresh)")
    g.add_argument("--val-split", default="test", help="split watched after every epoch ('none' to skip); "
                                                       "it never selects the checkpoint")
    add_budget_arguments(g)
    g.set_defaults(func=run_geometry)
    from .train_texture import register_texture

    register_texture(branches)  # bevgs train texture (the texture branch, geometry frozen)


def run_geometry(args) -> int:
    import sys

    from ..config import get_preset, load_config
    from ..train.geometry import train_geometry

    set_threads(args)
    out = Path(args.out)
    if args.resume and (out / "config.json").is_file():
        cfg = load_config(out)
        if args.preset and args.preset != cfg.preset:
            raise ValueError(f"{out} was trained with preset {cfg.preset!r}, not {args.preset!r}")
    else:
        cfg = get_preset(args.preset or "cpu")
    apply_budget(cfg, args)
    res = train_geometry(args.data, cfg, out, arch=args.arch, resume=args.resume, device=args.device,
                         val_split=None if args.val_split == "none" else args.val_split,
                         cache=not args.no_cache, limit=args.limit, argv=["bevgs", *sys.argv[1:]],
                         init=args.init)
    print(f"trained {res.epochs} epochs ({res.step} steps, {res.train_time_s:.0f} s); "
          f"checkpoint: {out / 'checkpoints' / 'last.pt'}")
    return 0

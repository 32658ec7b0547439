"""Options shared by several sub-commands, and the one translation of the command
line into config overrides (``overrides_from_args``; applied by ``config.apply_overrides``)."""

from __future__ import annotations

import argparse
import sys

from ..plane import PLANES
from ._types import arg_field, arg_int

#: Most torch CPU threads ``--threads`` may ask for.
MAX_THREADS = 1024


def add_budget_arguments(p) -> None:
    """Options that override the preset's training budget (train geometry/texture, compare, ablate)."""
    p.add_argument("--epochs", type=arg_field("train", "epochs"), help="epochs (default: the preset's)")
    p.add_argument("--batch-size", type=arg_field("train", "batch_size"), help="batch size (default: the preset's)")
    p.add_argument("--lr", type=arg_field("train", "lr"), help="maximum learning rate; decays linearly to lr/20")
    p.add_argument("--seed", type=arg_field("train", "seed"), help="random seed (model init and shuffling)")
    p.add_argument("--grad-clip", type=arg_field("train", "grad_clip"), help="max gradient norm, 0 disables")
    p.add_argument("--amp", action="store_true", help="mixed precision (CUDA only)")
    p.add_argument("--workers", type=arg_field("train", "num_workers"), help="data-loader worker processes")
    p.add_argument("--backbone", help="timm name of the encoder E_g (default tf_efficientnet_lite0)")
    p.add_argument("--no-pretrained", action="store_true", help="random encoder weights instead of ImageNet")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--threads", type=arg_int(1, MAX_THREADS), help="torch CPU threads (default: torch's choice)")
    p.add_argument("--no-cache", action="store_true", help="do not keep decoded samples in memory")
    p.add_argument("--limit", type=arg_int(1), help="use only the first N training frames (quick runs)")
    p.add_argument("--augment", action="store_true",
                   help="photometric augmentation of training frames (exposure, contrast, colour, gamma, "
                        "blur, noise; the same on every image of a sample)")


def add_texture_arguments(p, arch: bool = True) -> None:
    """Options shared by ``bevgs train texture`` and ``bevgs ablate``."""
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
        p.add_argument("--init", help="start the texture branch from the weights of this texture run, or of a "
                                      "model file's texture branch ('shipped': the shipped model's); same preset "
                                      "and --arch; fine-tuning: optimiser and LR schedule start fresh")
    p.add_argument("--val-split", default="test", help="split whose novel views are scored after every epoch "
                                                       "('none' to skip); it never selects the checkpoint")
    p.add_argument("--val-limit", type=arg_int(1), help="score only the first N frames of the validation split")
    p.add_argument("--texture-factor", type=arg_field("model", "texture_factor"),
                   help="texture grid cells per geometry cell, per axis (default: the preset's; 4 in the paper, 2 in cpu)")
    p.add_argument("--gaussian-upsample", type=arg_field("model", "gaussian_upsample"),
                   help="Gaussian grid cells per texture cell, per axis (2)")
    p.add_argument("--gaussian-scale", type=arg_field("model", "gaussian_scale"),
                   help="isotropic Gaussian scale (m); default the preset's")
    p.add_argument("--antialiased", action=argparse.BooleanOptionalAction, default=None,
                   help="render with the antialiasing opacity compensation of sub-pixel Gaussians "
                        "(default: the preset's; --no-antialiased is the paper's classic rendering)")
    p.add_argument("--texture-backbone", help="timm name of E_t (default tf_efficientnet_lite0, whose ImageNet "
                                              "weights load offline; mobilenetv3_large_100 when its timm weights "
                                              "are in your cache)")
    p.add_argument("--texture-skip", choices=["colour", "none"],
                   help="colour: every Gaussian starts from the image's RGB where it projects, D_t predicts a "
                        "residual (the presets); none: the paper's exact texture branch (ablation)")
    p.add_argument("--texture-patch", type=arg_field("model", "texture_patch"),
                   help="side (px, odd) of the RGB patch the colour skip reads around every texture cell and "
                        "Gaussian, and of its learned resampling kernel (default: the preset's 3)")
    p.add_argument("--max-steps-per-epoch", type=arg_int(1), help="cap optimiser steps per epoch (quick runs)")
    add_budget_arguments(p)


#: The spellings ``--plane`` replaces, kept for one release: option -> {its value (None: the
#: option alone) -> the plane}.
OLD_LANE_PITCH = {"--lane-pitch": {None: "lanes"}}
OLD_TRACK_PLANE = {"--track-plane": {None: "track", "drive": "track", "past": "track-past"}}
OLD_TRACK_FLAG = {"--track-plane": {None: "track"}}


class _OldPlaneOption(argparse.Action):
    """An old spelling of ``--plane``: sets ``plane`` and says on stderr what to write instead."""

    def __init__(self, option_strings, dest, planes: dict, **kw):
        self.planes = planes
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        value = values if isinstance(values, str) else None
        plane = self.planes[value]
        given = option_string + (f" {value}" if value else "")
        print(f"warning: {given} is deprecated and will be removed in the next release; use --plane {plane}",
              file=sys.stderr)
        setattr(namespace, self.dest, plane)


def add_plane_argument(p, what: str, planes=tuple(PLANES), old: dict | None = None, extra: str = "") -> None:
    """``--plane`` (``bevgs.plane.PLANES``, or those of them in ``planes``; default ``car``)
    into ``args.plane``: the plane ``what`` is built from; ``extra``: more of its help. ``old``:
    the spellings it replaces that the command took (``OLD_LANE_PITCH``, ``OLD_TRACK_PLANE``,
    ``OLD_TRACK_FLAG``, merged), kept for one release: they set ``args.plane`` too and print a
    deprecation message to stderr. All are mutually exclusive."""
    unknown = [k for k in planes if k not in PLANES]
    if unknown:
        raise ValueError(f"unknown planes {unknown}; expected some of {list(PLANES)}")
    group = p.add_mutually_exclusive_group()
    told = "; ".join(f"{k}: {PLANES[k]}" for k in planes)
    group.add_argument("--plane", choices=planes, default="car",
                       help=f"the plane {what} is built from (default car) - {told}. The planes but car need a "
                            "model with the car-plane prior; the output records what each gave (lane_pitch, "
                            f"track_plane){extra}")
    for option, values in (old or {}).items():
        named = sorted(v for v in values if v is not None)
        kw = {"nargs": "?", "const": None, "choices": named, "metavar": "|".join(named)} if named else {"nargs": 0}
        instead = ", ".join(f"{option}{' ' + v if v else ''}: --plane {p}" for v, p in values.items())
        group.add_argument(option, dest="plane", action=_OldPlaneOption, planes=values, default=argparse.SUPPRESS,
                           help=f"deprecated, kept for one release ({instead})", **kw)


def overrides_from_args(args, branch: str) -> dict:
    """The config overrides the command line asks for, ``{"data"|"model"|"train": {field: value}}``
    with None for options not given (``config.apply_overrides`` skips them).

    ``branch`` is the branch being trained: ``--no-pretrained`` and ``--backbone`` name
    E_g for "geometry" and E_t's weights for "texture" (where E_g is frozen).
    """
    get = lambda name: getattr(args, name, None)  # noqa: E731  (not every command has every option)
    train = {"epochs": get("epochs"), "batch_size": get("batch_size"), "lr": get("lr"), "seed": get("seed"),
             "grad_clip": get("grad_clip"), "num_workers": get("workers"), "amp": True if get("amp") else None}
    data = {"augment": True if get("augment") else None}
    if branch == "geometry":
        model = {"geometry_backbone": get("backbone") or None, "pretrained": False if get("no_pretrained") else None,
                 "geometry_prior": get("prior"), "channels": get("channels")}
        data["image_scale"] = get("image_scale")
        train["bin_weight"] = get("bin_weight")
        train["shape_weight"] = get("shape_weight")
        train["relief_weight"] = get("relief_weight")
        train["track_plane"] = True if get("plane") == "track" else None
    elif branch == "texture":
        if get("backbone"):
            raise ValueError("--backbone names E_g, which is frozen here; use --texture-backbone for E_t")
        model = {"texture_factor": get("texture_factor"), "gaussian_upsample": get("gaussian_upsample"),
                 "gaussian_scale": get("gaussian_scale"), "texture_backbone": get("texture_backbone"),
                 "gaussian_antialiased": get("antialiased"),
                 "texture_skip": get("texture_skip"), "texture_patch": get("texture_patch"),
                 "texture_pretrained": False if get("no_pretrained") else None}
    else:
        raise ValueError(f"unknown branch {branch!r}")
    return {"data": data, "model": model, "train": train}


def val_split(args) -> str | None:
    """``--val-split``, with 'none' for no validation."""
    return None if args.val_split == "none" else args.val_split


def set_threads(args) -> None:
    """``--threads``: torch's CPU threads."""
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)


def sources_type(command: str, allowed: tuple[str, ...], why: str):
    """argparse type of a command's ``--sources``: the sweep's sources
    (``bevgs.sweep.parse_sources``) of ``allowed``; others are refused with ``why``."""
    def parse(text: str) -> tuple[str, ...]:
        from ..sweep import parse_sources

        try:
            names = parse_sources(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        others = [n for n in names if n not in allowed]
        if others:
            raise argparse.ArgumentTypeError(f"{command} takes --sources {' and '.join(allowed)}; "
                                             f"{', '.join(others)} {why}")
        return names

    return parse


#: ``bevgs map``'s ``--sources``: the stereo partner and the drive's previous frame.
map_sources = sources_type("map", ("right", "prev"), "is the frame after: a map takes each frame with the ones "
                           "before it, as the car drives (bevgs eval --sources next scores it)")


def add_readout_arguments(p, what: str) -> None:
    """``--sweep-readout`` and ``--relief-head`` of a command whose ``--sources`` put ``what`` on
    the views' geometry (``bevgs.infer.stereo``)."""
    p.add_argument("--sweep-readout", choices=["direct", "relief"], default="direct",
                   help=f"with --sources, what the views measure of {what}: direct (the default) their road "
                        "plane alone; relief that plane and the shape about it, aligned on the same pixels and "
                        "read out with the model's own shape by the relief head (as 'bevgs eval --sources right "
                        "--sweep-readout relief': 0.25 cm AAE against 0.35 on the direct plane on the "
                        "synthetic test split; about 0.7 s more a frame); summary.json says what it did")
    p.add_argument("--relief-head", metavar="FILE|none",
                   help="with --sweep-readout relief: the relief head (a 'bevgs train relief-head' file; default: "
                        "the shipped one; none: the mean of the model's shape and the views', no learning)")


def check_readout_arguments(args) -> None:
    """Refuse ``--sweep-readout relief`` without ``--sources`` and ``--relief-head`` without it
    (``infer.stereo.check_readout``)."""
    from ..infer.stereo import check_readout

    check_readout(args.sweep_readout, args.relief_head, bool(args.sources), cli=True)

"""``bevgs ablate``: the paper's texture ablations, one command each, same budget as the full model.

    bevgs ablate full                  the full model (= bevgs train texture), the reference row
    bevgs ablate shared-backbone       E_g's features drive the texture branch (paper table 4 a)
    bevgs ablate no-elevation-guidance texture features over the height anchors (paper table 4 b)
    bevgs ablate grid --texture-factor F --gaussian-upsample U   grid resolutions (appendix table)
    bevgs ablate no-colour-skip        the paper's exact texture branch (no RGB skip)
    bevgs ablate no-pretrained-encoder E_t from random weights
    bevgs ablate table EVAL_DIR ...    one Markdown table of the rows' metrics.json

Each variant trains into OUT/run (the same optimiser, schedule and budget
options as ``bevgs train texture``) and evaluates into OUT/eval with ``bevgs
eval``'s full-model report; OUT/summary.json holds the row.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ._args import add_texture_arguments, overrides_from_args, set_threads, val_split
from ._types import arg_int

VARIANTS = {
    "full": ("bevgs", "full model: separate E_t, elevation-guided query"),
    "shared-backbone": ("shared", "shared backbone: E_g's (frozen) features drive the texture branch"),
    "no-elevation-guidance": ("anchors", "without elevation guidance: features over the height anchors"),
    "grid": ("bevgs", "texture / Gaussian grid resolution (--texture-factor, --gaussian-upsample)"),
    "no-colour-skip": ("bevgs", "without the colour skip: the paper's exact texture branch"),
    "no-pretrained-encoder": ("bevgs", "E_t from random weights instead of ImageNet"),
}
#: The config each variant fixes (beyond its texture architecture).
VARIANT_MODEL = {"no-colour-skip": {"texture_skip": "none"}, "no-pretrained-encoder": {"texture_pretrained": False}}


def register(sub):
    p = sub.add_parser("ablate", help="the paper's texture ablations (train + evaluate), one command each",
                       description=__doc__.split("\n\n")[0])
    kinds = p.add_subparsers(dest="variant", metavar="VARIANT")
    kinds.required = True
    for name, (_, text) in VARIANTS.items():
        q = kinds.add_parser(name, help=text, description=f"Ablation: {text}. Trains into OUT/run, evaluates "
                                                          "into OUT/eval, writes OUT/summary.json.")
        add_texture_arguments(q, arch=False)
        q.add_argument("--eval-split", default="test", help="split of the final evaluation")
        q.add_argument("--eval-limit", type=arg_int(1), help="evaluate only the first N frames")
        q.set_defaults(func=run)
    t = kinds.add_parser("table", help="Markdown table of ablation rows (their eval directories)")
    t.add_argument("evals", nargs="+", help="eval directories (or OUT of 'bevgs ablate'), in row order")
    t.add_argument("--out", help="write the table here (default: print only)")
    t.set_defaults(func=run_table)


def run(args) -> int:
    from ..device import resolve_device
    from ..eval import run_full_eval
    from ..fileio import atomic_write_text
    from ..train import train_texture

    set_threads(args)
    arch, text = VARIANTS[args.variant]
    out = Path(args.out)
    overrides = overrides_from_args(args, "texture")
    overrides["model"].update(VARIANT_MODEL.get(args.variant, {}))
    if args.variant == "grid":
        if args.texture_factor is None and args.gaussian_upsample is None:
            raise ValueError("ablate grid needs --texture-factor and/or --gaussian-upsample")
        if args.gaussian_scale is None and args.geometry:
            # Keep the Gaussians' size in proportion to their spacing (both presets use
            # scale = 0.533 x spacing), so a coarser grid still covers the road. The
            # texture fields are the preset's (``train.texture.texture_config``).
            from ..config import get_preset
            from ..train.texture import load_geometry

            cfg = get_preset(load_geometry(args.geometry)[0].config.preset)
            f_old = cfg.model.texture_factor * cfg.model.gaussian_upsample
            f_new = (args.texture_factor or cfg.model.texture_factor) * (args.gaussian_upsample or
                                                                          cfg.model.gaussian_upsample)
            overrides["model"]["gaussian_scale"] = cfg.model.gaussian_scale * f_old / f_new
    res = train_texture(args.data, args.geometry, out / "run", texture_arch=arch, overrides=overrides,
                        resume=args.resume, device=args.device, val_split=val_split(args), cache=not args.no_cache,
                        limit=args.limit, val_limit=args.val_limit, max_steps_per_epoch=args.max_steps_per_epoch,
                        argv=["bevgs", *sys.argv[1:]])
    r = run_full_eval(args.data, out / "eval", out / "run", split=args.eval_split,
                      device=resolve_device(args.device), limit=args.eval_limit)
    row = {"variant": args.variant, "description": text, "texture_arch": arch, "texture_grid": r["texture_grid"],
           "gaussian_grid": r["gaussian_grid"], "train_time_s": res.train_time_s, "epochs": res.epochs,
           "steps": res.step, "aae_cm": r["aae_cm"], "right": r["right"], "next": r["next"],
           "warp": r.get("warp"), "texture_skip": r.get("texture_skip"),
           "texture_pretrained": r.get("texture_pretrained"), "eval": str(out / "eval")}
    atomic_write_text(out / "summary.json", json.dumps(row, indent=2) + "\n")
    print(format_table([row]))
    return 0


def _load_row(d: Path) -> dict:
    d = Path(d)
    if (d / "summary.json").is_file():
        return json.loads((d / "summary.json").read_text())
    m = json.loads((d / "metrics.json").read_text())
    return {"variant": m.get("texture_arch", d.name), "texture_grid": m.get("texture_grid"),
            "gaussian_grid": m.get("gaussian_grid"), "train_time_s": m.get("train_time_s"),
            "aae_cm": m.get("aae_cm"), "right": m["right"], "next": m["next"], "warp": m.get("warp")}


def format_table(rows) -> str:
    def f(v, nd):
        return "-" if v is None else f"{v:.{nd}f}"

    head = ("| variant | texture grid | Gaussian grid | AAE cm | right PSNR | right SSIM | right LPIPS | "
            "next PSNR | next SSIM | next LPIPS | right / next PSNR exposure-corrected | "
            "warp right / next PSNR | train s |")
    lines = [head, "|" + "---|" * 13]
    for r in rows:
        g = lambda k: "x".join(str(v) for v in (r.get(k) or [])[::-1])  # noqa: E731  (cols x rows, as the paper)
        c = lambda v: f(r[v].get("psnr_exposure_corrected"), 2)  # noqa: E731
        w = r.get("warp") or {}
        wp = lambda v: f((w.get(v) or {}).get("psnr"), 2)  # noqa: E731
        lines.append(f"| {r['variant']} | {g('texture_grid')} | {g('gaussian_grid')} | {f(r.get('aae_cm'), 3)} | "
                     f"{f(r['right']['psnr'], 2)} | {f(r['right']['ssim'], 3)} | {f(r['right']['lpips'], 3)} | "
                     f"{f(r['next']['psnr'], 2)} | {f(r['next']['ssim'], 3)} | {f(r['next']['lpips'], 3)} | "
                     f"{c('right')} / {c('next')} | {wp('right')} / {wp('next')} | "
                     f"{f(r.get('train_time_s'), 0)} |")
    return "\n".join(lines)


def run_table(args) -> int:
    from ..fileio import atomic_write_text

    text = format_table([_load_row(Path(d)) for d in args.evals]) + "\n"
    if args.out:
        atomic_write_text(args.out, text)
    print(text, end="")
    return 0

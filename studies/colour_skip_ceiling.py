"""Study: produced the colour-skip ceiling of docs/results.md (25.6 / 27.2 dB classic / antialiased, warp 37.1 dB).

How well the Gaussians can carry the input image's own colours: the colour skip alone.

Not a speed benchmark but an accuracy bound of the representation. For each variant it
builds the texture branch around the shipped geometry with its residual, kernel and
modulation at zero, so every Gaussian renders the input image's colour at its centre's
projection (``TextureNet``'s untrained start), and scores the right view and the next
frame over the splatted pixels, beside the shipped model and the warp through the car
plane (over the shipped model's pixels). Nothing is trained.

    OMP_WAIT_POLICY=passive python studies/colour_skip_ceiling.py DATA_ROOT [--split test] \
        [--limit 12] [--threads 2] [--out ceiling.json]

The variants: the cpu preset's Gaussians (7.5 mm apart, 4 mm), classic and antialiased
rendering, and Gaussians 3.75 mm apart of 2 mm, classic and antialiased.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from bevgs.data.samples import open_samples
from bevgs.data.manifest import nominal_camera_height
from bevgs.eval.full import NovelViewScorer, WarpScores
from bevgs.eval.loop import evaluate
from bevgs.model.bevgs import BEVGS
from bevgs.model.loading import load_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)

#: (Gaussians per texture cell per axis, scale m, antialiased)
VARIANTS = {
    "7.5 mm / 4 mm, classic": (2, 0.004, False),
    "7.5 mm / 4 mm, antialiased": (2, 0.004, True),
    "3.75 mm / 2 mm, classic": (4, 0.002, False),
    "3.75 mm / 2 mm, antialiased": (4, 0.002, True),
}
VIEWS = ("right", "next")


def skip_only(shipped: BEVGS, cfg, upsample: int, scale: float, antialiased: bool) -> BEVGS:
    """The shipped geometry with a texture branch that renders the image's colours only."""
    mc = copy.deepcopy(cfg.model)
    mc.gaussian_upsample, mc.gaussian_scale, mc.gaussian_antialiased = upsample, scale, antialiased
    mc.pretrained = False  # E_t's features do not reach the colours while the head is zero
    model = BEVGS(mc, cfg.data.input_size, geometry=shipped.geometry).eval()
    last = model.texture.head.conv[-1]
    torch.nn.init.zeros_(last.weight)
    torch.nn.init.zeros_(last.bias)
    return model


def score(model, dataset, root, warp: bool) -> dict:
    scorer = NovelViewScorer(None, "auto", warp=WarpScores(nominal_camera_height(root)) if warp else None)
    with torch.no_grad():
        evaluate(model, DataLoader(dataset, batch_size=2), "cpu", False, scorer)
    s = scorer.summary()
    out = {v: {"psnr": s[v]["psnr"], "ssim": s[v]["ssim"]} for v in VIEWS}
    if warp:
        w = scorer.warp.summary()
        out["warp"] = {v: {"psnr": w[v]["psnr"], "ssim": w[v]["ssim"]} for v in VIEWS}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, default=12, help="the split's first N frames")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_model(None, branch="texture", device="cpu")
    shipped, cfg = loaded.model.eval(), loaded.config
    dataset = open_samples(args.root, cfg, args.split, "texture", with_next=True, limit=args.limit)
    res = {"root": args.root, "split": args.split, "frames": len(dataset),
           "shipped": score(shipped, dataset, args.root, warp=True)}
    for name, variant in VARIANTS.items():
        res[f"colour skip alone, {name}"] = score(skip_only(shipped, cfg, *variant), dataset, args.root, warp=False)
    for name, r in res.items():
        if isinstance(r, dict):
            print(f"{name:44s}", "  ".join(f"{v} {r[v]['psnr']:.2f} dB / {r[v]['ssim']:.3f}" for v in VIEWS))
    print(f"{'warp (over the shipped model pixels)':44s}",
          "  ".join(f"{v} {res['shipped']['warp'][v]['psnr']:.2f} dB" for v in VIEWS))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    record("colour_skip_ceiling", res)


if __name__ == "__main__":
    main()

"""Study: produced the novel-view region table of docs/results.md (the rim: 4 % of the right view, 56 % of its error).

Where a model's novel-view error lies: the rim of the splatted region against its interior.

Not a speed benchmark but an account of the novel-view scores. The splatted region
(rendered alpha >= 0.5, what ``bevgs eval`` scores) has a rim along the ROI's edges
where the patch covers a pixel only in part: there the background (black) darkens the
render, whatever the Gaussians' colours. The car-plane warp is cut sharply at the ROI
and does not reach most of that rim. For each novel view this script scores, per frame
and then averaged over frames:

* the model over its splatted pixels (the paper's region; ``bevgs eval``'s ``psnr``),
* the model and the warp over the splatted pixels the warp reaches (``psnr_common``),
* the model and the warp over the fully covered ones (alpha >= ``--interior``) it reaches,

and what share of the splatted pixels, and of the model's squared error, the rim holds.

    OMP_WAIT_POLICY=passive python studies/novel_view_region.py DATA_ROOT [--ckpt RUN] \\
        [--split test] [--limit N] [--threads 2] [--out region.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from bevgs.data.samples import open_samples
from bevgs.data.manifest import nominal_camera_height
from bevgs.eval.full import novel_views_of, predict_views
from bevgs.losses import splat_mask
from bevgs.metrics.image import masked_psnr
from bevgs.model.bevgs import target_views
from bevgs.model.warp import warp_views
from bevgs.model.loading import load_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)

VIEWS = ("right", "next")


def frame_scores(rgb, warp, target, alpha, reached, interior: float) -> dict:
    """One frame and view: PSNRs per region, the rim's share of pixels and of squared error."""
    splat = splat_mask(alpha)
    common = splat & reached
    inner = common & (alpha >= interior)
    err = ((rgb - target) ** 2).mean(0)
    rim = splat & (alpha < interior)
    psnr = lambda img, m: float(masked_psnr(img[None], target[None], m[None])[0])  # noqa: E731
    return {"model": {"splatted": psnr(rgb, splat), "common": psnr(rgb, common), "interior": psnr(rgb, inner)},
            "warp": {"common": psnr(warp, common), "interior": psnr(warp, inner)},
            "rim_pixel_share": float(rim.sum() / splat.sum().clamp(min=1)),
            "rim_error_share": float(err[rim].sum() / err[splat].sum().clamp(min=1e-12))}


def mean_of(rows: list[dict]) -> dict:
    out = {}
    for key, val in rows[0].items():
        out[key] = mean_of([r[key] for r in rows]) if isinstance(val, dict) else float(np.mean([r[key] for r in rows]))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("root")
    ap.add_argument("--ckpt", help="a texture run or model file (default: the shipped model)")
    ap.add_argument("--split", default="test")
    ap.add_argument("--limit", type=int, help="the split's first N frames")
    ap.add_argument("--interior", type=float, default=0.99, help="alpha of a fully covered pixel")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    loaded = load_model(args.ckpt, branch="texture", device="cpu")
    model, cfg = loaded.model.eval(), loaded.config
    dataset = open_samples(args.root, cfg, args.split, "texture", with_next=True, limit=args.limit)
    height = nominal_camera_height(args.root)
    rows = {v: [] for v in VIEWS}
    for batch in DataLoader(dataset, batch_size=2):
        views, keep = novel_views_of(batch)
        _, rgb, alpha = predict_views(model, batch, views)
        warp, reached = warp_views(batch, views, height)
        target = target_views(batch, views).to(rgb)
        for v, view in enumerate(views):
            for b in torch.nonzero(keep[view]).flatten().tolist():
                rows[view].append(frame_scores(rgb[b, v], warp[b, v].clamp(0, 1), target[b, v], alpha[b, v],
                                               reached[b, v], args.interior))
    res = {"root": args.root, "ckpt": loaded.path, "split": args.split, "interior_alpha": args.interior,
           **{v: dict(mean_of(r), n_frames=len(r)) for v, r in rows.items() if r}}
    for view in VIEWS:
        if view not in res:
            continue
        r = res[view]
        print(f"{view} ({r['n_frames']} frames): model {r['model']['splatted']:.2f} dB over its splatted pixels; "
              f"common: model {r['model']['common']:.2f} / warp {r['warp']['common']:.2f} dB; "
              f"interior: model {r['model']['interior']:.2f} / warp {r['warp']['interior']:.2f} dB; "
              f"rim {100 * r['rim_pixel_share']:.1f} % of the pixels, {100 * r['rim_error_share']:.0f} % of the error")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=2) + "\n")
    record("novel_view_region", res)


if __name__ == "__main__":
    main()

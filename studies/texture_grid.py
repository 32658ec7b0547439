"""Study: produced the texture grid cost table of docs/results.md (what the 2x grid and the colour skip cost a step).

What the texture grid and the colour skip cost: one run, the variants side by side.

    OMP_WAIT_POLICY=passive NUMBA_NUM_THREADS=1 python studies/texture_grid.py DATA_ROOT \
        [--split test] [--batch 2] [--repeats 3] [--threads 1] [--out cost.json]

For each variant (cpu preset; the shipped geometry, frozen) it times, on the same
frames: the texture branch's forward, rendering the left+right views (forward), one
texture training step (predict, render left+right, colour loss, backward, AdamW), and
the inference of one frame + its three views (left, right, next) as ``bevgs eval`` does.
Median of ``--repeats`` after one warm-up. The variants:

* ``1x, paper branch``: the cpu preset before the colour skip (texture grid = geometry
  grid, 15 mm Gaussians of 8 mm, no skip);
* ``1x, colour skip``;
* ``2x, colour skip``: the cpu preset now (1.5 cm texture cells, Gaussians 7.5 mm / 4 mm).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torch.utils.data import default_collate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import median_seconds, record  # noqa: E402  (bench/_record.py; numba compiles in the warm-up)

VARIANTS = {
    "1x, paper branch": {"texture_factor": 1, "gaussian_scale": 0.008, "texture_skip": "none"},
    "1x, colour skip": {"texture_factor": 1, "gaussian_scale": 0.008, "texture_skip": "colour"},
    "2x, colour skip": {"texture_factor": 2, "gaussian_scale": 0.004, "texture_skip": "colour"},
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("data")
    ap.add_argument("--split", default="test")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from bevgs.config import apply_overrides, get_preset
    from bevgs.data.samples import open_samples
    from bevgs.losses import colour_loss, splat_mask
    from bevgs.model import load_model
    from bevgs.model.bevgs import BEVGS, render_views, target_views
    from bevgs.model.inputs import run_model

    geometry = load_model().model.geometry
    rows = []
    for name, fields in VARIANTS.items():
        cfg = apply_overrides(get_preset("cpu"), {"model": {**fields, "pretrained": False}})
        model = BEVGS(cfg.model, cfg.data.input_size, geometry=geometry)
        ds = open_samples(args.data, cfg, args.split, "texture", with_next=True, limit=args.batch)
        batch = default_collate([ds[i] for i in range(args.batch)])
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        with torch.no_grad():
            model.eval()
            out = run_model(model, batch)
            elev = out["elevation"]

        def texture_forward():
            with torch.no_grad():
                model.texture(batch["image"], batch["K"], batch["R_vert2cam"], elev)

        def render():
            with torch.no_grad():
                render_views(out["gaussians"], batch, ("left", "right"))

        def step():
            model.train()
            o = run_model(model, batch)
            rgb, alpha = render_views(o["gaussians"], batch, ("left", "right"))
            tgt = target_views(batch, ("left", "right"))
            loss = sum(colour_loss(rgb[:, v], tgt[:, v], splat_mask(alpha[:, v]))[0] for v in range(2))
            opt.zero_grad()
            loss.backward()
            opt.step()
            model.eval()

        one = {k: (v[:1] if torch.is_tensor(v) else v[:1]) for k, v in batch.items()}

        def infer():
            with torch.no_grad():
                o = run_model(model, one)
                render_views(o["gaussians"], one, ("left", "right", "next"))

        row = {"variant": name, **fields, "gaussians": len(out["gaussians"].means[0]),
               "texture_grid": list(model.texture.texture_grid.shape),
               "texture_params": sum(p.numel() for p in model.texture.parameters()),
               "texture_forward_s": median_seconds(texture_forward, args.repeats),
               "render_left_right_s": median_seconds(render, args.repeats),
               "train_step_s": median_seconds(step, args.repeats),
               "infer_frame_3_views_s": median_seconds(infer, args.repeats)}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print(f"\nbatch {args.batch}, {args.threads} thread(s), median of {args.repeats}")
    print("| variant | Gaussians | texture fwd (s) | render L+R (s) | train step (s) | 1 frame + 3 views (s) |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['variant']} | {r['gaussians']} | {r['texture_forward_s']:.2f} | {r['render_left_right_s']:.2f} | "
              f"{r['train_step_s']:.2f} | {r['infer_frame_3_views_s']:.2f} |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"batch": args.batch, "threads": args.threads, "repeats": args.repeats, "rows": rows}, f,
                      indent=2)
    record("texture_grid", {"batch": args.batch, "threads": args.threads, "repeats": args.repeats, "rows": rows})


if __name__ == "__main__":
    main()

"""Study: produced the masked-SSIM timing table of docs/results.md (why metrics.ssim.masked_ssim works on its mask's box).

Speed of the masked SSIM over its mask's box against over the whole frame.

``bevgs.metrics.ssim.masked_ssim`` computes SSIM over the box that holds the masked pixels, which
gives the same values (the tests hold the two together) with less work. This times it
against the whole-frame computation on the masks the evaluation scores: the road patch the
car-plane warp reaches in the right and next views of ``--data``'s first frames, at each
``--image-scale``; the novel-view metric (forward, a batch of 4) and the colour loss
(forward and backward, a batch of 2), interleaved over ``--repeats`` rounds so that the
load of the machine affects both alike. Reports the medians, their ratio, the box's share of
the frame and the largest difference of the two results.

    OMP_WAIT_POLICY=passive python studies/ssim.py --data data/f_test [--image-scale 0.5 0.75 1]
                                                 [--threads 2] [--repeats 5] [--out ssim.json]
"""

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from bevgs.config import get_preset
from bevgs.data.samples import open_samples
from bevgs.metrics import ssim
from bevgs.model.warp import warp_views

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from _record import record  # noqa: E402  (bench/_record.py)


VARIANTS = {"box": ssim.masked_ssim, "whole frame": ssim.masked_ssim_full_frame}


def views_and_masks(data: str, scale: float) -> dict:
    """{view: (the car-plane warp into it [4, 3, H, W], its real image, the pixels the warp
    reaches [4, H, W])} of the right and next views of the split's first 4 frames."""
    cfg = get_preset("cpu")
    cfg.data.image_scale = scale
    batch = next(iter(DataLoader(open_samples(data, cfg, "test", "texture", with_next=True, limit=4), batch_size=4)))
    rgb, valid = warp_views(batch, ("right", "next"))
    return {"right": (rgb[:, 0].clamp(0, 1), batch["right_image"], valid[:, 0]),
            "next": (rgb[:, 1].clamp(0, 1), batch["next_image"], valid[:, 1])}


def run(fn, pred, target, mask, backward: bool) -> tuple[float, torch.Tensor]:
    x = pred.clone().requires_grad_(backward)
    t = time.perf_counter()
    out = fn(x, target, mask[:, None].float())
    if backward:
        out.sum().backward()
        out = x.grad
    return time.perf_counter() - t, out.detach()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", required=True, help="a dataset with a test split (e.g. data/f_test)")
    ap.add_argument("--image-scale", type=float, nargs="+", default=[0.5, 0.75, 1.0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", help="write the results as JSON here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for scale in args.image_scale:
        for view, (pred, target, mask) in views_and_masks(args.data, scale).items():
            rs, cs = ssim.mask_box(mask)
            share = (rs.stop - rs.start) * (cs.stop - cs.start) / mask[0].numel()
            for what, backward, n in (("metric, forward, batch 4", False, 4),
                                      ("loss, forward + backward, batch 2", True, 2)):
                p, t, m = pred[:n], target[:n], mask[:n]
                outs = {v: run(fn, p, t, m, backward)[1] for v, fn in VARIANTS.items()}  # warm-up
                times = {v: [] for v in VARIANTS}
                for _ in range(args.repeats):
                    for v, fn in VARIANTS.items():
                        times[v].append(run(fn, p, t, m, backward)[0])
                med = {v: statistics.median(ts) for v, ts in times.items()}
                diff = float((outs["box"] - outs["whole frame"]).abs().max())
                rows.append({"image_scale": scale, "view": view, "size": list(mask.shape[-2:]), "what": what,
                             "box_share": share, **{f"{v}_ms": 1000 * s for v, s in med.items()},
                             "speed-up": med["whole frame"] / med["box"], "max_abs_diff": diff})
                print(f"{mask.shape[-2]} x {mask.shape[-1]}, {view} view (box {100 * share:.0f} % of the frame), "
                      f"{what}: box {1000 * med['box']:.0f} ms, whole frame {1000 * med['whole frame']:.0f} ms, "
                      f"x{rows[-1]['speed-up']:.2f}, max |diff| {diff:.1e}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump({"threads": args.threads, "repeats": args.repeats, "machine": platform.processor(),
                       "torch": torch.__version__, "rows": rows}, f, indent=2)
    record("ssim", {"threads": args.threads, "repeats": args.repeats, "rows": rows})


if __name__ == "__main__":
    main()

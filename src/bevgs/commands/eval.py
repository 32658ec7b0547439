"""``bevgs eval``: the paper's geometry metrics for a trained run or the flat-road baseline."""

from __future__ import annotations


def register(sub):
    p = sub.add_parser("eval", help="evaluate a geometry run (AAE, RMSE, >5mm, distance-wise AAE)",
                       description="Evaluate a geometry checkpoint on a split with the paper's protocol "
                                   "(per-sample metrics over valid cells, then averaged). Writes "
                                   "metrics.json, per_sample.csv, segment_aae.png and examples/ "
                                   "(best, median, worst frame) into --out.")
    p.add_argument("--data", required=True, help="dataset root in the RSRD layout")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", help="run directory (uses checkpoints/last.pt) or checkpoint file")
    src.add_argument("--baseline", choices=["flat"], help="evaluate the flat-road baseline (H = 0) instead")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--preset", choices=["cpu", "paper"],
                   help="with --ckpt: refuse a checkpoint of another preset; with --baseline: input size")
    p.add_argument("--split", default="test", help="split to evaluate (default test)")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--limit", type=int, help="evaluate only the first N frames")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluate import run_geometry_eval
    from ..train.trainer import resolve_device
    from .train import set_threads

    set_threads(args)
    r = run_geometry_eval(args.data, args.out, ckpt=args.ckpt, baseline=args.baseline, preset=args.preset,
                          split=args.split, device=resolve_device(args.device), batch_size=args.batch_size,
                          limit=args.limit)
    print(f"{r['arch']} on {r['split']} ({r['n_samples']} frames): AAE {r['aae_cm']:.3f} cm, "
          f"RMSE {r['rmse_cm']:.3f} cm, >5mm {r['over_5mm_pct']:.1f} %")
    print(f"report: {args.out}/metrics.json")
    return 0

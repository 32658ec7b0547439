"""``bevgs export RUN --out MODEL.safetensors``: a trained full model as a model file;
``bevgs export RUN|MODEL --format onnx --out M.onnx``: the whole predictor as an ONNX graph."""

from __future__ import annotations

import json
from pathlib import Path


def register(sub):
    p = sub.add_parser("export", help="write a trained model as a .safetensors model file or an ONNX graph",
                       description="--format safetensors (default): write the geometry + texture weights of a "
                                   "texture run as NAME.safetensors (float16) with NAME.json (config, architecture, "
                                   "metrics, commands) beside it: the format of the shipped model, loaded by every "
                                   "--ckpt. --format onnx: write the whole predictor of a run, a model file or "
                                   "'shipped' as one ONNX graph (image, K, R_vert2cam[, R_l2c, prior_offset_cm] "
                                   "-> elevation, uncertainty[, sh]) with its config inside, checked against PyTorch on "
                                   "onnxruntime; 'bevgs reconstruct --ckpt M.onnx' runs it.")
    p.add_argument("run", help="texture run directory or checkpoint file (--format onnx: also a geometry run, "
                               "a .safetensors model file, or 'shipped')")
    p.add_argument("--out", required=True, help="output path: .safetensors, or .onnx with --format onnx")
    p.add_argument("--format", choices=["safetensors", "onnx"], default="safetensors",
                   help="safetensors (default): a bevgs model file; onnx: the predictor for onnxruntime")
    p.add_argument("--opset", type=int, default=None, help="--format onnx: the ONNX opset (default 17; 16-20)")
    p.add_argument("--geometry", help="geometry run whose weights replace the texture run's frozen geometry "
                                      "(recorded in the metadata)")
    p.add_argument("--name", help="model name recorded in the metadata")
    p.add_argument("--metrics", nargs="*", default=[], help="metrics.json files to record (e.g. from bevgs eval)")
    p.add_argument("--commands", help="text file with the commands that trained the model, to record")
    p.add_argument("--no-reference", action="store_true",
                   help="skip recording the metrics on the fixed reference set (what the tests check)")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.format == "onnx":
        return _export_onnx(args)
    if args.opset is not None:
        raise ValueError("--opset is for --format onnx")
    from ..model import export_model, load_model

    loaded = load_model(args.run, branch="texture")
    model, cfg = loaded.model, loaded.config
    meta = {"name": args.name or Path(args.out).stem, "source_run": str(args.run),
            "train_meta": {k: v for k, v in loaded.meta.items() if isinstance(v, (str, int, float, bool))}}
    if args.geometry:
        geo = load_model(args.geometry, branch="geometry")
        if geo.config.preset != cfg.preset:
            raise ValueError(f"{args.geometry} is a '{geo.config.preset}' run, the texture run is '{cfg.preset}'")
        model.geometry.load_state_dict(geo.model.state_dict())
        meta["geometry_run"] = str(args.geometry)
        meta["geometry_checkpoint"] = str(geo.path)
        meta["note"] = ("geometry weights from geometry_run; the texture branch was trained on the frozen "
                        "geometry recorded in train_meta")
    metrics = {}
    for path in args.metrics:
        metrics[Path(path).parent.name] = json.loads(Path(path).read_text())
    if metrics:
        meta["metrics"] = metrics
    if args.commands:
        meta["commands"] = Path(args.commands).read_text().strip().splitlines()
    path = export_model(model, cfg, args.out, meta)
    if not args.no_reference:
        import tempfile

        from ..eval.reference import reference_metrics

        exported = load_model(path)  # measure the float16 weights as shipped
        with tempfile.TemporaryDirectory() as tmp:
            meta["reference"] = reference_metrics(exported.model, exported.config, tmp)
        path = export_model(model, cfg, args.out, meta)
        print(f"reference set: {meta['reference']}")
    size = path.stat().st_size / 1e6
    print(f"wrote {path} ({size:.1f} MB) and {path.with_suffix('.json')}")
    return 0


def _export_onnx(args) -> int:
    from ..deploy.onnx_export import DEFAULT_OPSET, export_onnx
    from ..model import load_model

    for flag in ("geometry", "name", "commands"):
        if getattr(args, flag):
            raise ValueError(f"--{flag} is for --format safetensors")
    loaded = load_model(None if args.run == "shipped" else args.run)
    source = {**loaded.describe(), "branch": loaded.branch, "arch": loaded.arch, "preset": loaded.config.preset}
    meta = export_onnx(loaded.model, loaded.config, args.out, args.opset or DEFAULT_OPSET, source=source)
    size = Path(args.out).stat().st_size / 1e6
    diffs = ", ".join(f"{k} {v:.2e}" for k, v in meta["parity"].items())
    print(f"wrote {args.out} ({size:.1f} MB, opset {meta['opset']}, inputs {meta['inputs']}, outputs {meta['outputs']})")
    print(f"onnxruntime against PyTorch, largest differences: {diffs}")
    return 0

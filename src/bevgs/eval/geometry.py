"""Evaluation of geometry models with the paper's protocol (docs/formulas.md, "Metrics").

``run_geometry_eval`` is what ``bevgs eval`` calls for a geometry run or the flat
road. It writes into ``DIR`` the report of ``bevgs.eval.report`` (``metrics.json``,
``per_sample.csv``, ``segment_aae.png``, ``examples/``) and ``config.json``, the
config the model was trained with (the preset, for the flat road).
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import DataLoader

from ..config import get_preset
from ..data.samples import open_samples
from ..model import build_geometry_model, load_model
from .loop import evaluate
from .report import write_geometry_report


def run_geometry_eval(data_root, out, ckpt=None, baseline: str | None = None, preset: str | None = None,
                      split: str = "test", device: str = "cpu", batch_size: int = 4, progress: bool = True,
                      limit: int | None = None, examples: bool = True) -> dict:
    """Evaluate a trained geometry run/checkpoint (``ckpt``) or a parameter-free baseline
    (``baseline='flat'``, at ``preset``) on ``split`` and write the report to ``out``."""
    if (ckpt is None) == (baseline is None):
        raise ValueError("give exactly one of --ckpt RUN_OR_FILE or --baseline flat")
    if ckpt is not None:
        loaded = load_model(ckpt, expected_preset=preset, device=device, branch="geometry")
        model, cfg = loaded.model, loaded.config
        meta = {"checkpoint": loaded.path, "arch": loaded.arch, "epoch": loaded.epoch, "step": loaded.step,
                "train_time_s": loaded.train_time_s}
    else:
        if baseline != "flat":
            raise ValueError(f"unknown baseline {baseline!r}: only 'flat' needs no training "
                             "(train the RoadBEV-style one with 'bevgs train geometry --arch roadbev')")
        cfg = get_preset(preset or "cpu")
        model = build_geometry_model("flat", cfg.model, cfg.data.input_size).to(device).eval()
        meta = {"checkpoint": None, "arch": "flat"}
    dataset = open_samples(data_root, cfg, split, "geometry", limit=limit)
    pred = evaluate(model, DataLoader(dataset, batch_size=batch_size, shuffle=False), device, progress)
    cfg.save(Path(out) / "config.json")
    meta.update({"preset": cfg.preset, "split": split, "data_root": str(data_root)})
    return write_geometry_report(out, pred, dataset, meta, label=meta["arch"], examples=examples)

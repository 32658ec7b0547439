"""Evaluation of geometry models with the paper's protocol (docs/formulas.md, "Metrics").

``run_geometry_eval`` is what ``bevgs eval`` calls for a geometry run or a
parameter-free baseline (``bevgs.model.baselines``: flat, car-plane, the
plane-fit oracle; and ``warp``, the car plane with its warped novel views). It writes into ``DIR`` the report of ``bevgs.eval.report`` (``metrics.json``,
``per_sample.csv``, ``segment_aae.png``, ``examples/``) and ``config.json``, the
config the model was trained with (the preset, for a baseline).
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import DataLoader

from ..config import get_preset
from ..data.samples import open_samples
from ..data.synth import nominal_camera_height
from ..model import load_model
from ..model.baselines import BASELINES, CarPlaneRoad
from .full import NOVEL_VIEWS, WarpScorer
from .loop import evaluate
from .report import write_geometry_report
from .tilt import TILT_SOURCES, tilted_samples

#: What a baseline's label says of the tilt it was given.
TILT_LABELS = {"lanes": ", turned by its lane markings", "track": ", moved by the drive's other poses",
               "track-past": ", moved by the drive's earlier poses"}


def run_geometry_eval(data_root, out, ckpt=None, baseline: str | None = None, preset: str | None = None,
                      split: str = "test", device: str = "cpu", batch_size: int = 4, progress: bool = True,
                      limit: int | None = None, examples: bool = True, camera_height: float | None = None,
                      tilt: str | None = None, view_scale: float | None = None) -> dict:
    """Evaluate a trained geometry run/checkpoint (``ckpt``) or a parameter-free baseline
    (``baseline``: a name of ``BASELINES``, or ``warp``: the car plane's geometry and
    its warp's novel views; at ``preset``) on ``split`` and write the report to ``out``.
    ``camera_height``: the nominal height of the car-plane baselines (default: the
    dataset's, ``nominal_camera_height``). ``tilt``: give the model (or a baseline that
    reads the mount) each frame's tilt from the lane markings (``lanes``, ``bevgs.eval.lane``)
    or the drive's other poses (``track``; ``track-past``: the earlier ones alone;
    ``bevgs.eval.track``). ``view_scale``: the warp's novel views at that image scale of the
    cropped frame instead of the preset's input size (the warp baseline alone: the other
    rows have no views)."""
    if (ckpt is None) == (baseline is None):
        raise ValueError("give exactly one of --ckpt RUN_OR_FILE or --baseline NAME")
    if view_scale is not None and baseline != "warp":
        raise ValueError(f"--view-scale sets the size the novel views are scored at: it applies to a full model or "
                         f"the warp baseline, not to {'a geometry checkpoint' if ckpt else repr(baseline)}")
    scorer = None
    if ckpt is not None:
        loaded = load_model(ckpt, expected_preset=preset, device=device, branch="geometry")
        model, cfg = loaded.model, loaded.config
        meta = {"checkpoint": loaded.path, "arch": loaded.arch, "epoch": loaded.epoch, "step": loaded.step,
                "train_time_s": loaded.train_time_s}
    else:
        model, meta, scorer = _baseline(baseline, data_root, camera_height)
        cfg = get_preset(preset or "cpu")
        if view_scale is not None:
            cfg.data.image_scale = view_scale
        model = model.to(device).eval()
    dataset = open_samples(data_root, cfg, split, "texture" if scorer else "geometry", with_next=scorer is not None,
                           limit=limit)
    if tilt:
        dataset = tilted_samples(tilt, dataset, data_root, split, cfg, model,
                                 f"the {baseline!r} baseline" if baseline else "this model", camera_height)
    pred = evaluate(model, DataLoader(dataset, batch_size=batch_size, shuffle=False), device, progress, scorer)
    cfg.save(Path(out) / "config.json")
    meta.update({"preset": cfg.preset, "split": split, "data_root": str(data_root)})
    if tilt:
        meta[TILT_SOURCES[tilt]] = dataset.summary()
        if baseline is not None:
            meta["label"] += TILT_LABELS[tilt]
    if scorer is not None:
        meta.update({k: v for k, v in scorer.warp.summary().items() if k in NOVEL_VIEWS},
                    novel_view_region="the road patch (ROI) the warp reaches in each view",
                    novel_view_size=list(cfg.data.input_size))
    return write_geometry_report(out, pred, dataset, meta, label=meta.get("label", meta["arch"]),
                                 examples=examples)


def _baseline(name: str, data_root, camera_height: float | None):
    """(model, report meta, novel-view scorer or None) of a parameter-free baseline."""
    if name not in BASELINES and name != "warp":
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted([*BASELINES, 'warp'])} "
                         "(train the RoadBEV-style one with 'bevgs train geometry --arch roadbev')")
    height = nominal_camera_height(data_root) if camera_height is None else float(camera_height)
    if name in ("car-plane", "warp"):
        model = CarPlaneRoad(height=height)
    else:
        model = BASELINES[name][0]()
    label = "car-plane warp (no learning)" if name == "warp" else BASELINES[name][1]
    meta = {"checkpoint": None, "arch": name, "label": label, "oracle": name == "plane-fit"}
    if name in ("car-plane", "warp"):
        meta["camera_height_m"] = height
    return model, meta, WarpScorer(height) if name == "warp" else None

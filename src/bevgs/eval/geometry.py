"""Evaluation of geometry models with the paper's protocol (docs/formulas.md, "Metrics").

``run_geometry_eval`` is what ``bevgs eval`` calls for a geometry run or a
parameter-free baseline (``bevgs.model.baselines``: flat, car-plane, the
plane-fit oracle; ``warp``, the car plane with its warped novel views; and ``sweep``,
the plane sweep over other views of the road, ``SweepRoad``). It writes into ``DIR`` the
report of ``bevgs.eval.report`` (``metrics.json``, ``per_sample.csv``, ``segment_aae.png``,
``examples/``) and ``config.json``, the config the model was trained with (the preset, for
a baseline). The sweep reads the cropped frames at full resolution and the views its
``sources`` name; ``metrics.json`` says under ``sweep`` how it was set, its time per frame,
and, frame by frame, which sources it used and why a frame fell back.
"""

from __future__ import annotations

import dataclasses
from functools import partial
from pathlib import Path
from time import perf_counter

from torch.utils.data import DataLoader

from ..config import get_preset
from ..data.rsrd import RSRDDataset
from ..data.samples import TEXTURE_KEYS, Samples, open_samples
from ..data.manifest import nominal_camera_height
from ..model import load_model
from ..model.baselines import BASELINES, CarPlaneRoad, SweepRoad
from ..model.inputs import require_mount
from ..plane import PLANE_RECORDS, check_plane
from ..plane.samples import plane_samples
from .full import NOVEL_VIEWS, WarpScorer
from .loop import evaluate
from .report import write_geometry_report
#: What a baseline's label says of the plane it was given.
PLANE_LABELS = {"lanes": ", turned by its lane markings", "track": ", moved by the drive's other poses",
               "track-past": ", moved by the drive's earlier poses"}


def run_geometry_eval(data_root, out, ckpt=None, baseline: str | None = None, preset: str | None = None,
                      split: str = "test", device: str = "cpu", batch_size: int = 4, progress: bool = True,
                      limit: int | None = None, examples: bool = True, camera_height: float | None = None,
                      plane: str = "car", view_scale: float | None = None, sources=None,
                      sweep_options: dict | None = None, sweep_cache=None, later_frames: int = 0) -> dict:
    """Evaluate a trained geometry run/checkpoint (``ckpt``) or a parameter-free baseline
    (``baseline``: a name of ``BASELINES``, or ``warp``: the car plane's geometry and
    its warp's novel views; at ``preset``) on ``split`` and write the report to ``out``.
    ``camera_height``: the nominal height of the car-plane baselines (default: the
    dataset's, ``nominal_camera_height``). ``plane`` (``bevgs.plane.PLANES``): give the model
    (or a baseline that reads the mount) the car plane, or each frame's tilt from the lane
    markings (``lanes``, ``bevgs.plane.lane_samples``) or the drive's other poses (``track``;
    ``track-past``: the earlier ones alone; ``bevgs.plane.track_samples``), with the priors
    of the model's config (a baseline: the defaults). ``view_scale``: the warp's novel views at that image scale of the
    cropped frame instead of the preset's input size (the warp baseline alone: the other
    rows have no views). ``sources``: the sweep baseline's views (``"right,prev"``;
    default ``right``); ``sweep_options``: more keyword arguments of ``SweepRoad``.
    A multi-view run (``bevgs train multiview``) takes ``sources`` too: some of those it was
    trained with (default all; () its mono prediction alone), and ``sweep_cache``, a folder
    where the sweep's features of each frame are kept and reused. Any other model with
    ``sources``: its shape on the plane the sweep over them measures
    (``model.sweep_plane.SweepPlaneGeometry``; ``sweep_options`` apply to that sweep).
    ``later_frames`` N > 0: each frame's shape fused with up to N later frames' of its drive
    before it is scored (``eval.later``; recorded drives)."""
    if (ckpt is None) == (baseline is None):
        raise ValueError("give exactly one of --ckpt RUN_OR_FILE or --baseline NAME")
    check_plane(plane)
    _check_later_frames(later_frames, plane, baseline)
    report = partial(_report, later_frames=later_frames)
    if ckpt is not None and _is_multiview(ckpt):
        if view_scale is not None or sweep_options or plane != "car":
            raise ValueError("--view-scale, --sweep-window/step/span/readout, --pose-refinement and --plane "
                             "do not apply to a multi-view model")
        return _multiview_eval(data_root, out, ckpt, preset, split, device, batch_size, progress, limit, examples,
                               sources, sweep_cache, report)
    if sweep_cache is not None:
        raise ValueError("--sweep-cache keeps a multi-view model's sweep features; give --ckpt of a "
                         "'bevgs train multiview' run")
    if baseline == "sweep" and sources == ():
        raise ValueError("the sweep baseline needs at least one source (--sources right, prev, next or some of them)")
    if ckpt is not None and sources:  # a single-image model on the plane the sweep measures
        if view_scale is not None or plane != "car":
            raise ValueError("--view-scale and --plane do not apply to a model with --sources (the sweep gives the "
                             "plane)")
        return _sweep_plane_eval(data_root, out, ckpt, preset, split, device, batch_size, progress, limit, examples,
                                 sources, sweep_options, report)
    if (sources is not None or sweep_options) and baseline != "sweep":
        raise ValueError(f"--sources names the views the sweep baseline matches; it does not apply to "
                         f"{'a geometry checkpoint' if ckpt else repr(baseline)}")
    if view_scale is not None and baseline != "warp":
        raise ValueError(f"--view-scale sets the size the novel views are scored at: it applies to a full model or "
                         f"the warp baseline, not to {'a geometry checkpoint' if ckpt else repr(baseline)}")
    scorer = None
    if ckpt is not None:
        # a full model's geometry alone where its frames are fused afterwards (``bevgs eval --later-frames``)
        loaded = load_model(ckpt, expected_preset=preset, device=device, branch=None if later_frames else "geometry")
        model, cfg = loaded.model.geometry if loaded.branch == "texture" else loaded.model, loaded.config
        meta = {"checkpoint": loaded.path, "arch": loaded.arch, "epoch": loaded.epoch, "step": loaded.step,
                "train_time_s": loaded.train_time_s}
    else:
        model, meta, scorer = _baseline(baseline, data_root, camera_height, sources, sweep_options)
        cfg = get_preset(preset or "cpu")
        if view_scale is not None:
            cfg.data.image_scale = view_scale
        if isinstance(model, SweepRoad):
            cfg.data.image_scale = 1.0  # parallax is a fraction of a pixel per cm: match at full resolution
        model = model.to(device).eval()
    if isinstance(model, SweepRoad):
        dataset = sweep_samples(data_root, cfg, split, model, limit)
    else:
        dataset = open_samples(data_root, cfg, split, "texture" if scorer else "geometry",
                               with_next=scorer is not None, limit=limit)
    if plane != "car":
        require_mount(model, f"--plane {plane}", f"the {baseline!r} baseline" if baseline else "this model")
        dataset = plane_samples(plane, dataset, data_root, split, cfg, camera_height)
    start = perf_counter()
    pred = evaluate(model, DataLoader(dataset, batch_size=batch_size, shuffle=False), device, progress, scorer)
    seconds = perf_counter() - start
    cfg.save(Path(out) / "config.json")
    meta.update({"preset": cfg.preset, "split": split, "data_root": str(data_root),
                 "eval_seconds_per_frame": seconds / max(len(dataset), 1)})
    if isinstance(model, SweepRoad):
        meta["sweep"] = model.summary(len(dataset))
    if plane != "car":
        meta[PLANE_RECORDS[plane]] = dataset.summary()
        if baseline is not None:
            meta["label"] += PLANE_LABELS[plane]
    if scorer is not None:
        meta.update({k: v for k, v in scorer.warp.summary().items() if k in NOVEL_VIEWS},
                    novel_view_region="the road patch (ROI) the warp reaches in each view",
                    novel_view_size=list(cfg.data.input_size))
    return report(out, pred, dataset, meta, label=meta.get("label", meta["arch"]), examples=examples)


def _check_later_frames(later_frames: int, plane: str, baseline: str | None) -> None:
    if later_frames < 0:
        raise ValueError(f"--later-frames takes a count of frames, 0 or more; got {later_frames}")
    if later_frames and plane != "car":
        raise ValueError(f"--later-frames fuses the frames' shapes on their own planes; with --plane {plane} each "
                         "frame's uncertainty holds its plane's sd too, which the fusion cannot part from the "
                         "shape's: evaluate with the car plane (the default) or without --later-frames")
    if later_frames and baseline == "warp":
        raise ValueError("--later-frames changes the geometry after the novel views are rendered: the warp "
                         "baseline's views would not follow it; evaluate 'warp' without --later-frames")


def _report(out, pred, dataset, meta: dict, label: str, examples: bool, later_frames: int = 0) -> dict:
    """``write_geometry_report``, first fusing each frame with its later ones when asked."""
    if later_frames:
        from .later import with_later_frames

        pred, meta["later_frames"] = with_later_frames(pred, dataset, later_frames)
        label += f", each frame's shape fused with up to {later_frames} later frame(s)'"
        meta["label"] = label
    return write_geometry_report(out, pred, dataset, meta, label=label, examples=examples)


def _baseline(name: str, data_root, camera_height: float | None, sources=None, sweep_options: dict | None = None):
    """(model, report meta, novel-view scorer or None) of a parameter-free baseline."""
    if name not in BASELINES and name != "warp":
        raise ValueError(f"unknown baseline {name!r}; expected one of {sorted([*BASELINES, 'warp'])} "
                         "(train the RoadBEV-style one with 'bevgs train geometry --arch roadbev')")
    height = nominal_camera_height(data_root) if camera_height is None else float(camera_height)
    if name in ("car-plane", "warp"):
        model = CarPlaneRoad(height=height)
    elif name == "sweep":
        if "relief_head" in (sweep_options or {}):
            raise ValueError("--relief-head mixes a model's relief with the views': the sweep baseline has no model "
                             "(give --ckpt, or no --baseline, with --sources)")
        model = SweepRoad(sources=sources or ("right",), height=height, **(sweep_options or {}))
    else:
        model = BASELINES[name][0]()
    label = "car-plane warp (no learning)" if name == "warp" else BASELINES[name][1]
    if name == "sweep":
        label = f"plane sweep over {'+'.join(model.sources)}{', per cell' if model.readout == 'cells' else ''} " \
                "(no learning)"
    meta = {"checkpoint": None, "arch": name, "label": label, "oracle": name == "plane-fit"}
    if name in ("car-plane", "warp", "sweep"):
        meta["camera_height_m"] = height
    return model, meta, WarpScorer(height) if name == "warp" else None


def sweep_samples(data_root, cfg, split: str, model: SweepRoad, limit: int | None = None) -> Samples:
    """The split as the sweep reads it: the geometry keys, the right image and baseline, and
    the previous / next frames where its sources name them (``with_prev``, ``with_next``)."""
    dc = dataclasses.replace(cfg.data, with_prev="prev" in model.sources, with_next="next" in model.sources)
    keys = tuple(dict.fromkeys(TEXTURE_KEYS + model.extra_inputs))
    return Samples(RSRDDataset(data_root, split=split, config=dc), keys, limit=limit)


def _is_multiview(ckpt) -> bool:
    from ..model.checkpoint import load_checkpoint
    from ..model.loading import model_source

    if model_source(ckpt) != "checkpoint":
        return False
    ck = load_checkpoint(ckpt, map_location="cpu")
    return ck.get("branch") == "geometry" and ck.get("meta", {}).get("arch") == "multiview"


def _sweep_plane_eval(data_root, out, ckpt, preset, split, device, batch_size, progress, limit, examples, sources,
                      sweep_options, report=write_geometry_report) -> dict:
    """``run_geometry_eval`` of a single-image model on the sweep's plane (``SweepPlaneGeometry``)."""
    from ..model.sweep_plane import SweepPlaneGeometry

    loaded = load_model(ckpt, expected_preset=preset, device=device)
    cfg = loaded.config
    image_size = tuple(cfg.data.input_size)
    mono = loaded.model.geometry if loaded.branch == "texture" else loaded.model  # a full model: its geometry
    model = SweepPlaneGeometry(mono, image_size, sources, nominal_camera_height(data_root),
                               **(sweep_options or {})).to(device).eval()
    cfg.data.image_scale = 1.0  # the sweep matches the full-resolution frame; the mono net gets it resized
    dataset = sweep_samples(data_root, cfg, split, model.sweep, limit)
    start = perf_counter()
    pred = evaluate(model, DataLoader(dataset, batch_size=batch_size, shuffle=False), device, progress)
    seconds = perf_counter() - start
    cfg.save(Path(out) / "config.json")
    label = f"{loaded.arch} on the plane of the sweep over {'+'.join(model.sources)} (no learning in the sweep)"
    if model.relief_head is not None:
        label += ", the reliefs mixed by the learned relief head"
    meta = {"checkpoint": loaded.path, "arch": loaded.arch, "epoch": loaded.epoch, "step": loaded.step,
            "train_time_s": loaded.train_time_s, "label": label, "preset": cfg.preset, "split": split,
            "data_root": str(data_root), "eval_seconds_per_frame": seconds / max(len(dataset), 1),
            "mono_input_size": list(image_size), "sweep": model.sweep.summary(len(dataset)),
            "relief_head": model.relief_head_source}
    return report(out, pred, dataset, meta, label=label, examples=examples)


def _multiview_eval(data_root, out, ckpt, preset, split, device, batch_size, progress, limit, examples, sources,
                    sweep_cache, report=write_geometry_report) -> dict:
    """``run_geometry_eval`` of a multi-view run (``bevgs.model.multiview``) with ``sources``."""
    from ..model.multiview_sweep import check_cache_settings, eval_cache_settings

    loaded = load_model(ckpt, expected_preset=preset, device=device, branch="geometry")
    model, cfg = loaded.model, loaded.config
    model.use_sources(model.sources if sources is None else sources)
    if sweep_cache is not None:
        model.sweep_cache = Path(sweep_cache)
        check_cache_settings(model.sweep_cache, eval_cache_settings(data_root, split, model.height))
    cfg.data.image_scale = 1.0  # the sweep matches the full-resolution frame; the mono net gets it resized
    dc = dataclasses.replace(cfg.data, with_prev="prev" in model.active, with_next="next" in model.active)
    keys = tuple(dict.fromkeys(TEXTURE_KEYS + model.extra_inputs))
    dataset = Samples(RSRDDataset(data_root, split=split, config=dc), keys, limit=limit)
    model.log.clear()
    model.seconds = 0.0
    start = perf_counter()
    pred = evaluate(model, DataLoader(dataset, batch_size=batch_size, shuffle=False), device, progress)
    seconds = perf_counter() - start
    cfg.save(Path(out) / "config.json")
    n = max(len(dataset), 1)
    fell_back = [f for f in model.log if f["fallback"]]
    by_source = {}
    for f in fell_back:
        for src in f["fallback"]:
            by_source[src] = by_source.get(src, 0) + 1
    label = f"multi-view geometry over {'+'.join(model.active) or 'no source (its mono prediction)'} (learned)"
    meta = {"checkpoint": loaded.path, "arch": loaded.arch, "epoch": loaded.epoch, "step": loaded.step,
            "train_time_s": loaded.train_time_s, "label": label, "preset": cfg.preset, "split": split,
            "data_root": str(data_root), "eval_seconds_per_frame": seconds / n,
            "multiview": {"sources": list(model.active), "model_sources": list(model.sources),
                          "seconds_per_frame": model.seconds / n, "sweep_cache": str(sweep_cache) if sweep_cache else None,
                          "n_frames_fallback": len(fell_back), "fallback_by_source": by_source,
                          "frames": model.log[-len(dataset):]}}
    return report(out, pred, dataset, meta, label=label, examples=examples)

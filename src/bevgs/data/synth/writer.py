"""The writer: a dataset's settings manifest (``synth.json``) and its files in the RSRD
layout (calibrations, images, GT, point clouds and index chunks), written atomically,
sequence by sequence, resumable, in one process or several."""

from __future__ import annotations

import json
import time as _time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from ...fileio import atomic_save_image, atomic_save_pickle, atomic_write_text
from ...frames import REF_PLANE_Y
from ...rig import RSRD_RIG
from ..manifest import GT_FRAME, MANIFEST, gt_vertical_frame
from ..pcd import write_pcd
from ..rsrd import RSRDLayout
from .config import FOCAL_LENGTH_PX, SynthConfig, calibration_for
from .poses import FramePose, Sequence, make_sequence
from .raycast import render
from .truth import (INS_NOISE_CHANNELS, clutter_points, frame_ground_truth, ins_errors, ins_noise_model, ins_record,
                    recorded_attitude, vertical_to_lidar)

#: Settings a manifest written before they existed stands for (the generator then).
LEGACY_SETTINGS = {"pose": "free", "camera_height": REF_PLANE_Y, "suspension": True, "ins_noise": 0.0,
                   "ins_noise_model": None, "texture_filter": "fade",
                   "focal_length": FOCAL_LENGTH_PX, "camera": "drawn"}


# ------------------------------------------------------------------ the manifest


def manifest_settings(cfg: SynthConfig) -> dict:
    """The settings that decide a dataset's content, as ``synth.json`` records them."""
    settings = {k: v for k, v in asdict(cfg).items() if k != "sequences"}
    settings["pitch_range"] = list(settings["pitch_range"])
    settings["ins_noise_model"] = ins_noise_model(cfg)
    settings[GT_FRAME] = "record" if cfg.ins_noise else "exact"
    return settings


def config_from_manifest(d: dict, sequences: int) -> SynthConfig:
    """The SynthConfig of a ``synth.json`` (settings it predates take their legacy values)."""
    d = {**LEGACY_SETTINGS, **d}
    d["pitch_range"] = tuple(d["pitch_range"])
    d.pop("ins_noise_model")  # follows from ins_noise (``_check_manifest`` holds them together)
    d.pop(GT_FRAME, None)  # so does the GT's frame
    return SynthConfig(sequences=sequences, **d)


def _check_manifest(out: Path, cfg: SynthConfig) -> None:
    """Write ``out/synth.json`` (the settings that decide the data), or check it on resume."""
    settings = manifest_settings(cfg)
    path = out / MANIFEST
    if path.exists():
        old = json.loads(path.read_text())
        old = {**LEGACY_SETTINGS, **old, GT_FRAME: gt_vertical_frame(old)}
        diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
        if diff:
            if set(diff) == {GT_FRAME}:
                raise ValueError(f"{out} was written before the GT followed the vertical frame of its INS records "
                                 "(its GT is in the cameras' true one); write the dataset again in another directory")
            k = "pose" if "pose" in diff else next(iter(diff))  # the pose model decides the others' defaults
            was, now = diff[k]
            raise ValueError(f"{out} was generated with other settings ({k}: {was!r} there, {now!r} now); "
                             "use another output directory, or the same settings to resume")
    else:
        atomic_write_text(path, json.dumps(settings, indent=2) + "\n")


# ------------------------------------------------------------------- the dataset


def chunk_splits(n_chunks_total: int, cfg: SynthConfig) -> list[str]:
    """Train/test assignment of every chunk of the dataset (deterministic, at least one test chunk)."""
    rng = np.random.default_rng([cfg.seed, 77])
    n_test = max(1, int(round(cfg.test_fraction * n_chunks_total))) if n_chunks_total > 1 else 0
    order = rng.permutation(n_chunks_total)
    test = set(order[:n_test].tolist())
    return ["test" if i in test else "train" for i in range(n_chunks_total)]


def write_dataset(out, cfg: SynthConfig, progress=None, workers: int = 1) -> dict:
    """Write ``cfg.sequences`` sequences to ``out`` in RSRD layout; returns statistics.

    A sequence whose index chunks already exist is skipped (resume); ``out/synth.json``
    records the generator settings, and a resume with other settings is refused
    (it would mix two datasets). ``progress`` is called with (frames_done,
    frames_total, seconds) after each frame (after each sequence with ``workers`` > 1).
    ``workers`` > 1 renders that many sequences at once in separate processes, each
    with its share of the CPU threads; every sequence is seeded by its index alone, so
    the bytes do not depend on ``workers``."""
    out = Path(out)
    _check_manifest(out, cfg)
    _write_calibrations(out, cfg)
    chunks_per_seq = -(-cfg.frames // cfg.chunk)
    splits = chunk_splits(cfg.sequences * chunks_per_seq, cfg)
    total = cfg.sequences * cfg.frames
    todo = _pending(out, cfg, splits, chunks_per_seq)
    done, rendered, t_start = (cfg.sequences - len(todo)) * cfg.frames, 0, _time.perf_counter()

    def tick(n):
        nonlocal done, rendered
        done, rendered = done + n, rendered + n
        if progress:
            progress(done, total, _time.perf_counter() - t_start)

    if workers > 1 and len(todo) > 1:
        _write_parallel(out, cfg, todo, workers, tick)
    else:
        for s, seq_splits, index_paths in todo:
            for _ in _write_sequence(out, s, cfg, seq_splits, index_paths):
                tick(1)
    return {"sequences": cfg.sequences, "frames": total, "rendered": rendered,
            "seconds": _time.perf_counter() - t_start,
            "train_chunks": splits.count("train"), "test_chunks": splits.count("test")}


def _write_calibrations(out: Path, cfg: SynthConfig) -> None:
    """The calibration file of every date of ``cfg`` not yet written."""
    for i, date in enumerate(cfg.dates):
        path = RSRDLayout(out).calib_path(date)
        if not path.exists():
            atomic_save_pickle(path, calibration_for(i, cfg.seed, cfg))


def _pending(out: Path, cfg: SynthConfig, splits: list[str], chunks_per_seq: int) -> list[tuple]:
    """(index, its chunks' splits, its index chunks' paths) of every sequence not yet
    complete (a sequence is complete once all its index chunks exist)."""
    todo = []
    for s in range(cfg.sequences):
        seq_splits = splits[s * chunks_per_seq:(s + 1) * chunks_per_seq]
        index_paths = [RSRDLayout(out).filenames / sp / f"seq{s:04d}_chunk{c:02d}.pkl"
                       for c, sp in enumerate(seq_splits)]
        if not all(p.exists() for p in index_paths):
            todo.append((s, seq_splits, index_paths))
    return todo


def _write_parallel(out, cfg: SynthConfig, todo, workers: int, tick) -> None:
    """Render the sequences of ``todo`` in ``workers`` spawned processes."""
    import concurrent.futures as cf
    import multiprocessing as mp
    import os

    threads = max(1, (os.cpu_count() or 1) // workers)
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                initializer=torch.set_num_threads, initargs=(threads,)) as pool:
        jobs = [pool.submit(_write_sequence_job, out, s, cfg, sp, ip) for s, sp, ip in todo]
        try:
            for job in cf.as_completed(jobs):
                tick(job.result())
        except BaseException:
            for job in jobs:
                job.cancel()
            raise


def _write_sequence_job(out, s: int, cfg: SynthConfig, seq_splits, index_paths) -> int:
    """One sequence, whole, in a worker process; returns its frame count."""
    return sum(1 for _ in _write_sequence(out, s, cfg, seq_splits, index_paths))


# ------------------------------------------------------------------ a sequence


def render_frame(seq: Sequence, pose: FramePose, calib: dict, cfg: SynthConfig, gen: torch.Generator):
    """(left, right) uint8 images of one frame."""
    R = pose.cam_from_road()
    exposure = 1.0 + float(torch.randn((), generator=gen)) * 0.03
    w, h = RSRD_RIG.width, RSRD_RIG.height
    B = calib["B"] / 1000.0
    left = render(seq.scene, calib["K"], R, pose.centre, w, h, cfg.supersample, exposure, gen)
    right_centre = pose.centre + R.T @ np.array([B, 0.0, 0.0])
    right = render(seq.scene, calib["K"], R, right_centre, w, h, cfg.supersample, exposure, gen, camera="right")
    return left, right


def _write_sequence(out, s: int, cfg: SynthConfig, seq_splits, index_paths):
    """Write one sequence, yielding after each frame."""
    seq = make_sequence(s, cfg)
    calib = calibration_for(seq.date_index, cfg.seed, cfg)
    rng = np.random.default_rng([cfg.seed, s, 1])
    gen = torch.Generator().manual_seed(cfg.seed * 100003 + s)
    layout = RSRDLayout(out)
    errors = ins_errors(cfg, s, len(seq.poses))  # None: exact records
    records = []
    for k, pose in enumerate(seq.poses):
        error = None if errors is None else dict(zip(INS_NOISE_CHANNELS, errors[k]))
        records.append(ins_record(seq, pose, calib, error))
        attitude = recorded_attitude(records[-1], calib, exact=error is None)
        _write_frame(layout, seq, pose, seq_splits[k // cfg.chunk], calib, cfg, rng, gen, attitude)
        yield k
    # index chunks last: their presence marks the sequence as complete
    for c, path in enumerate(index_paths):
        atomic_save_pickle(path, records[c * cfg.chunk:(c + 1) * cfg.chunk])


def _write_frame(layout: RSRDLayout, seq: Sequence, pose: FramePose, split: str, calib: dict, cfg: SynthConfig,
                 rng, gen: torch.Generator, attitude=None) -> None:
    """One frame's images, GT (under ``split``) and point cloud; ``gen`` draws the images'
    noise, ``rng`` the GT's LiDAR mask and the clutter. The images are the true camera's; the
    GT and the point cloud are in the vertical frame of the record's camera ``attitude``
    (``truth.recorded_attitude``; None: the true one), as RSRD's are."""
    left, right = render_frame(seq, pose, calib, cfg, gen)
    quality = seq.scene.look.jpeg_quality or cfg.jpeg_quality  # the broad look draws its own
    for side, image in (("left", left), ("right", right)):  # images of every split live under train/
        atomic_save_image(layout.image_path("train", seq.name, pose.time, side), image, quality)
    gt, mask, samples = frame_ground_truth(seq.scene, pose, rng, attitude)
    atomic_save_pickle(layout.gt_path(split, pose.time), [gt, mask])
    if cfg.pcd:
        pts = np.concatenate([samples, clutter_points(rng)])
        write_pcd(layout.pcd_path("train", seq.name, pose.time), vertical_to_lidar(pts, pose, calib, attitude),
                  cfg.pcd_binary)

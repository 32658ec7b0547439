"""Training checkpoints: one self-describing file per epoch (written by ``bevgs.train``,
read by ``bevgs.model.loading`` and on resume).

A checkpoint holds the model weights, the optimiser, LR-scheduler and AMP-scaler
states, the full config dict, the bevgs version, the architecture name, the
branch and the training position (completed epochs and optimiser steps), plus
the curves so far. It is written to a temporary file and renamed into place, so
an interrupted save never leaves a truncated checkpoint.

Layout inside a run directory ``RUN``::

    RUN/config.json              the preset the run was trained with
    RUN/checkpoints/epoch_003.pt one per epoch
    RUN/checkpoints/last.pt      a copy of the newest one (what eval and --resume read)
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path

import torch

from .. import __version__
from ..config import Config, config_from_dict
from ..fileio import atomic_open

FORMAT = "bevgs-checkpoint-1"
LAST = "last.pt"


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable or does not match what was asked for."""


def checkpoint_dir(run: str | Path) -> Path:
    return Path(run) / "checkpoints"


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """torch.save ``payload`` (plus format and version) atomically to ``path``."""
    payload = {"format": FORMAT, "bevgs_version": __version__, **payload}
    with atomic_open(path, "wb") as f:
        torch.save(payload, f)


def resolve_checkpoint(run_or_file: str | Path) -> Path:
    """A checkpoint file, or a run directory -> its ``checkpoints/last.pt``."""
    p = Path(run_or_file)
    if p.is_dir():
        cand = checkpoint_dir(p) / LAST
        if not cand.is_file():
            raise FileNotFoundError(f"{p} is a directory but has no checkpoint at {cand} "
                                    "(train it first with 'bevgs train geometry --out DIR')")
        return cand
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p} (give a run directory or a .pt file)")
    return p


def load_checkpoint(run_or_file: str | Path, expected_preset: str | None = None, branch: str | None = None,
                    map_location="cpu") -> dict:
    """Load and check a checkpoint; returns its dict with ``config`` rebuilt as a Config.

    Raises FileNotFoundError for a missing file, CheckpointError for a file that
    is not a bevgs checkpoint, or that was trained with another preset or branch
    than asked.
    """
    path = resolve_checkpoint(run_or_file)
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:
        why = "not a PyTorch file" if isinstance(e, pickle.UnpicklingError) else \
            (str(e).strip().splitlines() or [""])[0]
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(e).__name__}: {why}); expected a .pt "
                              "file written by 'bevgs train'") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a bevgs checkpoint (expected format {FORMAT!r})")
    cfg: Config = config_from_dict(ckpt["config"], source=f"{path} (config)")
    if expected_preset is not None and cfg.preset != expected_preset:
        raise CheckpointError(f"{path} was trained with preset {cfg.preset!r}, but preset {expected_preset!r} "
                              f"was asked for; use --preset {cfg.preset} or another checkpoint")
    if branch is not None and ckpt.get("branch") != branch:
        raise CheckpointError(f"{path} is a {ckpt.get('branch')!r} checkpoint, not {branch!r}")
    ckpt["config"] = cfg
    ckpt["path"] = str(path)
    return ckpt


def init_from_checkpoint(model, run_or_file: str | Path, branch: str, expected_preset: str,
                         prefix: str = "", meta_must_match: dict | None = None) -> dict:
    """Fine-tuning: copy the weights of a checkpoint into ``model`` (optimiser and
    schedule start fresh). With ``prefix`` only the checkpoint's tensors under it
    are copied (e.g. ``"texture."``), and ``model`` must have every one of them.

    Returns the checkpoint. Raises CheckpointError when the branch, the preset,
    a ``meta_must_match`` entry or any tensor's name or shape disagrees.
    """
    ckpt = load_checkpoint(run_or_file, expected_preset=expected_preset, branch=branch, map_location="cpu")
    for k, v in (meta_must_match or {}).items():
        if ckpt.get("meta", {}).get(k) != v:
            raise CheckpointError(f"{ckpt['path']}: {k} is {ckpt.get('meta', {}).get(k)!r}, but this run asks for {v!r}")
    copy_weights(model, ckpt["model"], ckpt["path"], prefix)
    return ckpt


def copy_weights(model, state: dict, source: str, prefix: str = "") -> None:
    """Copy the tensors of ``state`` under ``prefix`` (all of them with ``""``) into
    ``model``, which must have each one in the same shape, and (``prefix`` empty) must
    get all of its own. ``source`` names where they came from in the errors."""
    state = {k: v for k, v in state.items() if k.startswith(prefix)}
    if not state:
        raise CheckpointError(f"{source}: no weights under {prefix!r}")
    own = model.state_dict()
    bad = [k for k, v in state.items() if k not in own or own[k].shape != v.shape]
    if bad:
        raise CheckpointError(f"{source}: {len(bad)} tensors do not fit this model (first: {bad[0]!r}); "
                              "it was trained with another architecture or grid")
    if not prefix:
        missing = [k for k in own if k not in state]
        if missing:
            raise CheckpointError(f"{source}: lacks {len(missing)} of this model's tensors "
                                  f"(first: {missing[0]!r})")
    model.load_state_dict(state, strict=not prefix)


def epoch_checkpoint(run: str | Path, epoch: int) -> Path:
    """The checkpoint written after ``epoch`` completed epochs: ``RUN/checkpoints/epoch_NNN.pt``."""
    return checkpoint_dir(run) / f"epoch_{epoch:03d}.pt"


def epoch_checkpoints(run: str | Path) -> list[Path]:
    """A run's per-epoch checkpoints, oldest first (``last.pt`` is a copy of the newest)."""
    d = checkpoint_dir(run)
    found = sorted((p for p in d.glob("epoch_*.pt") if p.stem[6:].isdigit()), key=lambda p: int(p.stem[6:]))
    if not found:
        raise FileNotFoundError(f"{run}: no epoch checkpoints in {d} (train it first with 'bevgs train ... --out DIR')")
    return found


def _weights_meaning(ckpt: dict) -> dict:
    """What a checkpoint's weights mean: checkpoints averaged together must agree on all of it."""
    cfg = ckpt["config"]
    return {"branch": ckpt.get("branch"), "arch": ckpt.get("meta", {}).get("arch"), "preset": cfg.preset,
            "model": dataclasses.asdict(cfg.model), "crop_rows": cfg.data.crop_rows,
            "image_scale": cfg.data.image_scale}


def average_checkpoints(paths: list[str | Path]) -> dict:
    """The mean of the weights of several checkpoints of one model (e.g. a run's last
    epochs), as a checkpoint that evaluation, export, calibration and ``--init`` read.

    Floating-point tensors (weights and normalisation statistics) are averaged in float64;
    integer ones (step counters) and everything else come from the checkpoint with the
    most steps. The result holds no optimiser state, so it cannot be resumed. Refused: fewer
    than two checkpoints, the same weights twice, checkpoints whose branch, architecture,
    preset, model settings or input size differ, and texture checkpoints whose frozen
    geometry differs (their average would mix two geometries).
    """
    ckpts = [load_checkpoint(p) for p in paths]
    if len(ckpts) < 2:
        raise CheckpointError("averaging needs at least two checkpoints")
    base = max(ckpts, key=lambda c: int(c["step"]))
    want = _weights_meaning(base)
    for c in ckpts:
        got = _weights_meaning(c)
        diff = [k for k in want if got[k] != want[k]]
        if diff:
            raise CheckpointError(f"{c['path']}: its {diff[0]} differs from {base['path']}'s "
                                  f"({got[diff[0]]!r} against {want[diff[0]]!r}); only checkpoints of one model "
                                  "can be averaged")
        if set(c["model"]) != set(base["model"]) or any(c["model"][k].shape != v.shape
                                                         for k, v in base["model"].items()):
            raise CheckpointError(f"{c['path']}: its tensors differ in name or shape from {base['path']}'s")
    for i, a in enumerate(ckpts):
        for b in ckpts[:i]:
            if all(torch.equal(a["model"][k], b["model"][k]) for k in base["model"]):
                raise CheckpointError(f"{a['path']} holds the same weights as {b['path']} (given twice? "
                                      "last.pt is a copy of the newest epoch)")
    if base.get("branch") == "texture":
        _same_geometry(ckpts, base)
    avg = {}
    for k, v in base["model"].items():
        if v.is_floating_point():
            avg[k] = torch.stack([c["model"][k].double() for c in ckpts]).mean(0).to(v.dtype)
        else:
            avg[k] = v.clone()
    sources = [{"path": c["path"], "epoch": int(c["epoch"]), "step": int(c["step"])} for c in ckpts]
    return {"branch": base.get("branch"), "config": base["config"].to_dict(), "model": avg,
            "epoch": int(base["epoch"]), "step": int(base["step"]), "history": base.get("history", {}),
            "train_time_s": float(base.get("train_time_s", 0.0)),
            "meta": {**base.get("meta", {}), "averaged_from": sources}}


def _same_geometry(ckpts: list[dict], base: dict) -> None:
    keys = [k for k in base["model"] if k.startswith("geometry.")]
    for c in ckpts:
        if not all(torch.equal(c["model"][k], base["model"][k]) for k in keys):
            raise CheckpointError(f"{c['path']}: its frozen geometry differs from {base['path']}'s; texture "
                                  "checkpoints are averaged only over one geometry")

"""The model-file format (what ``bevgs export`` writes), and the model shipped in it.

A model file is ``NAME.safetensors`` (weights, stored as float16 to stay small; read
back as float32) beside ``NAME.json`` (the config, the texture architecture, the
metrics measured on the synthetic test split, and the commands that trained it).
``read_model_file`` reads and checks one; models are built from it by
``bevgs.model.loading.load_model``, which with no path loads the shipped cpu-preset
model (``shipped_model_path``).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from ..config import Config, config_from_dict
from ..fileio import atomic_open, atomic_write_text
from ..validate import MAX_SMALL_FILE, InputError, describe, load_json_text

ASSETS = Path(__file__).parent.parent / "assets"
SHIPPED_NAME = "bevgs_cpu"
FORMAT = "bevgs-model-1"


class ModelFileError(InputError):
    """A model file that is missing, incomplete or for another configuration."""


def shipped_model_path() -> Path:
    return ASSETS / f"{SHIPPED_NAME}.safetensors"


def export_model(model: torch.nn.Module, cfg: Config, path: str | Path, meta: dict | None = None) -> Path:
    """Write ``model``'s weights (float16) to ``path`` (.safetensors) and its metadata to .json."""
    from safetensors.torch import save

    path = Path(path).with_suffix(".safetensors")
    state = {k: (v.detach().half() if v.is_floating_point() else v.detach()).contiguous().cpu()
             for k, v in model.state_dict().items()}
    with atomic_open(path, "wb") as f:
        f.write(save(state, metadata={"format": FORMAT}))
    info = {"format": FORMAT, "config": cfg.to_dict(), "texture_arch": getattr(model, "texture_arch", None),
            **(meta or {})}
    atomic_write_text(path.with_suffix(".json"), json.dumps(info, indent=2) + "\n")
    return path


def read_model_meta(path: str | Path) -> dict:
    path = Path(path).with_suffix(".json")
    if not path.is_file():
        raise ModelFileError(f"{path}: model metadata not found (it must lie beside the .safetensors file)")
    if path.stat().st_size > 16 * MAX_SMALL_FILE:
        raise ModelFileError(f"{path}: {path.stat().st_size} bytes, too large for model metadata")
    try:
        text = path.read_text(encoding="utf-8")
    except (ValueError, OSError) as e:  # UnicodeDecodeError
        raise ModelFileError(f"{path}: model metadata is not valid JSON ({str(e)[:200]})") from None
    meta = load_json_text(text, path, error=ModelFileError)  # a key given twice is refused
    if not isinstance(meta, dict):
        raise ModelFileError(f"{path}: model metadata is {describe(meta)}, expected a JSON object")
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a bevgs model file (format {meta.get('format')!r}, expected {FORMAT!r})")
    return meta


def read_model_file(path: str | Path, expected_preset: str | None = None) -> tuple[dict, Config, dict]:
    """(weights as float32 tensors, config, metadata) of a model file; refuses a file
    that is missing, not a bevgs model file, or for another preset than ``expected_preset``."""
    from safetensors.torch import load_file

    weights = Path(path).with_suffix(".safetensors")
    if not weights.is_file():
        raise ModelFileError(f"{weights}: model weights not found")
    meta = read_model_meta(weights)
    source = str(weights.with_suffix(".json"))
    if not isinstance(meta.get("config"), dict):
        raise ModelFileError(f"{source}: 'config' is {describe(meta.get('config'))}, expected the model's config")
    try:
        cfg = config_from_dict(meta["config"], source=source)
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{source}: unusable config ({str(e)[:300]})") from None
    if expected_preset and cfg.preset != expected_preset:
        raise ModelFileError(f"{weights}: the model is for the '{cfg.preset}' preset, not '{expected_preset}'")
    try:
        tensors = load_file(weights)
    except Exception as e:  # SafetensorError, OSError: truncated, corrupt or not a safetensors file
        raise ModelFileError(f"{weights}: not a readable safetensors file ({type(e).__name__}: "
                             f"{str(e)[:200]}); export or download it again") from None
    state = {}
    for k, v in tensors.items():
        if v.is_floating_point():
            v = v.float()
            if not bool(torch.isfinite(v).all()):
                raise ModelFileError(f"{weights}: weight '{k[:100]}' {tuple(v.shape)} holds NaN or inf values; "
                                     "the model file is corrupt")
        state[k] = v
    return state, cfg, meta

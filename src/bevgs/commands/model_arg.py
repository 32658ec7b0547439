"""The ``--ckpt`` argument of every command that takes a model."""

from __future__ import annotations

from pathlib import Path


def load_any_model(ckpt: str | None, expected_preset: str | None = None, device: str = "cpu"):
    """(model, config, description) from ``--ckpt``: nothing -> the shipped model; a
    ``.safetensors`` model file; or a training run / checkpoint (full or geometry-only)."""
    from ..shipped import ModelFileError, load_model, shipped_model_path

    if ckpt is None:
        if not shipped_model_path().is_file():
            raise ModelFileError(f"no --ckpt given and no shipped model in this installation "
                                 f"({shipped_model_path()} is missing)")
        model, cfg, meta = load_model(None, expected_preset, device)
        return model, cfg, {"source": "shipped", "path": str(shipped_model_path()), "name": meta.get("name")}
    path = Path(ckpt)
    if path.suffix == ".safetensors":
        model, cfg, meta = load_model(path, expected_preset, device)
        return model, cfg, {"source": "model file", "path": str(path), "name": meta.get("name")}
    from ..evaluate import load_geometry_model
    from ..evaluate_texture import checkpoint_branch, load_bevgs

    if checkpoint_branch(path) == "texture":
        model, cfg, _ = load_bevgs(path, device, expected_preset)
        return model, cfg, {"source": "texture run", "path": str(path)}
    model, cfg = load_geometry_model(path, device, expected_preset)[:2]
    return model, cfg, {"source": "geometry run", "path": str(path)}

"""The model shipped inside the package, and the safetensors format it is stored in.

A model file is ``NAME.safetensors`` (weights, stored as float16 to stay small; loaded
back as float32) beside ``NAME.json`` (the config, the texture architecture, the
metrics measured on the synthetic test split, and the commands that trained it).
``load_model()`` with no path loads the shipped cpu-preset model.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import torch

from .config import Config, config_from_dict
from .io import atomic_open, atomic_write_text

ASSETS = Path(__file__).parent / "assets"
SHIPPED_NAME = "bevgs_cpu"
FORMAT = "bevgs-model-1"


class ModelFileError(ValueError):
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
    meta = json.loads(path.read_text())
    if meta.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a bevgs model file (format {meta.get('format')!r}, expected {FORMAT!r})")
    return meta


def load_model(path: str | Path | None = None, expected_preset: str | None = None, device: str = "cpu"):
    """(model, config, metadata) from a model file; the shipped model when ``path`` is None."""
    from safetensors.torch import load_file

    from .model.bevgs import BEVGS

    path = Path(path) if path is not None else shipped_model_path()
    weights = path.with_suffix(".safetensors")
    if not weights.is_file():
        raise ModelFileError(f"{weights}: model weights not found")
    meta = read_model_meta(weights)
    cfg = config_from_dict(meta["config"], source=str(weights.with_suffix(".json")))
    if expected_preset and cfg.preset != expected_preset:
        raise ModelFileError(f"{weights}: the model is for the '{cfg.preset}' preset, not '{expected_preset}'")
    build_cfg = dataclasses.replace(cfg.model, pretrained=False)  # weights come from the file
    model = BEVGS(build_cfg, cfg.data.input_size, texture_arch=meta.get("texture_arch") or "bevgs")
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(weights).items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise ModelFileError(f"{weights}: weights do not fit the model of its config "
                             f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    return model.to(device).eval(), cfg, meta


# ------------------------------------------------------- the reference check set

#: A small fixed synthetic set (seed not used for training) on which every exported
#: model records its metrics, so a test can check that the shipped file reproduces them.
REFERENCE_SET = {"sequences": 2, "frames": 4, "chunk": 4, "seed": 4242, "test_fraction": 0.5, "pcd": False}


def reference_metrics(model: torch.nn.Module, cfg: Config, root: str | Path) -> dict:
    """AAE (cm) and right-view PSNR (dB) of ``model`` over every frame of the reference set
    (written to ``root`` if it is not there)."""
    from .data import RSRDDataset
    from .data.synth import SynthConfig, write_dataset
    from .image_metrics import masked_psnr
    from .losses import splat_mask
    from .metrics import GeometryMetrics

    root = Path(root)
    write_dataset(root, SynthConfig(**REFERENCE_SET))
    acc, psnrs = GeometryMetrics(), []
    model.eval()
    for split in ("train", "test"):
        ds = RSRDDataset(root, split, cfg.data)
        for i in range(len(ds)):
            s = ds[i]
            with torch.no_grad():
                out = model(s["image"][None], s["K"][None], s["R_vert2cam"][None])
                acc.update(out["elevation"], s["ele_gt"][None], s["valid"][None])
                if "gaussians" in out:
                    g = out["gaussians"]._map(lambda v: v[0])
                    rgb, alpha = g.render(ds.camera(i), view="right")
                    psnrs.append(float(masked_psnr(rgb.permute(2, 0, 1), s["right_image"], splat_mask(alpha))))
    result = {"aae_cm": float(acc.summary()["aae_cm"]), "n_samples": len(acc.rows), "set": REFERENCE_SET}
    if psnrs:
        result["psnr_right"] = float(sum(psnrs) / len(psnrs))
    return result

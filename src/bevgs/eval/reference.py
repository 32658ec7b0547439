"""The fixed reference set on which every exported model file records its metrics, so
that a test can check that a shipped file reproduces them (``bevgs export``)."""

from __future__ import annotations

from pathlib import Path

import torch
from torch.utils.data import default_collate

from ..config import Config
from ..data import RSRDDataset
from ..data.synth import SynthConfig, write_dataset
from ..losses import splat_mask
from ..metrics import GeometryMetrics, masked_psnr
from ..model.inputs import run_model

#: A small fixed synthetic set (a seed not used for training), with every generator setting
#: that decides the data pinned, so the set never drifts with the generator's defaults. Its
#: INS records are exact (``ins_noise`` 0) and the textures faded (``texture_filter`` "fade"), as
#: when the shipped models recorded their metrics.
REFERENCE_SET = {"sequences": 2, "frames": 4, "chunk": 4, "seed": 4242, "test_fraction": 0.5, "pcd": False,
                 "pose": "rest", "appearance": "broad", "ins_noise": 0.0, "texture_filter": "fade"}


def reference_metrics(model: torch.nn.Module, cfg: Config, root: str | Path) -> dict:
    """AAE (cm) and right-view PSNR (dB) of ``model`` over every frame of the reference set
    (written to ``root`` if it is not there)."""
    root = Path(root)
    write_dataset(root, SynthConfig(**REFERENCE_SET))
    acc, psnrs = GeometryMetrics(), []
    model.eval()
    for split in ("train", "test"):
        ds = RSRDDataset(root, split, cfg.data)
        for i in range(len(ds)):
            s = ds[i]
            with torch.no_grad():
                out = run_model(model, default_collate([s]))
                acc.update(out["elevation"], s["ele_gt"][None], s["valid"][None])
                if "gaussians" in out:
                    rgb, alpha = out["gaussians"].scene(0).render(ds.camera(i), view="right")
                    psnrs.append(float(masked_psnr(rgb.permute(2, 0, 1), s["right_image"], splat_mask(alpha))))
    result = {"aae_cm": float(acc.summary()["aae_cm"]), "n_samples": len(acc.rows), "set": REFERENCE_SET}
    if psnrs:
        result["psnr_right"] = float(sum(psnrs) / len(psnrs))
    return result

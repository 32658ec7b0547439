"""A split with the road's pitch read from lane markings (``--plane lanes``).

``LanePitchSamples`` wraps the split a model is evaluated on: for each frame it reads the
road's tilt against the car plane from the lane markings of the same frame at the full
crop's resolution (``bevgs.plane.lanes``) and, where the tilt is usable, gives the
model the calibration's mount turned by it (``LanePitch.mount``), so that the model's
car-plane prior, and with it the map and the Gaussians, carry it. Frames without a usable
tilt are evaluated as they are. The tilt is shrunk with the priors of the model's config
(``cfg.plane``). ``summary()`` says how many frames had one and what was given; it goes into
``metrics.json`` as ``lane_pitch``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from torch.utils.data import Dataset

from ..config import Config
from ..data.rsrd import RSRDDataset
from .lanes import LanePitch, lane_pitch
from .mounts import TurnedMountSamples


class LanePitchSamples(TurnedMountSamples):
    """``samples`` (a split as a model reads it) with each frame's ``R_l2c`` turned by the
    tilt its lane markings show, where it is usable (the module docstring)."""

    def __init__(self, samples: Dataset, data_root, split: str, cfg: Config):
        super().__init__(samples)
        self.full = RSRDDataset(data_root, split, dataclasses.replace(cfg.data, image_scale=1.0, with_next=False))
        self.plane = cfg.plane
        self.found: dict[int, LanePitch] = {}

    def time(self, i: int) -> str:
        return self.full.frames[i].record["time"]

    def lanes(self, i: int) -> LanePitch:
        if i not in self.found:
            f = self.full[i]
            self.found[i] = lane_pitch(f["image"], f["K"], f["R_vert2cam"], f["R_l2c"])
        return self.found[i]

    def turned_mount(self, i: int, R_l2c):
        lp = self.lanes(i)
        return lp.mount(R_l2c, self.plane) if lp.usable else None

    def summary(self) -> dict:
        found = list(self.found.values())
        used = [lp.shrunk(self.plane) for lp in found if lp.usable]
        return {"frames": len(found), "with_two_lines": sum(lp.found for lp in found), "used": len(used),
                "prior_cm_per_m": self.plane.pitch_prior_cm_per_m,
                "mean_abs_applied_cm_per_m": float(np.mean(np.abs(used))) if used else None,
                "per_frame": {self.full.frames[i].record["time"]: lp.to_dict(self.plane)
                              for i, lp in sorted(self.found.items())}}

"""A split with the road's tilt read from the drive's other poses (``--plane track`` / ``track-past``).

``TrackPlaneSamples`` wraps the split a model is evaluated on: for each frame it fits the
car plane's offset and tilt to the road under the other frames of the same drive, before
and after it or (``causal``) before it alone (``bevgs.plane.track``, with the priors of the
model's config, ``cfg.plane``), and gives the
model the calibration's mount turned by the tilt and the offset as ``prior_offset_cm``, so
that its car-plane prior, the map and the Gaussians carry both. A frame with no other
frame in reach is evaluated as it is. ``summary()`` goes into ``metrics.json`` as
``track_plane``. The car-plane baseline takes it too: the car plane moved by the track's
fit, with no learning. Each sample's ``plane_sd_cm`` is the fit's sd over the grid
(``TrackPlane.sd_map``): the evaluation adds it to the model's spread.
"""

from __future__ import annotations

import numpy as np
from torch.utils.data import Dataset

from ..config import Config
from ..data.rsrd import RSRDDataset
from ..data.manifest import nominal_camera_height
from .track import TrackPlane, track_planes
from .mounts import TurnedMountSamples


class TrackPlaneSamples(TurnedMountSamples):
    """``samples`` with each frame's ``R_l2c`` turned by the tilt the other frames of its drive
    in the same split show, and its prior raised by their offset, where one is in reach (the
    module docstring)."""

    def __init__(self, samples: Dataset, data_root, split: str, cfg: Config, height: float | None = None,
                 causal: bool = False):
        super().__init__(samples)
        index = RSRDDataset(data_root, split, cfg.data)
        self.records = [f.record for f in index.frames]
        self.height = nominal_camera_height(data_root) if height is None else float(height)
        self.causal = causal
        self.planes: list[TrackPlane] = track_planes(self.records, index.calibration, self.height, causal, cfg.plane)

    def time(self, i: int) -> str:
        return self.records[i]["time"]

    def turned_mount(self, i: int, R_l2c):
        tp = self.planes[i]
        return tp.mount(R_l2c) if tp.usable else None

    def prior_offset(self, i: int) -> float:
        return self.planes[i].offset_cm

    def plane_sd(self, i: int) -> np.ndarray:
        return self.planes[i].sd_map()

    def summary(self) -> dict:
        n = len(self.samples)
        used = [tp for tp in self.planes[:n] if tp.usable]
        return {"frames": n, "used": len(used), "camera_height_m": self.height,
                "mode": "past" if self.causal else "drive",
                "given": "the tilt (turned mount) and the offset (prior_offset_cm)",
                "mean_abs_tilt_cm_per_m": float(np.mean([abs(tp.tilt_cm_per_m) for tp in used])) if used else None,
                "per_frame": {self.records[i]["time"]: self.planes[i].to_dict() for i in range(n)}}

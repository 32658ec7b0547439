"""A split whose frames' mounts are turned by a per-frame estimate of the road's tilt.

The car plane's error is mostly each frame's tilt (the suspension pitches the body against
the road). ``--plane lanes`` reads it from the lane markings (``bevgs.plane.lane_samples``),
``--plane track`` from the drive's other poses (``bevgs.plane.track_samples``). Either way the model
is given the calibration's mount turned by that tilt where it is usable, so that its
car-plane prior, and with it the map and the Gaussians, carry it. ``TurnedMountSamples``
is what the two share; a subclass gives each frame's turned mount (``turned_mount``, None
where it has no usable tilt), its time in the split (``time``) and, where it measures
one, the car plane's offset at the camera's foot (``prior_offset``, given to the model as
``prior_offset_cm``) and the sd of the plane's error at each cell (``plane_sd``, the
sample's ``plane_sd_cm``, which the evaluation adds to the model's spread).
"""

from __future__ import annotations

import torch
from torch.utils.data import Dataset


class TurnedMountSamples(Dataset):
    """``samples`` with each frame's ``R_l2c`` replaced by ``turned_mount`` where it gives one."""

    def __init__(self, samples: Dataset):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def turned_mount(self, i: int, R_l2c: torch.Tensor) -> torch.Tensor | None:
        """Frame ``i``'s mount [3, 3] float64 turned by its tilt, or None."""
        raise NotImplementedError

    def time(self, i: int) -> str:
        raise NotImplementedError

    def prior_offset(self, i: int) -> float | None:
        """Frame ``i``'s offset (cm) to raise the prior by, or None: no ``prior_offset_cm`` key.
        A subclass that gives one gives it for every frame (0 where it measured none), so
        that its frames batch together."""
        return None

    def plane_sd(self, i: int):
        """Frame ``i``'s [164, 64] sd (cm) of the plane's error, or None (as ``prior_offset``:
        a subclass that gives one gives it for every frame)."""
        return None

    def __getitem__(self, i):
        s = dict(self.samples[i])
        if s["time"] != self.time(i):
            raise RuntimeError(f"frame {i}: the split the tilts were read from is out of step "
                               f"({self.time(i)} against {s['time']})")
        turned = self.turned_mount(i, s["R_l2c"].double())
        if turned is not None:
            s["R_l2c"] = turned.to(s["R_l2c"].dtype)
        offset = self.prior_offset(i)
        if offset is not None:
            s["prior_offset_cm"] = torch.tensor(offset, dtype=torch.float32)
        sd = self.plane_sd(i)
        if sd is not None:
            s["plane_sd_cm"] = torch.as_tensor(sd, dtype=torch.float32)
        return s

    def camera(self, i):
        return self.samples.camera(i)

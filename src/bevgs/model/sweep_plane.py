"""A single-image geometry model on the plane the sweep measures: multi-view without learning.

One image hardly shows the frame's road plane (the suspension's pitch and bounce move the
camera against the road while the image stays the same), and that plane is most of a
single-image model's error. The plane sweep over the other views (``bevgs.sweep``, the
``SweepRoad`` baseline with its plane read-out) measures that plane from parallax, with no
learning. Per cell, on roads of fine texture, its heights are noise (``docs/results.md``),
while the network's shape (its prediction less its own plane) is what it has learned.
``SweepPlaneGeometry`` keeps each part where it is measured::

    elevation = mono - plane(mono) + sweep plane
    uncertainty = sqrt(mono_sd^2 + sweep_plane_sd^2)

with plane() the least-squares plane over the whole grid (``baselines.fit_planes``) and the
sweep plane's sd from its fit's curvature (``SweepRoad``'s ``plane_sd``). A frame no source
measures (no previous frame, a view that sees none of the ROI) keeps the mono prediction exactly, and
the sweep's log says why, frame by frame. The mono net gets the full-resolution frame
resized to its input size (the sweep matches at full resolution).
"""

from __future__ import annotations

import torch
from torch import nn

from ..frames import REF_PLANE_Y
from .baselines import SweepRoad, fit_planes
from .inputs import resized_prediction


class SweepPlaneGeometry(nn.Module):
    """A mono geometry net (frozen) with the frame's plane from the sweep over ``sources``
    (see the module docstring). ``image_size``: the mono net's input (h, w); ``height``: the
    rig's nominal camera height (m) of the sweep's car-plane prior; ``sweep_options``: more
    keyword arguments of ``SweepRoad`` (its read-out stays the plane)."""

    def __init__(self, mono: nn.Module, image_size, sources=("right",), height: float = REF_PLANE_Y,
                 **sweep_options):
        super().__init__()
        if sweep_options.get("readout", "plane") != "plane":
            raise ValueError("the sweep-plane model takes the sweep's plane; its per-cell read-out does not apply")
        self.mono = mono
        self.image_size = tuple(int(s) for s in image_size)
        self.sweep = SweepRoad(sources=sources, height=height, **sweep_options)
        self.sources = self.sweep.sources
        self.extra_inputs = tuple(dict.fromkeys(("R_l2c",) + self.sweep.extra_inputs))
        self.optional_inputs = ("prior_offset_cm", "time")

    @property
    def log(self) -> list[dict]:
        return self.sweep.log

    @property
    def seconds(self) -> float:
        return self.sweep.seconds

    def train(self, mode: bool = True):
        super().train(mode)
        self.mono.eval()
        return self

    @torch.no_grad()
    def forward(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None, time=None, **views):
        mono = resized_prediction(self.mono, self.image_size, image, K, R_vert2cam, R_l2c, prior_offset_cm)
        sw = self.sweep(image, K, R_vert2cam, R_l2c=R_l2c, prior_offset_cm=prior_offset_cm, time=time, **views)
        found = sw["visible"].flatten(1).any(1)  # the plane read-out measures every cell of a frame it measures
        e, sd = mono["elevation"].float(), mono["uncertainty"].float()
        fused = e - fit_planes(e, torch.ones_like(e, dtype=torch.bool)) + sw["elevation"].float()
        fused_sd = torch.sqrt(sd ** 2 + torch.where(found.view(-1, 1, 1), sw["plane_sd"].float(), 0.0) ** 2)
        keep = found.view(-1, 1, 1)
        return {"elevation": torch.where(keep, fused, e), "uncertainty": torch.where(keep, fused_sd, sd),
                "h_ref": mono.get("h_ref", e.new_zeros(e.shape[0])), "visible": mono["visible"],
                "prior": sw["prior"], "sweep_frames": sw["sweep_frames"]}

"""Geometry models by name, so runs and checkpoints can name their architecture."""

from __future__ import annotations

from torch import nn

from ..config import ModelConfig

#: name -> what it is; ``build_geometry_model`` builds them.
GEOMETRY_MODELS = {
    "bevgs": "BEV-GS geometry branch (softmax height fusion, H_ref + 40-bin H_off)",
    "roadbev": "RoadBEV-style head (anchors concatenated into channels, 80 classes of 0.5 cm)",
    "flat": "flat road, H = 0 (no parameters, needs no training)",
}


def build_geometry_model(name: str, cfg: ModelConfig, image_size: tuple[int, int]) -> nn.Module:
    from .baselines import FlatRoad, RoadBEVNet
    from .geometry import GeometryNet

    builders = {"bevgs": GeometryNet, "roadbev": RoadBEVNet, "flat": FlatRoad}
    if name not in builders:
        raise ValueError(f"unknown geometry model {name!r}; expected one of {sorted(builders)}")
    return builders[name](cfg, image_size)

"""Geometry models by name, so runs and checkpoints can name their architecture."""

from __future__ import annotations

from torch import nn

from ..config import ModelConfig

#: name -> what it is; ``build_geometry_model`` builds them.
GEOMETRY_MODELS = {
    "bevgs": "BEV-GS geometry branch (softmax height fusion, H_ref + 40-bin H_off)",
    "roadbev": "RoadBEV-style head (anchors concatenated into channels, 80 classes of 0.5 cm)",
    "flat": "flat road, H = 0 (no parameters, needs no training)",
    "multiview": "mono geometry net (frozen) + raw-pixel plane sweep + a learned fusion head (bevgs.model.multiview)",
}


def build_geometry_model(name: str, cfg: ModelConfig, image_size: tuple[int, int], **options) -> nn.Module:
    """An untrained geometry model ``name``; ``options``: the multiview model's (its
    checkpoint's ``meta["arch_options"]``: sources, head size, mono net's arch)."""
    from .baselines import FlatRoad, RoadBEVNet
    from .geometry import GeometryNet

    if name == "multiview":
        from .multiview import build_multiview

        mono = build_geometry_model(options.pop("mono_arch", "bevgs"), cfg, image_size)
        return build_multiview(mono, **options)

    builders = {"bevgs": GeometryNet, "roadbev": RoadBEVNet, "flat": FlatRoad}
    if name not in builders:
        raise ValueError(f"unknown geometry model {name!r}; expected one of {sorted(builders)}")
    return builders[name](cfg, image_size)

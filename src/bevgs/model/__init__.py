"""Networks: image encoders, the geometry and texture branches, the full BEV-GS model,
the geometry baselines (the car-plane warp of novel views: ``warp``; the car plane itself
is ``bevgs.plane``'s), the learned multi-view geometry (``multiview``, with what it
measures of a frame in ``multiview_sweep``); and the files they are kept
in (checkpoints, model files) with the one way to load them (``load_model``).

May import: bevgs, bevgs.config, bevgs.deploy, bevgs.fileio, bevgs.frames, bevgs.plane, bevgs.render, bevgs.sweep, bevgs.validate
"""

from .backbones import BackboneError, FeatureEncoder, create_timm_backbone, load_lite0_weights
from .baselines import FlatRoad, RoadBEVNet
from .geometry import GeometryNet, count_parameters, feature_intrinsics, project_points, sample_features
from .registry import GEOMETRY_MODELS, build_geometry_model
from .texture import TextureNet
from .bevgs import BEVGS, TEXTURE_ARCHS, render_views
from .checkpoint import CheckpointError
from .loading import LoadedModel, load_model, model_source
from .model_file import ModelFileError, export_model, shipped_model_path

__all__ = [
    "BackboneError", "FeatureEncoder", "create_timm_backbone", "load_lite0_weights",
    "GeometryNet", "FlatRoad", "RoadBEVNet", "GEOMETRY_MODELS", "build_geometry_model",
    "count_parameters", "feature_intrinsics", "project_points", "sample_features",
    "TextureNet", "BEVGS", "TEXTURE_ARCHS", "render_views",
    "CheckpointError", "LoadedModel", "load_model", "model_source", "ModelFileError", "export_model",
    "shipped_model_path",
]

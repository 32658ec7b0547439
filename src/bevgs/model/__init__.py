"""Networks: image encoders, the geometry branch and its baselines."""

from .backbones import BackboneError, FeatureEncoder, create_timm_backbone, load_lite0_weights
from .baselines import FlatRoad, RoadBEVNet
from .geometry import GeometryNet, count_parameters, feature_intrinsics, project_points, sample_features
from .registry import GEOMETRY_MODELS, build_geometry_model
from .texture import TextureNet
from .bevgs import BEVGS, TEXTURE_ARCHS, render_views

__all__ = [
    "BackboneError", "FeatureEncoder", "create_timm_backbone", "load_lite0_weights",
    "GeometryNet", "FlatRoad", "RoadBEVNet", "GEOMETRY_MODELS", "build_geometry_model",
    "count_parameters", "feature_intrinsics", "project_points", "sample_features",
    "TextureNet", "BEVGS", "TEXTURE_ARCHS", "render_views",
]

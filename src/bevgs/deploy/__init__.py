"""Deploying a trained model without bevgs's networks: the whole predictor as one ONNX
graph (``onnx_export``, what ``bevgs export --format onnx`` writes) and the onnxruntime
session that runs it (``onnx_model``, what ``--ckpt M.onnx`` loads).

    from bevgs.deploy import OnnxModel
    m = OnnxModel("bevgs_cpu.onnx")           # numpy and onnxruntime only
    out = m.run(image, K, R_vert2cam)          # image [B, 3, H, W] float32 in [0, 1]
    out["elevation"], out["uncertainty"], out["sh"]

The graph's inputs are the image, K and R_vert2cam (and R_l2c for a model with the
car-plane prior); its outputs the elevation and its uncertainty (cm) and, for a full
model, the Gaussians' SH. The Gaussians' means follow from the elevation on the
Gaussian grid (``GridGaussians.from_elevation``), their scale and opacity are the
config's constants, recorded in the file's metadata with the rest of the config.

May import: bevgs.config, bevgs.fileio, bevgs.frames, bevgs.render, bevgs.validate
"""

from .onnx_model import ONNX_FORMAT, OnnxModel, OnnxModelError

__all__ = ["ONNX_FORMAT", "OnnxModel", "OnnxModelError"]

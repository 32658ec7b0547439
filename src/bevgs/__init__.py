"""bevgs: road surface reconstruction from one camera image (BEV-GS).

A geometry network predicts the [164, 64] elevation map of the road ahead in
bird's-eye view; a texture network predicts colours for a grid of 3D Gaussians laid
on that surface; a differentiable Gaussian rasteriser renders it from new views.

The public API (``bevgs.api``; each name is imported on first use, so ``import bevgs``
stays light)::

    load_model(path=None)                    # the shipped model, a model file, an ONNX graph, a run
    reconstruct(image, camera, model=..., plane="car")   # -> Reconstruction (.elevation, .save(out))
    rasterize(means, quats, scales, opacities, sh, viewmat, K, width, height)  # -> (rgb, alpha)
    GridGaussians, save_ply, load_ply        # the road's Gaussians and their 3DGS PLY files
    RSRDDataset(root, split)                 # an RSRD-layout dataset (RSRD or ``synth``'s)
    synth(out, sequences, frames, seed)      # write a synthetic dataset in the RSRD layout
    Config, get_preset(name), PRESETS        # model / data / training configuration
"""

__version__ = "0.1.0"

#: public name -> (module, attribute)
_API = {
    "load_model": ("bevgs.api", "load_model"),
    "reconstruct": ("bevgs.api", "reconstruct"),
    "Reconstruction": ("bevgs.api", "Reconstruction"),
    "camera_spec": ("bevgs.api", "camera_spec"),
    "synth": ("bevgs.api", "synth"),
    "PLANES": ("bevgs.api", "PLANES"),
    "CameraSpec": ("bevgs.infer.camera_file", "CameraSpec"),
    "rasterize": ("bevgs.render", "rasterize"),
    "GridGaussians": ("bevgs.render", "GridGaussians"),
    "save_ply": ("bevgs.render", "save_ply"),
    "load_ply": ("bevgs.render", "load_ply"),
    "RSRDDataset": ("bevgs.data.rsrd", "RSRDDataset"),
    "Config": ("bevgs.config", "Config"),
    "get_preset": ("bevgs.config", "get_preset"),
    "PRESETS": ("bevgs.config", "PRESETS"),
}

__all__ = ["__version__", *_API]


def __getattr__(name):
    if name not in _API:
        raise AttributeError(f"module 'bevgs' has no attribute {name!r}")
    import importlib

    module, attr = _API[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)

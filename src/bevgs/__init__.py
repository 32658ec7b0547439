"""bevgs: road surface reconstruction from one camera image (BEV-GS).

A geometry network predicts the [164, 64] elevation map of the road ahead in
bird's-eye view; a texture network predicts colours for a grid of 3D Gaussians laid
on that surface; a differentiable Gaussian rasteriser renders it from new views.
"""

__version__ = "0.1.0"

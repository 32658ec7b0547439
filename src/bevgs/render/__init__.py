"""Grid Gaussians and their differentiable rendering (docs/formulas.md, "Texture branch").

Public API::

    GridGaussians                      # the road as one Gaussian per Gaussian-grid cell
    GridGaussians.scene(i)             # one scene of a batch
    rasterize(means, quats, scales, opacities, sh, viewmat, K, width, height,
              sh_degree=None, backend="auto", background=None) -> (rgb, alpha)
    opencv_to_pixel_centre_K(K)        # OpenCV K -> the renderer's pixel-centre convention
    available_backends()               # ["torch", "cpu"] (+ "gsplat" with CUDA)
    save_ply(path, gaussians), load_ply(path)   # standard 3DGS PLY layout
    SH_C0                              # the degree-0 SH basis constant (colour = SH_C0 DC + 0.5)

Backends: ``torch`` (plain PyTorch reference), ``cpu`` (numba, fast and
differentiable), ``gsplat`` (gsplat's CUDA kernels). ``auto`` = gsplat on CUDA, else cpu.
numba and gsplat are imported only when their backend is first used.

May import: bevgs.config, bevgs.fileio, bevgs.frames, bevgs.rig, bevgs.validate
"""

from ._project import SH_C0
from ._rasterize import available_backends, opencv_to_pixel_centre_K, rasterize
from .gaussians import GridGaussians
from .ply import load_ply, save_ply

__all__ = ["GridGaussians", "rasterize", "opencv_to_pixel_centre_K", "available_backends",
           "save_ply", "load_ply", "SH_C0"]

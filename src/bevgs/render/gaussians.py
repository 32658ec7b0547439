"""``GridGaussians``: the road surface as one 3D Gaussian per Gaussian-grid cell."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..frames import GEOMETRY_GRID, Grid, StereoCamera, elevation_to_y
from ._project import sh_degree_of
from ._rasterize import opencv_to_pixel_centre_K, rasterize


def gaussian_grid_for(n: int) -> Grid:
    """The refinement of the geometry grid with ``n`` cells (e.g. 672k -> 8x, 512 x 1312)."""
    base = GEOMETRY_GRID.nz * GEOMETRY_GRID.nx
    f = math.isqrt(n // base) if n % base == 0 else 0
    if f == 0 or f * f * base != n:
        raise ValueError(f"{n} Gaussians is not a refinement of the {GEOMETRY_GRID.shape} "
                         "geometry grid; pass grid= explicitly")
    return GEOMETRY_GRID.refined(f)


@dataclass
class GridGaussians:
    """Gaussians in the vertical frame (x right, y down, z forward, m); optional leading batch.

    Flattening order is row-major over the Gaussian grid [nz, nx], row 0 the far edge.
    """

    means: Tensor  # [..., N, 3] m
    quats: Tensor  # [..., N, 4] wxyz
    scales: Tensor  # [..., N, 3] m (standard deviations)
    opacities: Tensor  # [..., N] in [0, 1]
    sh: Tensor  # [..., N, K, 3] SH coefficients, K = (degree + 1)^2
    grid: Grid | None = None  # the grid the Gaussians sit on, when they came from one
    #: render with the antialiasing opacity compensation (``rasterize(antialiased=True)``)
    antialiased: bool = False

    @classmethod
    def from_elevation(cls, elevation_cm: Tensor, sh: Tensor, grid: Grid | None = None,
                       scale: float = 0.002, opacity: float = 1.0,
                       antialiased: bool = False) -> "GridGaussians":
        """Grid Gaussians on an elevation map (paper section 3.3).

        Args:
            elevation_cm: [..., nz', nx'] elevation (cm, up), on the geometry grid
                ([164, 64]) or already on the Gaussian grid; up-sampled bilinearly
                (cell-centre aligned, differentiable) to the Gaussian grid.
            sh: [..., N, K, 3] SH coefficients per Gaussian (N = nz * nx of the grid).
            grid: the Gaussian grid; default: the refinement of the geometry grid with N cells.
            scale: isotropic scale (m); the config's ``model.gaussian_scale``.
            opacity: the config's ``model.gaussian_opacity``.
            antialiased: the config's ``model.gaussian_antialiased``: how they are rendered.
        """
        if sh.dim() < 3 or sh.shape[-1] != 3:
            raise ValueError(f"sh must be [..., N, K, 3], got {tuple(sh.shape)}")
        sh_degree_of(sh.shape[-2])  # validates K
        grid = grid or gaussian_grid_for(sh.shape[-3])
        if grid.nz * grid.nx != sh.shape[-3]:
            raise ValueError(f"sh has {sh.shape[-3]} Gaussians but the grid {grid.shape} has "
                             f"{grid.nz * grid.nx}")
        h = torch.as_tensor(elevation_cm).to(device=sh.device, dtype=sh.dtype)
        if tuple(h.shape[-2:]) != grid.shape:
            lead = h.shape[:-2]
            h = F.interpolate(h.reshape((-1, 1) + tuple(h.shape[-2:])), size=grid.shape,
                              mode="bilinear", align_corners=False)
            h = h.reshape(lead + grid.shape)
        x, z = (torch.as_tensor(a, dtype=sh.dtype, device=sh.device) for a in grid.centres())
        y = elevation_to_y(h)  # [..., nz, nx]
        means = torch.stack(torch.broadcast_tensors(x, y, z), dim=-1).flatten(-3, -2)
        lead = torch.broadcast_shapes(means.shape[:-2], sh.shape[:-3])
        means = means.expand(lead + means.shape[-2:])
        n = means.shape[-2]
        ones = means.new_ones(lead + (n,))
        quats = torch.stack([ones, 0 * ones, 0 * ones, 0 * ones], dim=-1)
        return cls(means, quats, (ones * scale)[..., None].repeat_interleave(3, dim=-1),
                   ones * opacity, sh.expand(lead + sh.shape[-3:]), grid, bool(antialiased))

    def __len__(self) -> int:
        return self.means.shape[-2]

    @property
    def sh_degree(self) -> int:
        return sh_degree_of(self.sh.shape[-2])

    def _map(self, fn) -> "GridGaussians":
        return replace(self, **{f.name: fn(getattr(self, f.name)) for f in fields(self)
                                if f.name not in ("grid", "antialiased")})

    def scene(self, i: int = 0) -> "GridGaussians":
        """Scene ``i`` of batched Gaussians [B, N, ...] -> [N, ...] (a view, no copy); an
        unbatched scene is returned as it is when ``i`` is 0."""
        if self.means.dim() == 2:
            if i != 0:
                raise IndexError(f"these Gaussians are one scene; scene {i} does not exist")
            return self
        if self.means.dim() != 3:
            raise ValueError(f"scene() takes one batch dimension; means are {tuple(self.means.shape)}")
        return self._map(lambda t: t[i])

    def to(self, *args, **kwargs) -> "GridGaussians":
        """Move/cast every tensor (``torch.Tensor.to`` arguments)."""
        return self._map(lambda t: t.to(*args, **kwargs))

    def detach(self) -> "GridGaussians":
        return self._map(lambda t: t.detach())

    def rasterize(self, viewmat: Tensor, K: Tensor, width: int, height: int,
                  **kwargs) -> tuple[Tensor, Tensor]:
        """``rasterize`` these Gaussians; K in the renderer's pixel-centre convention.
        ``antialiased`` defaults to the Gaussians' own setting."""
        kwargs.setdefault("antialiased", self.antialiased)
        return rasterize(self.means, self.quats, self.scales, self.opacities, self.sh, viewmat,
                         K, width, height, **kwargs)

    def render(self, camera: StereoCamera, view: str | np.ndarray | Tensor = "left",
               **kwargs) -> tuple[Tensor, Tensor]:
        """Render with a bevgs camera (OpenCV K): ``view`` is "left", "right", "stereo"
        (both, stacked on a new dim before H), or a [..., 4, 4] vertical-to-camera matrix.

        Returns (rgb [..., H, W, 3], alpha [..., H, W]); kwargs go to ``rasterize``.
        """
        if isinstance(view, str):
            mats = {"left": camera.viewmat_left(), "right": camera.viewmat_right(),
                    "stereo": np.stack([camera.viewmat_left(), camera.viewmat_right()])}
            if view not in mats:
                raise ValueError(
                    f"view must be 'left', 'right', 'stereo' or a matrix, got {view!r}")
            view = mats[view]
        V = torch.as_tensor(np.asarray(view) if not isinstance(view, Tensor) else view,
                            dtype=self.means.dtype, device=self.means.device)
        K = torch.as_tensor(opencv_to_pixel_centre_K(camera.K), dtype=self.means.dtype,
                            device=self.means.device)
        if V.dim() > 2:
            # Cameras get their own batch dim, just before the Gaussians' N dim.
            g = replace(self, means=self.means.unsqueeze(-3), quats=self.quats.unsqueeze(-3),
                        scales=self.scales.unsqueeze(-3), opacities=self.opacities.unsqueeze(-2),
                        sh=self.sh.unsqueeze(-4))
            return g.rasterize(V, K, camera.width, camera.height, **kwargs)
        return self.rasterize(V, K, camera.width, camera.height, **kwargs)

"""Planes a + b x + c z over the BEV grid (elevation in cm, x and z in m): their map, their
least-squares fit to a map, the sd of a plane of known covariance, and the inverse-covariance
weighted mean of several (what ``sweep.direct`` and ``sweep.relief`` measure and combine)."""

from __future__ import annotations

import torch

from ..frames import GEOMETRY_GRID


def combine_planes(coefs: torch.Tensor, covs: torch.Tensor):
    """(coef [B, 3], cov [B, 3, 3]) of the inverse-covariance weighted mean of S planes per frame
    (coefs [B, S, 3], covs [B, S, 3, 3]); a plane with a non-finite covariance does not count,
    and a frame with none keeps the first plane with an infinite covariance."""
    usable = torch.isfinite(covs).all(-1).all(-1)  # [B, S]
    eye = torch.eye(3, dtype=torch.float64, device=coefs.device)
    P = torch.linalg.inv(torch.where(usable[..., None, None], covs.double(), eye))
    P = torch.where(usable[..., None, None], P, torch.zeros_like(P))
    total = P.sum(1)
    any_ = usable.any(1)
    cov = torch.linalg.inv(torch.where(any_[:, None, None], total, eye))
    coef = (cov @ (P @ coefs.double()[..., None]).sum(1))[..., 0]
    inf = torch.diag(torch.full((3,), float("inf"), dtype=torch.float64, device=coefs.device))
    return (torch.where(any_[:, None], coef, coefs[:, 0].double()), torch.where(any_[:, None, None], cov, inf))


def plane_map(coef: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] a + b x + c z of coef [B, 3] over ``grid``'s cell centres."""
    x, z = (torch.as_tensor(v, dtype=coef.dtype, device=coef.device) for v in grid.centres())
    return coef[:, 0, None, None] + coef[:, 1, None, None] * x + coef[:, 2, None, None] * z


def plane_fit(values: torch.Tensor, weight: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, 3] float64 (a, b, c): the least-squares plane a + b x + c z of each [B, nz, nx] map
    over ``grid``'s cells, each cell weighted by ``weight`` [B, nz, nx] (a bool mask or
    weights; what a zero-weight cell holds, NaN too, is ignored); zeros for a map with fewer
    than 3 weighted cells."""
    x, z = (torch.as_tensor(v, dtype=torch.float64, device=values.device).reshape(-1) for v in grid.centres())
    A = torch.stack([torch.ones_like(x), x, z], 1)  # [n, 3]
    w = weight.reshape(weight.shape[0], -1).double()
    h = torch.where(w > 0, values.reshape(values.shape[0], -1).double(), torch.zeros_like(w))
    N = torch.einsum("ni,bn,nj->bij", A, w, A)
    enough = (w > 0).sum(1) >= 3
    eye = torch.eye(3, dtype=torch.float64, device=values.device)
    coef = torch.linalg.solve(torch.where(enough[:, None, None], N, eye), torch.einsum("ni,bn->bi", A, w * h))
    return coef * enough[:, None]


def plane_sd_map(cov: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] the sd per cell of ``grid`` of a plane of covariance cov [B, 3, 3]."""
    x, z = (torch.as_tensor(v, dtype=cov.dtype, device=cov.device) for v in grid.centres())
    J = torch.stack([torch.ones_like(x), x, z], -1)
    return torch.einsum("hwi,bij,hwj->bhw", J, cov, J).clamp_min(0).sqrt()

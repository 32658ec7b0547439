"""A temporal source's relative pose refined from the images.

An INS attitude error of a few hundredths of a degree moves a road point by about half a
pixel between two frames (``fx`` ~ 1000), as much as a centimetre of height does: left
alone, it becomes a height error. So before the sweep, the rotation ``R`` of the relative
pose (p_src = R p_ref + T) is corrected by a small rotation ``dR`` (p_src = dR R p_ref + T)
that maximises the agreement of the two views over the road, matched through the prior
surface: the windowed ZNCC (``volume.cost_volume`` at the single hypothesis 0) over the
cells both see, averaged with each cell's texture energy as its weight. Optionally (``fit_plane``) a plane correction a + b x + c z of the prior
(cm; tilts in cm per m) is fitted with it, so that a prior off the road by a centimetre is
not explained as a pitch.

The length of the translation ``T`` is kept: it trades exactly with the road's distance
below the camera (a plane-induced homography holds T / d), so a free T would absorb the
heights the sweep is there to measure. Its vertical part is another matter: an RTK unit's
height drifts by a few millimetres between two frames 0.2 s apart, and 5 mm of it moves the
plane a temporal sweep measures by about 2 cm; with the horizontal travel (known to a couple
of millimetres in 1.7 m) fixing T's length, the vertical part is seen by the homography apart
from the road's distance. ``vertical`` (on by default) fits it too: the source camera moved
by ``vertical_mm`` along the vertical frame's up axis, p_src = dR R p_ref + T - dz R up.

Adam on the correction (degrees; the plane in cm), the step decaying over the iterations,
the images blurred for the first half (a wider basin), sharp for the second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, Grid
from .volume import cost_volume

#: Iterations of the refinement, and the first step (deg; cm for the plane).
DEFAULT_ITERATIONS = 40
DEFAULT_STEP_DEG = 0.02
#: First step (mm) of the vertical translation's correction.
DEFAULT_STEP_MM = 0.5
#: BEV samples per cell and axis, and the ZNCC window (cells), of the refinement's objective.
POSE_FINE = 2
POSE_WINDOW = 3


@dataclass
class PoseRefinement:
    """The refined relative pose of one temporal source and what the refinement saw."""

    R: torch.Tensor  # [B, 3, 3] refined rotation (p_src = R p_ref + T)
    correction_deg: torch.Tensor  # [B, 3] rotation vector of dR (deg, source camera axes x, y, z)
    plane_cm: torch.Tensor  # [B, 3] plane correction of the prior (a cm, b, c cm/m); zeros unless fitted
    score_before: torch.Tensor  # [B] mean ZNCC over the road at the INS pose
    score_after: torch.Tensor  # [B] ... at the refined pose
    T: torch.Tensor  # [B, 3] refined translation (m): the INS's, less the vertical correction
    vertical_mm: torch.Tensor  # [B] the source camera's vertical correction (mm, up); zeros unless fitted


def rotation_from_vector(w: torch.Tensor) -> torch.Tensor:
    """[B, 3] rotation vectors (rad) -> [B, 3, 3] rotations (the matrix exponential)."""
    zero = torch.zeros_like(w[:, 0])
    skew = torch.stack([torch.stack([zero, -w[:, 2], w[:, 1]], -1), torch.stack([w[:, 2], zero, -w[:, 0]], -1),
                        torch.stack([-w[:, 1], w[:, 0], zero], -1)], 1)
    return torch.linalg.matrix_exp(skew)


def plane_map(plane_cm: torch.Tensor, grid: Grid) -> torch.Tensor:
    """[B, 3] (a cm, b, c cm/m) -> [B, nz, nx] cm: a + b (x - x0) + c (z - z0), about the grid's centre."""
    x, z = (torch.as_tensor(v, dtype=plane_cm.dtype, device=plane_cm.device) for v in grid.centres())
    x, z = x - x.mean(), z - z.mean()
    return plane_cm[:, 0, None, None] + plane_cm[:, 1, None, None] * x + plane_cm[:, 2, None, None] * z


def _road_score(reference, source, K, R_vert2cam, source_K, R, T, prior_cm, grid, fine, window):
    """[B] the cells' ZNCC matched through ``prior_cm``, averaged over the cells both views see
    with their texture energy as weights (flat patches, whose ZNCC is noise, count little)."""
    vol = cost_volume(reference, [source], K, R_vert2cam, source_K[:, None], R[:, None], T[:, None], prior_cm,
                      prior_cm.new_zeros(1), grid, fine, window)
    w = vol.energy[:, 0, 0] * vol.valid[:, 0, 0].to(vol.score.dtype)
    return (vol.score[:, 0, 0] * w).sum((1, 2)) / w.sum((1, 2)).clamp_min(1e-12)


def refine_rotation(
    reference: torch.Tensor,  # [B, C, H, W] the reference (left) image
    source: torch.Tensor,  # [B, C, H_s, W_s] the temporal source's image
    K: torch.Tensor,  # [B, 3, 3]
    R_vert2cam: torch.Tensor,  # [B, 3, 3]
    source_K: torch.Tensor,  # [B, 3, 3]
    R: torch.Tensor,  # [B, 3, 3] INS relative rotation, reference camera -> source camera
    T: torch.Tensor,  # [B, 3] m
    prior_cm: torch.Tensor,  # [B, nz, nx] the surface the road is matched through
    grid: Grid = GEOMETRY_GRID,
    iterations: int = DEFAULT_ITERATIONS,
    step_deg: float = DEFAULT_STEP_DEG,
    fit_plane: bool = False,
    fine: int = POSE_FINE,
    window: int = POSE_WINDOW,
    vertical: bool = True,
    step_mm: float = DEFAULT_STEP_MM,
) -> PoseRefinement:
    """Refine the rotation of a temporal source's relative pose, and with ``vertical`` its
    translation's vertical part (see the module docstring). The images and poses are treated
    as constants; the result carries no gradient."""
    reference, source = reference.detach().float(), source.detach().float()
    K, R_vert2cam, source_K = K.detach().float(), R_vert2cam.detach().float(), source_K.detach().float()
    R, T, prior_cm = R.detach().float(), T.detach().float(), prior_cm.detach().float()
    B = reference.shape[0]
    args = (K, R_vert2cam, source_K)
    blur = lambda im: F.avg_pool2d(F.pad(im, (1, 1, 1, 1), mode="replicate"), 3, stride=1)  # noqa: E731
    w = torch.zeros(B, 3, requires_grad=True)
    plane = torch.zeros(B, 3, requires_grad=fit_plane)
    dz = torch.zeros(B, requires_grad=vertical)
    # the vertical frame's up axis (-y) in the source camera: T moves by -dz R up
    up = (R @ R_vert2cam @ torch.tensor([0.0, -1.0, 0.0]))  # [B, 3]
    steps = [(w, step_deg)] + ([(plane, step_deg)] if fit_plane else []) + ([(dz, step_mm)] if vertical else [])
    opt = torch.optim.Adam([{"params": [t], "lr": lr, "initial": lr} for t, lr in steps])
    with torch.no_grad():
        before = _road_score(reference, source, *args, R, T, prior_cm, grid, fine, window)
        blurred = blur(reference), blur(source)
    with torch.enable_grad():
        for it in range(iterations):
            for g in opt.param_groups:  # cosine decay to a twentieth
                g["lr"] = g["initial"] * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * it / max(iterations - 1, 1))))
            sharp = it >= iterations // 2
            ref_i, src_i = (reference, source) if sharp else blurred
            Rc = rotation_from_vector(torch.deg2rad(w)) @ R
            prior = prior_cm + plane_map(plane, grid) if fit_plane else prior_cm
            Tc = T - 1e-3 * dz[:, None] * up
            score = _road_score(ref_i, src_i, *args, Rc, Tc, prior, grid, fine, window)
            opt.zero_grad()
            (-score.sum()).backward()
            opt.step()
    with torch.no_grad():
        w_final, plane_final, dz_final = w.detach().clone(), plane.detach().clone(), dz.detach().clone()
        Rc = rotation_from_vector(torch.deg2rad(w_final)) @ R
        prior = prior_cm + plane_map(plane_final, grid) if fit_plane else prior_cm
        Tc = T - 1e-3 * dz_final[:, None] * up
        after = _road_score(reference, source, *args, Rc, Tc, prior, grid, fine, window)
        # never worse than the INS: keep its pose where the images do not agree better
        worse = after < before
        Rc = torch.where(worse[:, None, None], R, Rc)
        Tc = torch.where(worse[:, None], T, Tc)
        w_final[worse] = 0
        plane_final[worse] = 0
        dz_final[worse] = 0
        after = torch.where(worse, before, after)
    return PoseRefinement(Rc, w_final, plane_final, before, after, Tc, dz_final)

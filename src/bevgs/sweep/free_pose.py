"""What a free (temporal) source's pose corrections are, what holds them, and the road they are
aligned on.

The direct alignment (``direct.align_plane``) aligns a temporal source's camera height, heading
and lateral position relative to its INS record with the plane (``POSE_PARAMETERS`` per
source), each held by a Gaussian prior of what the records can be off by between two frames
(``POSE_PRIOR_SD``, ``pose_prior``), on more road than the grid (``pose_roi``).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from ..frames import GEOMETRY_GRID

#: Pose corrections aligned per free (temporal) source: its camera's height, heading and
#: lateral position.
POSE_PARAMETERS = 3
#: The prior sd of those corrections (cm, mrad, cm): what an RTK-grade INS/GNSS solution is off
#: by between two frames 0.2 s apart, its errors drifting as first-order Gauss-Markov processes
#: (the relative sd is sigma sqrt(2 (1 - exp(-0.2 / 10))) = 0.2 sigma of the absolute one);
#: measured on the test split against the same drives written with exact records (72 frame
#: pairs): 0.38 cm vertical, 0.37 mrad of heading, 0.55 cm lateral (the heading's error through
#: the INS's lever arm). The height's correction trades against the plane's tilt (both move the
#: source's pixels about as 1 / distance), so each is held to what the records can be off by.
#: On the tuning split (``data/tx_tune``, 30 frames, the shipped model on the plane) these sds
#: times 0.7 / 1 / 1.5 gave 1.014 / 1.010 / 1.038 cm for ``prev`` and 0.607 / 0.606 / 0.620 for
#: ``next``; free, as before, 1.443 and 0.658.
POSE_PRIOR_SD = (0.40, 0.35, 0.55)
#: The road a free view's plane and pose are aligned on: the grid widened to this half-width
#: (m) either side of the camera and this far ahead (m). A camera's height correction moves
#: the source's pixels about as the plane raised and tilted about the source's footprint does;
#: what tells them apart is how the road's points away from the middle spread sideways (a
#: plane's change does, the height's does not), so the wider the road seen, the better the
#: pose is found. The plane's checks (``direct.MAX_SHIFT_CM``, constrained) stay on the grid.
#: Measured on the tuning split (``data/tx_tune``, shipped model on the plane, RTK records):
#: ``prev`` 1.010 cm on the grid alone, 0.654 at 2.5 m, 0.637 at 2.5 m and 10 m ahead, 0.623
#: at 3.5 m and 10 m; ``next`` 0.606 -> 0.513 (2.5 m, 10 m). The stereo partner has no pose to
#: align and aligns on the grid (``right`` at 2.5 m / 10 m: 0.369 against 0.365 cm).
POSE_ROI_HALF_WIDTH_M = 2.5
POSE_ROI_Z_MAX_M = 10.0


def pose_roi(grid=GEOMETRY_GRID):
    """The road a free view is aligned on: ``grid`` widened to ``POSE_ROI_HALF_WIDTH_M`` either
    side and ahead to ``POSE_ROI_Z_MAX_M`` (never narrowed), in cells of the grid's size."""
    x_min = min(grid.x_min, -POSE_ROI_HALF_WIDTH_M)
    x_max = max(grid.x_max, POSE_ROI_HALF_WIDTH_M)
    z_max = max(grid.z_max, POSE_ROI_Z_MAX_M)
    return dataclasses.replace(grid, x_min=x_min, nx=math.ceil(round((x_max - x_min) / grid.cell, 6)),
                               nz=math.ceil(round((z_max - grid.z_min) / grid.cell, 6)))


def pose_prior(n_free: int) -> torch.Tensor:
    """[3 + n_free] the prior precision of each parameter (per unit variance of the residuals'
    noise, ``direct.SD_SCALE`` times their sd): none on the plane, 1 / ``POSE_PRIOR_SD``^2 on each free
    view's height, heading and lateral corrections."""
    sd = torch.tensor(POSE_PRIOR_SD, dtype=torch.float64)
    return torch.cat([torch.zeros(3, dtype=torch.float64), (sd ** -2).repeat(n_free // POSE_PARAMETERS)])


def heading_turn(psi: torch.Tensor):
    """(R, dR/dpsi) of a turn by psi (rad) about the vertical frame's y axis."""
    c, s = torch.cos(psi), torch.sin(psi)
    one, zero = torch.ones_like(c), torch.zeros_like(c)
    R = torch.stack([torch.stack([c, zero, s]), torch.stack([zero, one, zero]), torch.stack([-s, zero, c])])
    dR = torch.stack([torch.stack([-s, zero, c]), torch.stack([zero, zero, zero]), torch.stack([-c, zero, -s])])
    return R, dR

"""The Gaussians' colour coefficients outside the renderer (NumPy): degree-1 SH turned with
the Gaussians, and the colour they show along one direction.

Both use the renderer's basis (``_project.sh_basis``: SH_C0 for the DC term, then
SH_C1 (-y, z, -x) for degree 1), so a map built from Gaussians moved between frames shows
the colours the renderer would show.
"""

from __future__ import annotations

import numpy as np

from ._project import SH_C0, SH_C1


def rotate_sh_degree1(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """SH coefficients [N, K, 3] of Gaussians moved by rotation R (old -> new frame).

    The degree-1 band is C1 (-y c1 + z c2 - x c3) = C1 d . v with v = (-c3, -c1, c2): v turns
    like a direction. Higher bands are dropped (the models predict degree 1).
    """
    out = sh[:, : min(sh.shape[1], 4)].copy()
    if out.shape[1] == 4:
        v = np.stack([-out[:, 3], -out[:, 1], out[:, 2]], axis=1)  # [N, 3 (xyz), 3 (rgb)]
        v = np.einsum("ij,njc->nic", R, v)
        out[:, 1], out[:, 2], out[:, 3] = -v[:, 1], v[:, 2], -v[:, 0]
    return out


def sh_colour(sh: np.ndarray, direction=(0.0, 0.0, -1.0)) -> np.ndarray:
    """[..., 3] colour in [0, 1] of SH coefficients [..., K, 3] seen along ``direction`` (in
    the coefficients' frame; degree 0 and 1 are used)."""
    c = SH_C0 * sh[..., 0, :] + 0.5
    if sh.shape[-2] >= 4:
        x, y, z = direction
        c = c + SH_C1 * (-y * sh[..., 1, :] + z * sh[..., 2, :] - x * sh[..., 3, :])
    return np.clip(c, 0.0, 1.0)

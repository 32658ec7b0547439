"""PLY export/import in the standard 3DGS layout, so any 3DGS viewer opens bevgs output.

One ``vertex`` element, binary little-endian float32 properties in this order:
``x y z``, ``f_dc_0..2`` (SH degree 0, RGB), ``f_rest_*`` (the higher SH coefficients,
channel-major: all of R, then G, then B), ``opacity`` (logit), ``scale_0..2`` (log),
``rot_0..3`` (quaternion wxyz). This is the layout of the original 3DGS code and of
gsplat's exporter (without the unused normals).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from ..fileio import atomic_open
from .gaussians import GridGaussians

#: Opacities are clamped to [eps, 1 - eps] before the logit, so 1.0 stays finite.
OPACITY_EPS = 1e-6


def save_ply(path: str | Path, gaussians: GridGaussians) -> None:
    """Write unbatched Gaussians (means [N, 3], ...) as a 3DGS PLY (atomically)."""
    g = gaussians.detach().to("cpu", torch.float64)
    if g.means.dim() != 2:
        raise ValueError(f"save_ply takes one scene (means [N, 3]); got {tuple(g.means.shape)}; "
                         "index the batch first")
    n, k = g.sh.shape[0], g.sh.shape[1]
    dc = g.sh[:, 0, :].numpy()
    rest = g.sh[:, 1:, :].transpose(1, 2).reshape(n, 3 * (k - 1)).numpy()  # channel-major
    op = g.opacities.numpy().clip(OPACITY_EPS, 1 - OPACITY_EPS)
    columns = ([("x", g.means[:, 0]), ("y", g.means[:, 1]), ("z", g.means[:, 2])]
               + [(f"f_dc_{i}", dc[:, i]) for i in range(3)]
               + [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
               + [("opacity", np.log(op) - np.log1p(-op))]
               + [(f"scale_{i}", np.log(g.scales[:, i].numpy())) for i in range(3)]
               + [(f"rot_{i}", g.quats[:, i]) for i in range(4)])
    data = np.empty(n, dtype=[(name, "<f4") for name, _ in columns])
    for name, values in columns:
        data[name] = np.asarray(values, dtype=np.float64)
    ply = PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<")
    with atomic_open(path, "wb") as f:
        ply.write(f)


def load_ply(path: str | Path) -> GridGaussians:
    """Read a 3DGS PLY (from bevgs or any 3DGS trainer) -> float32 ``GridGaussians``."""
    path = Path(path)
    try:
        v = PlyData.read(str(path))["vertex"]
    except KeyError:
        raise ValueError(f"{path}: no 'vertex' element; not a 3DGS PLY") from None
    names = v.data.dtype.names
    need = ["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
            "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    missing = [p for p in need if p not in names]
    if missing:
        raise ValueError(f"{path}: missing 3DGS properties {missing}")
    n_rest = len([p for p in names if p.startswith("f_rest_")])
    if n_rest % 3 != 0:
        raise ValueError(f"{path}: {n_rest} f_rest_* properties is not a multiple of 3")

    def col(name: str) -> np.ndarray:
        return np.asarray(v[name], dtype=np.float64)

    n = len(v.data)
    dc = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=-1)[:, None, :]
    rest = np.stack([col(f"f_rest_{i}") for i in range(n_rest)], axis=-1) if n_rest else \
        np.zeros((n, 0))
    rest = rest.reshape(n, 3, n_rest // 3).transpose(0, 2, 1)
    sh = np.concatenate([dc, rest], axis=1)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    return GridGaussians(
        means=t(np.stack([col("x"), col("y"), col("z")], axis=-1)),
        quats=t(np.stack([col(f"rot_{i}") for i in range(4)], axis=-1)),
        scales=t(np.exp(np.stack([col(f"scale_{i}") for i in range(3)], axis=-1))),
        opacities=t(1.0 / (1.0 + np.exp(-col("opacity")))),
        sh=t(sh),
    )

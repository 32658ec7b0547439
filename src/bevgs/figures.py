"""Figures of the road: the ROI grid over the image, elevation maps, the 3D surface.

Used by ``bevgs inspect`` (calibration checks) and ``bevgs reconstruct`` (maps of a
prediction). Map figures are drawn in metric vertical-frame axes, far at the top.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .fileio import atomic_save_figure
from .frames import GEOMETRY_GRID, REF_PLANE_Y, StereoCamera


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def roi_grid_lines(camera: StereoCamera, elevation_cm: np.ndarray | None = None, step: int = 8,
                   right: bool = False):
    """Image polylines [(u [n], v [n])] of the ROI grid lines (every ``step`` cells and the
    border), on the plane y = 1.1 or on a given elevation map [164, 64] (NaN = unknown)."""
    g = GEOMETRY_GRID
    x, z = g.centres()
    h = np.zeros(g.shape) if elevation_cm is None else np.asarray(elevation_cm, np.float64)
    y = REF_PLANE_Y - h / 100.0
    pts = np.stack([x, y, z], axis=-1)
    rows = sorted(set(range(0, g.nz, step)) | {g.nz - 1})
    cols = sorted(set(range(0, g.nx, step)) | {g.nx - 1})
    uv, d = camera.project_vertical(pts, right=right)
    uv[~(d > 0)] = np.nan  # NaN (unknown elevation, behind the camera) breaks a line
    return [(uv[i, :, 0], uv[i, :, 1]) for i in rows] + [(uv[:, j, 0], uv[:, j, 1]) for j in cols]


def roi_overlay_figure(image: np.ndarray, camera: StereoCamera, elevation_cm=None, title: str = "", right=False):
    """The image with the projected ROI grid drawn on it."""
    plt = _plt()
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(w / 100, h / 100), dpi=100)
    ax.imshow(image)
    for u, v in roi_grid_lines(camera, elevation_cm, right=right):
        ax.plot(u, v, "-", color="#00e5ff", lw=0.8)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    return fig


def elevation_extent(scale: float = 1.0):
    """imshow extent (x left/right, z near/far) of a [164, 64] map with row 0 far;
    ``scale`` stretches the grid (a camera at another height, see ``infer.reconstruct``)."""
    g = GEOMETRY_GRID
    return tuple(scale * v for v in (g.x_min, g.x_max, g.z_min, g.z_max))


def plot_elevation(ax, elevation_cm, mask=None, vmin=-5.0, vmax=5.0, cmap="viridis", label="elevation (cm)",
                   scale: float = 1.0):
    """Draw a [164, 64] map on ``ax`` in metric vertical-frame axes (far at the top)."""
    e = np.array(elevation_cm, dtype=np.float64)
    if mask is not None:
        e = np.where(mask, e, np.nan)
    im = ax.imshow(e, extent=elevation_extent(scale), origin="upper", cmap=cmap, vmin=vmin, vmax=vmax)
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.figure.colorbar(im, ax=ax, label=label, fraction=0.08)
    return im


def elevation_figure(maps: list[tuple[str, np.ndarray, np.ndarray | None]], vmin=None, vmax=None, cmap="viridis"):
    """Side-by-side elevation maps: [(title, map, mask)]."""
    plt = _plt()
    vals = np.concatenate([np.asarray(m)[mk] if mk is not None else np.asarray(m).ravel() for _, m, mk in maps])
    vals = vals[np.isfinite(vals)]
    if vmin is None:
        vmin, vmax = (float(np.percentile(vals, 1)), float(np.percentile(vals, 99))) if len(vals) else (-5, 5)
    fig, axes = plt.subplots(1, len(maps), figsize=(3.2 * len(maps), 5.5), squeeze=False)
    for ax, (title, m, mk) in zip(axes[0], maps):
        plot_elevation(ax, m, mk, vmin, vmax, cmap)
        ax.set_title(title)
    fig.tight_layout()
    return fig


def map_figure(path: Path, values: np.ndarray, title: str, label: str, cmap="viridis", vmin=None, vmax=None,
               scale: float = 1.0):
    """Save a colour map of a [164, 64] map with a colour bar (cm) and a 1 m scale bar;
    ``scale`` (m per grid metre) is the grid's stretch for a camera at another height."""
    plt = _plt()
    finite = values[np.isfinite(values)]
    if vmin is None:
        vmin, vmax = (float(np.percentile(finite, 1)), float(np.percentile(finite, 99))) if finite.size else (0, 1)
    fig, ax = plt.subplots(figsize=(3.6, 6.0))
    plot_elevation(ax, values, None, vmin, vmax, cmap, label, scale)
    g = GEOMETRY_GRID
    x0, z0 = scale * g.x_min + 0.1, scale * g.z_min + 0.15
    ax.plot([x0, x0 + 1.0], [z0, z0], "w-", lw=4)
    ax.plot([x0, x0 + 1.0], [z0, z0], "k-", lw=2)
    ax.text(x0 + 0.5, z0 + 0.08, "1 m", ha="center", color="k", fontsize=8,
            bbox=dict(facecolor="white", alpha=0.7, lw=0))
    ax.set_title(title)
    atomic_save_figure(path, fig)
    plt.close(fig)


def surface_figure(path: Path, elevation_cm: np.ndarray, title: str = "reconstructed surface", scale: float = 1.0):
    """Save a 3D surface plot of the elevation map (vertical exaggeration stated on the axis)."""
    plt = _plt()
    x, z = GEOMETRY_GRID.centres()
    x, z = x * scale, z * scale
    fig = plt.figure(figsize=(7, 5))
    ax = fig.add_subplot(projection="3d")
    e = np.where(np.isfinite(elevation_cm), elevation_cm, np.nan)
    ax.plot_surface(x, z, e, cmap="viridis", linewidth=0, antialiased=True, rstride=2, cstride=2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m, forward)")
    ax.set_zlabel("elevation (cm)")
    ax.set_box_aspect((1.92, 4.92, 1.2))  # the same shape at every scale
    ax.view_init(elev=35, azim=-120)
    ax.set_title(title)
    atomic_save_figure(path, fig)
    plt.close(fig)

"""What a reconstruction writes: maps, figures, novel views and the fly-forward video."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from .frames import GEOMETRY_GRID, REF_PLANE_Y, StereoCamera, rigid
from .io import atomic_open, atomic_save_figure, atomic_save_image, atomic_save_npy

BEV_PIXELS_PER_M = 200.0  # bird's-eye render resolution
BEV_DISTANCE = 20.0  # m above the road (near-orthographic)


def visible_cells(camera: StereoCamera, elevation_cm: np.ndarray) -> np.ndarray:
    """[164, 64] bool: cells whose centre, at the given elevation, projects into the image."""
    x, z = GEOMETRY_GRID.centres()
    y = REF_PLANE_Y - np.asarray(elevation_cm, np.float64) / 100.0
    uv, d = camera.project_vertical(np.stack([x, y, z], -1))
    return (d > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= camera.width - 0.5) & \
        (uv[..., 1] >= -0.5) & (uv[..., 1] <= camera.height - 0.5)


def save_map(path: Path, values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Save a [164, 64] float32 map (cm) with NaN outside ``mask``."""
    out = np.asarray(values, dtype=np.float32).copy()
    if mask is not None:
        out[~mask] = np.nan
    atomic_save_npy(path, out)
    return out


def map_figure(path: Path, values: np.ndarray, title: str, label: str, cmap="viridis", vmin=None, vmax=None,
               scale: float = 1.0):
    """A colour map of a [164, 64] map with a colour bar (cm) and a 1 m scale bar;
    ``scale`` (m per grid metre) is the grid's stretch for a camera at another height."""
    import matplotlib.pyplot as plt

    from .viz import plot_elevation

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
    """A 3D surface plot of the elevation map (vertical exaggeration stated on the axis)."""
    import matplotlib.pyplot as plt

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


# ------------------------------------------------------------------ novel views


def forward_viewmat(camera: StereoCamera, distance: float, lift: float = 0.0) -> np.ndarray:
    """[4, 4] vertical frame -> the left camera moved ``distance`` m forward along z
    (and ``lift`` m up), same attitude: the car driving ahead."""
    return camera.viewmat_left() @ rigid(np.eye(3), [0.0, lift, -distance])


def birds_eye_camera() -> tuple[StereoCamera, np.ndarray]:
    """A camera high above the ROI looking straight down (far edge at the top)."""
    g = GEOMETRY_GRID
    width = int(round((g.x_max - g.x_min + 0.2) * BEV_PIXELS_PER_M))
    height = int(round((g.z_max - g.z_min + 0.2) * BEV_PIXELS_PER_M))
    f = BEV_PIXELS_PER_M * BEV_DISTANCE
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    R = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # cam x = x, cam y = -z, cam z = y (down)
    centre = np.array([(g.x_min + g.x_max) / 2, REF_PLANE_Y - BEV_DISTANCE, (g.z_min + g.z_max) / 2])
    view = rigid(R, -R @ centre)
    return StereoCamera(K, R, 0.0, width, height), view


def render_view(gaussians, camera: StereoCamera, viewmat: np.ndarray, backend: str = "auto",
                background: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(rgb [H, W, 3] float in [0, 1], alpha [H, W]) of one view."""
    with torch.no_grad():
        bg = torch.full((3,), background, dtype=gaussians.means.dtype)
        rgb, alpha = gaussians.render(camera, view=viewmat, backend=backend, background=bg)
    return rgb.clamp(0, 1).cpu().numpy(), alpha.cpu().numpy()


def fly_forward(gaussians, camera: StereoCamera, path_mp4: Path, path_gif: Path, distance: float = 4.0,
                frames: int = 40, fps: int = 12, backend: str = "auto", progress=None) -> None:
    """A video of the camera driving ``distance`` m forward over the reconstructed patch."""
    import imageio.v2 as imageio

    images = []
    for k in range(frames):
        rgb, _ = render_view(gaussians, camera, forward_viewmat(camera, distance * k / max(frames - 1, 1)), backend)
        images.append((rgb * 255 + 0.5).astype(np.uint8))
        if progress:
            progress(k + 1, frames)
    h, w = images[0].shape[:2]
    pad = [(img if (h % 2 == 0 and w % 2 == 0) else img[: h - h % 2, : w - w % 2]) for img in images]
    # ffmpeg writes by file name: write a temporary file beside the target, then rename
    path_mp4.parent.mkdir(parents=True, exist_ok=True)
    tmp_mp4 = path_mp4.with_name(f".{path_mp4.name}.partial.mp4")
    imageio.mimwrite(tmp_mp4, pad, fps=fps, codec="libx264", quality=7, macro_block_size=2)
    tmp_mp4.replace(path_mp4)
    from PIL import Image

    frames_pil = [Image.fromarray(img) for img in images]
    with atomic_open(path_gif, "wb") as f:
        frames_pil[0].save(f, format="GIF", save_all=True, append_images=frames_pil[1:],
                           duration=int(1000 / fps), loop=0)


def save_render(path: Path, rgb: np.ndarray) -> None:
    atomic_save_image(path, rgb)

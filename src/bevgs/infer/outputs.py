"""What a reconstruction writes besides its figures (``bevgs.figures``): the maps, the
novel-view cameras and renders, and the fly-forward video."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..fileio import atomic_open, atomic_save_image, atomic_save_npy, write_error
from ..frames import GEOMETRY_GRID, REF_PLANE_Y, StereoCamera, rigid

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
    try:
        imageio.mimwrite(tmp_mp4, pad, fps=fps, codec="libx264", quality=7, macro_block_size=2)
        tmp_mp4.replace(path_mp4)
    except OSError as e:  # no partial video is left behind
        tmp_mp4.unlink(missing_ok=True)
        raise write_error(path_mp4, e) from None
    except BaseException:
        tmp_mp4.unlink(missing_ok=True)
        raise
    from PIL import Image

    frames_pil = [Image.fromarray(img) for img in images]
    with atomic_open(path_gif, "wb") as f:
        frames_pil[0].save(f, format="GIF", save_all=True, append_images=frames_pil[1:],
                           duration=int(1000 / fps), loop=0)


def save_render(path: Path, rgb: np.ndarray) -> None:
    atomic_save_image(path, rgb)

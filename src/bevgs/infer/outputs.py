"""What a reconstruction writes besides its figures (``bevgs.figures``): the maps, the
novel-view cameras and renders, and the fly-forward video."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..fileio import atomic_open, atomic_save_image, atomic_save_npy, write_error
from ..frames import ELEVATION_RANGE_CM, GEOMETRY_GRID, REF_PLANE_Y, StereoCamera, rigid, vert2cam
from ..validate import LIMITS, InputError, Range

BEV_PIXELS_PER_M = 200.0  # bird's-eye render resolution
BEV_DISTANCE = 20.0  # m above the road (near-orthographic)


def visible_cells(camera: StereoCamera, elevation_cm: np.ndarray) -> np.ndarray:
    """[164, 64] bool: cells whose centre, at the given elevation, projects into the image."""
    x, z = GEOMETRY_GRID.centres()
    y = REF_PLANE_Y - np.asarray(elevation_cm, np.float64) / 100.0
    uv, d = camera.project_vertical(np.stack([x, y, z], -1))
    return (d > 0) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= camera.width - 0.5) & \
        (uv[..., 1] >= -0.5) & (uv[..., 1] <= camera.height - 0.5)


class ResultError(InputError):
    """A prediction with no valid cell (or a model whose output is not an elevation): the
    message says why, so that no run ends with an all-NaN map and status 0."""


#: A model's elevation output (cm, model world) outside this is not a road's: the model is broken.
#: bevgs models predict within about ``frames.ELEVATION_RANGE_CM`` of their plane prior.
MODEL_ELEVATION = Range(-100.0, 100.0, "cm", "a road within 1 m of the plane below the camera")
#: Largest uncertainty (cm) a model may output.
MODEL_UNCERTAINTY = Range(0.0, 1000.0, "cm", "a spread of the offset bins")
#: Camera pitches scanned for the range that sees the road region (deg, ``LIMITS['camera_pitch_deg']``).
PITCH_SCAN_STEP_DEG = 0.25


def camera_attitude_deg(camera: StereoCamera) -> tuple[float, float]:
    """(pitch, roll) in degrees of ``camera.R_vert2cam`` = Rz(roll) Rx(pitch) (``frames.vert2cam``)."""
    R = np.asarray(camera.R_vert2cam, dtype=np.float64)
    return float(np.degrees(np.arctan2(R[2, 1], R[2, 2]))), float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))


def visible_pitch_range(camera: StereoCamera) -> tuple[tuple[float, float] | None, tuple[float, float] | None]:
    """((lo, hi) deg: the pitches at which part of the flat road region is in the image,
    (lo, hi): those at which all of it is), for this camera's K, size and roll; None for none."""
    _, roll = camera_attitude_deg(camera)
    rng = LIMITS["camera_pitch_deg"]
    some, every = [], []
    flat = np.zeros(GEOMETRY_GRID.shape)
    for p in np.arange(rng.lo + PITCH_SCAN_STEP_DEG, rng.hi + 1e-9, PITCH_SCAN_STEP_DEG):
        cam = StereoCamera(camera.K, vert2cam(np.radians(p), np.radians(roll)), 0.0, camera.width, camera.height)
        seen = visible_cells(cam, flat)
        if seen.any():
            some.append(float(p))
        if seen.all():
            every.append(float(p))
    span = lambda v: (min(v), max(v)) if v else None  # noqa: E731
    return span(some), span(every)


def check_prediction(elevation_cm: np.ndarray, uncertainty_cm: np.ndarray, camera: StereoCamera, source=None,
                     gaussians=None) -> tuple[np.ndarray, dict]:
    """Check one prediction (model world: cm, the camera at the network input size) ->
    (valid [164, 64] bool: finite and seen by the camera, {how much is valid}).

    Raises ``ResultError`` naming ``source`` (the image) when the model's output is not an
    elevation (NaN, inf, or far outside ``MODEL_ELEVATION``: a broken model file or ONNX
    graph; the Gaussians' colours too, for a full model), or when no cell is valid: the road
    region is not in the image at this camera's pitch (the message gives the pitches that
    see it). ``reconstruct`` and ``map`` (every frame) both check here."""
    src = f"{source}: " if source else ""
    e = np.asarray(elevation_cm, dtype=np.float64)
    u = np.asarray(uncertainty_cm, dtype=np.float64)
    n = e.size
    with np.errstate(invalid="ignore"):
        bad_e = ~np.isfinite(e)
        far = ~bad_e & ~((e >= MODEL_ELEVATION.lo) & (e <= MODEL_ELEVATION.hi))
        bad_u = ~(np.isfinite(u) & (u >= MODEL_UNCERTAINTY.lo) & (u <= MODEL_UNCERTAINTY.hi))
    lo, hi = ELEVATION_RANGE_CM
    broken = "the model file (or ONNX graph) is broken or not a bevgs predictor; export it again"
    if bad_e.any() or far.any():
        worst = e[far][np.argmax(np.abs(e[far]))] if far.any() else None
        what = (f"not finite (NaN or inf) in {int(bad_e.sum())} of {n} cells" if bad_e.any() else
                f"outside {MODEL_ELEVATION.text()} in {int(far.sum())} of {n} cells (up to {worst:.3g} cm)")
        raise ResultError(f"{src}the model's elevation output is {what}; a bevgs model predicts elevations "
                          f"within about [{lo:g}, {hi:g}] cm of its plane prior, so this is no road: {broken}")
    if bad_u.any():
        raise ResultError(f"{src}the model's uncertainty output is not {MODEL_UNCERTAINTY.text()} in "
                          f"{int(bad_u.sum())} of {n} cells: {broken}")
    if gaussians is not None:
        for name in ("sh", "means"):
            t = getattr(gaussians, name, None)
            if t is not None and not bool(torch.isfinite(t).all()):
                raise ResultError(f"{src}the model's Gaussian {'colours (SH)' if name == 'sh' else 'centres'} "
                                  f"hold NaN or inf values: {broken}")
    seen = visible_cells(camera, e)
    valid = seen
    if not valid.any():
        pitch, roll = camera_attitude_deg(camera)
        some, every = visible_pitch_range(camera)
        works = ("no pitch in the accepted range sees it with this K: check K, width and height" if some is None else
                 f"with this camera's K and roll the road region is in the image at pitches from {some[0]:.2f} to "
                 f"{some[1]:.2f} deg" + (f" (all of it from {every[0]:.2f} to {every[1]:.2f} deg)" if every else ""))
        raise ResultError(f"{src}no cell of the road region (z {GEOMETRY_GRID.z_min:.2f}-{GEOMETRY_GRID.z_max:.2f} m "
                          f"ahead, x {GEOMETRY_GRID.x_min:.2f}..{GEOMETRY_GRID.x_max:.2f} m, scaled with the camera "
                          f"height) is in the image at camera pitch {pitch:.2f} deg (roll {roll:.2f} deg, positive "
                          f"pitch = looking down): the map would be empty; {works}")
    k = int(valid.sum())
    outside = int((valid & ((e <= lo) | (e >= hi))).sum())
    validity = {"cells": n, "valid": k, "share": round(k / n, 4), "outside_image": int((~seen).sum()),
                "outside_trained_range": outside,
                "meaning": "valid: finite and its centre in the image; outside_trained_range: valid cells "
                           f"outside [{lo:g}, {hi:g}] cm, the elevations the model was trained on"}
    return valid, validity


def validity_note(validity: dict) -> str | None:
    """One line on a partly valid map (None when every cell is valid and within the trained range)."""
    if not validity:
        return None
    parts = []
    if validity["valid"] < validity["cells"]:
        parts.append(f"{validity['valid']} of {validity['cells']} cells valid ({100 * validity['share']:.1f} %): "
                     f"{validity['outside_image']} lie outside the image (NaN in the map)")
    if validity["outside_trained_range"]:
        lo, hi = ELEVATION_RANGE_CM
        parts.append(f"{validity['outside_trained_range']} valid cell(s) outside the trained range [{lo:g}, {hi:g}] cm")
    return "; ".join(parts) or None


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

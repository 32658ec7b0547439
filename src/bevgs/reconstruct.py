"""Reconstruct the road ahead from one image: ``bevgs reconstruct IMAGE --out DIR``.

Writes into DIR:

* ``elevation.npy`` [164, 64] float32 cm (NaN where the cell is not seen), ``elevation.png``
  (colour map with scale bar), ``surface.png`` (3D surface plot);
* ``uncertainty.npy`` / ``uncertainty.png``: each cell's spread of the offset-bin
  distribution (cm);
* ``gaussians.ply``: the grid Gaussians in the standard 3DGS layout (full models);
* ``render_left.png`` (the input view), ``render_right.png`` (the right camera),
  ``render_bev.png`` (bird's-eye view), ``render_next.png`` (the next frame, 0.2 s ahead),
  with the real right/next images beside them when given;
* ``fly_forward.mp4`` and ``fly_forward.gif``: the camera driving over the patch;
* ``summary.json``: timings, model, preset, camera, what was written.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .camera_file import CameraFileError, CameraSpec, plan_view
from .config import Config
from .frames import REF_PLANE_Y, StereoCamera, scale_intrinsics, vert2cam
from .io import atomic_write_text

DEFAULT_BASELINE = 0.1188  # m, RSRD's, for the right-camera render when the camera has none
DEFAULT_NEXT_DISTANCE = 1.0  # m ahead for the next-frame render (5 m/s at 5 Hz)
CAMERA_HEIGHT_TOLERANCE = 0.05  # m: the models are trained at 1.1 m +- this


@dataclass
class Reconstruction:
    elevation: np.ndarray  # [164, 64] cm, NaN where unseen
    uncertainty: np.ndarray  # [164, 64] cm
    camera: StereoCamera  # at the network input size
    gaussians: object | None = None  # GridGaussians (unbatched) for full models
    timings: dict = field(default_factory=dict)


def load_user_image(path: Path) -> Image.Image:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: image not found")
    try:
        with Image.open(path) as im:
            return im.convert("RGB")
    except Exception as e:
        raise ValueError(f"{path}: unreadable image ({type(e).__name__}: {e})") from None


def prepare_input(image: Image.Image, spec: CameraSpec, cfg: Config):
    """(tensor [1, 3, H, W] in [0, 1], StereoCamera at the network input size, note)."""
    if abs(spec.camera_height - REF_PLANE_Y) > CAMERA_HEIGHT_TOLERANCE:
        raise CameraFileError(
            f"camera_height {spec.camera_height:.3f} m: the model's reference plane is the road "
            f"{REF_PLANE_Y} m below the camera and it is trained for {REF_PLANE_Y} +- "
            f"{CAMERA_HEIGHT_TOLERANCE} m; outside that its elevations would be offset")
    view = plan_view(spec, image.size, cfg.data.crop_rows)
    im = image
    if view.scale != 1.0:
        im = im.resize((round(im.size[0] * view.scale), round(im.size[1] * view.scale)), Image.BILINEAR)
    im = im.crop((0, view.top, im.size[0], view.top + cfg.data.crop_rows))
    h, w = cfg.data.input_size
    if cfg.data.image_scale != 1.0:
        im = im.resize((w, h), Image.BILINEAR)
    K = scale_intrinsics(view.K, cfg.data.image_scale)
    x = torch.from_numpy(np.asarray(im, dtype=np.uint8).copy()).permute(2, 0, 1).float().div_(255.0)[None]
    cam = StereoCamera(K, vert2cam(spec.pitch, spec.roll), spec.baseline or DEFAULT_BASELINE, w, h)
    return x, cam, view.note


def predict(model: torch.nn.Module, image: torch.Tensor, camera: StereoCamera) -> Reconstruction:
    """Run a geometry-only or full model on one prepared image."""
    from .outputs import visible_cells

    t = time.perf_counter()
    K = torch.as_tensor(camera.K, dtype=torch.float32)[None]
    R = torch.as_tensor(camera.R_vert2cam, dtype=torch.float32)[None]
    model.eval()
    with torch.no_grad():
        out = model(image, K, R)
    elevation = out["elevation"][0].float().cpu().numpy()
    seen = visible_cells(camera, elevation)
    rec = Reconstruction(np.where(seen, elevation, np.nan).astype(np.float32),
                         out["uncertainty"][0].float().cpu().numpy(), camera)
    if "gaussians" in out:
        g = out["gaussians"]
        rec.gaussians = g._map(lambda v: v[0]) if g.means.dim() == 3 else g
    rec.timings["predict_s"] = time.perf_counter() - t
    return rec


def write_outputs(rec: Reconstruction, out: Path, real: dict | None = None, next_distance: float = DEFAULT_NEXT_DISTANCE,
                  video_frames: int = 40, backend: str = "auto", progress=print) -> list[Path]:
    """Write every output of a reconstruction into ``out``; returns the paths written."""
    from . import outputs as O
    from .render import save_ply

    out.mkdir(parents=True, exist_ok=True)
    real = real or {}
    written = []
    t = time.perf_counter()
    mask = np.isfinite(rec.elevation)
    O.save_map(out / "elevation.npy", rec.elevation)
    O.save_map(out / "uncertainty.npy", rec.uncertainty, mask)
    lim = float(np.nanmax(np.abs(rec.elevation))) if mask.any() else 1.0
    O.map_figure(out / "elevation.png", rec.elevation, "elevation (cm)", "elevation (cm)", "RdBu_r", -lim, lim)
    O.map_figure(out / "uncertainty.png", np.where(mask, rec.uncertainty, np.nan), "uncertainty (cm)",
                 "bin spread (cm)", "magma", 0.0, None if not mask.any() else float(np.nanpercentile(rec.uncertainty, 99)))
    O.surface_figure(out / "surface.png", rec.elevation)
    written += [out / n for n in ("elevation.npy", "uncertainty.npy", "elevation.png", "uncertainty.png", "surface.png")]
    rec.timings["maps_s"] = time.perf_counter() - t
    if rec.gaussians is None:
        progress("geometry-only model: no Gaussians, renders or video")
        return written
    t = time.perf_counter()
    save_ply(out / "gaussians.ply", rec.gaussians)
    written.append(out / "gaussians.ply")
    cam = rec.camera
    bev_cam, bev_view = O.birds_eye_camera()
    views = {"left": (cam, cam.viewmat_left()), "right": (cam, cam.viewmat_right()),
             "next": (cam, O.forward_viewmat(cam, next_distance)), "bev": (bev_cam, bev_view)}
    for name, (c, V) in views.items():
        rgb, _ = O.render_view(rec.gaussians, c, V, backend)
        if name in real:
            rgb = np.concatenate([real[name], rgb], axis=1)  # real | rendered
        O.save_render(out / f"render_{name}.png", rgb)
        written.append(out / f"render_{name}.png")
    rec.timings["render_views_s"] = time.perf_counter() - t
    t = time.perf_counter()
    O.fly_forward(rec.gaussians, cam, out / "fly_forward.mp4", out / "fly_forward.gif", frames=video_frames,
                  backend=backend, progress=lambda k, n: progress(f"video frame {k}/{n}") if k in (1, n) else None)
    written += [out / "fly_forward.mp4", out / "fly_forward.gif"]
    rec.timings["video_s"] = time.perf_counter() - t
    return written


def write_summary(out: Path, rec: Reconstruction, meta: dict, written: list[Path]) -> Path:
    summary = dict(meta)
    summary["timings_s"] = {k: round(v, 4) for k, v in rec.timings.items()}
    summary["camera_input"] = {"K": rec.camera.K.tolist(), "width": rec.camera.width, "height": rec.camera.height,
                               "baseline_m": rec.camera.baseline, "R_vert2cam": rec.camera.R_vert2cam.tolist()}
    e = rec.elevation[np.isfinite(rec.elevation)]
    summary["elevation_cm"] = {"min": float(e.min()), "max": float(e.max()), "mean": float(e.mean()),
                               "seen_cells": int(e.size)} if e.size else None
    summary["outputs"] = sorted(p.name for p in written) + ["summary.json"]
    path = out / "summary.json"
    atomic_write_text(path, json.dumps(summary, indent=2) + "\n")
    return path

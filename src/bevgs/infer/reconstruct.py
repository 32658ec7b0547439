"""Reconstruct the road ahead from one image: ``bevgs reconstruct IMAGE --out DIR``.

Writes into DIR:

* ``elevation.npy`` [164, 64] float32 cm (NaN where the cell is not seen), ``elevation.png``
  (colour map with scale bar), ``surface.png`` (3D surface plot);
* ``uncertainty.npy`` / ``uncertainty.png``: each cell's spread of the offset-bin
  distribution (cm); with ``--track-plane``, the elevation's sd: that spread and the
  track plane's sd together (``bevgs.plane.track.elevation_sd``);
* ``gaussians.ply``: the grid Gaussians in the standard 3DGS layout (full models);
* ``render_left.png`` (the input view), ``render_right.png`` (the right camera),
  ``render_bev.png`` (bird's-eye view), ``render_next.png`` (the next frame, 0.2 s ahead),
  with the real right/next images beside them when given;
* ``fly_forward.mp4`` and ``fly_forward.gif``: the camera driving over the patch;
* ``summary.json``: timings, model, preset, camera, the grid, what was written.

A camera at another height h than the reference 1.1 m is handled exactly: a
pinhole image does not change when the whole world is scaled about the camera
centre, so the image from height h is the image, from 1.1 m, of the road scaled
by 1.1 / h. The model reconstructs that scaled road ("model world"), and every
metric output is scaled back by ``scale = h / 1.1``: the elevation map keeps its
[164, 64] cells but they are 3 * scale cm wide, cover x in scale * [-1.00, 0.92] m
and z in scale * [2.16, 7.08] m, and elevations are relative to the plane h below
the camera. ``summary.json`` records the grid. Renders are made in the model world
(the same images); the right camera and the next frame are moved by their real
distances divided by ``scale``.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .. import figures
from .. import validate as V
from ..config import Config
from ..fileio import atomic_write_text
from ..frames import GEOMETRY_GRID, REF_PLANE_Y, StereoCamera, scale_intrinsics, vert2cam
from ..losses import SPLAT_ALPHA, splat_mask
from ..metrics import masked_psnr, masked_ssim_metric
from ..model.inputs import run_model
from ..render import save_ply
from ..rig import RSRD_RIG
from . import outputs as O
from .camera_file import CameraFileError, CameraSpec, plan_view

DEFAULT_BASELINE = RSRD_RIG.baseline  # m, RSRD's, for the right-camera render when the camera has none
DEFAULT_NEXT_DISTANCE = 1.0  # m ahead for the next-frame render (5 m/s at 5 Hz)
TRAINED_HEIGHT_RANGE = 0.02  # m: the shipped geometry saw cameras 1.1 m +- this above the road


@dataclass
class Reconstruction:
    elevation: np.ndarray  # [164, 64] cm, NaN where unseen
    uncertainty: np.ndarray  # [164, 64] cm
    camera: StereoCamera  # at the network input size, in the model world
    gaussians: object | None = None  # GridGaussians (unbatched) for full models, model world
    scale: float = 1.0  # real metres per model-world metre (camera height / 1.1 m)
    timings: dict = field(default_factory=dict)
    scores: dict = field(default_factory=dict)  # novel view -> PSNR/SSIM against the real image given
    uncertainty_kind: str = "bin spread"  # what ``uncertainty`` is
    validity: dict = field(default_factory=dict)  # how much of the map is valid (``outputs.check_prediction``)
    #: [164, 64] the network's elevation on every cell, unseen ones too (model-world cm; what the
    #: views' relief read-out weighs, ``infer.stereo.apply_relief``)
    model_elevation: np.ndarray | None = None

    def grid(self) -> dict:
        """The elevation map's real extent (m) and cell size (cm)."""
        g = GEOMETRY_GRID.scaled(self.scale)
        return {"cell_cm": round(100 * g.cell, 4), "scale": self.scale,
                "x_range_m": [g.x_min, g.x_max], "z_range_m": [g.z_min, g.z_max],
                "rows": "row 0 is the far edge", "elevation_zero": "the plane camera_height below the camera"}

    def real_gaussians(self):
        """The Gaussians in real metres (what ``gaussians.ply`` holds)."""
        if self.gaussians is None or self.scale == 1.0:
            return self.gaussians
        g = self.gaussians
        return replace(g, means=g.means * self.scale, scales=g.scales * self.scale)


def world_scale(spec: CameraSpec) -> float:
    """Real metres per model-world metre for a camera ``spec.camera_height`` above the road."""
    return float(spec.camera_height) / REF_PLANE_Y


def height_note(spec: CameraSpec) -> str | None:
    """A warning when the camera height is outside what the shipped model was trained on."""
    if abs(spec.camera_height - REF_PLANE_Y) <= TRAINED_HEIGHT_RANGE:
        return None
    s = world_scale(spec)
    return (f"camera_height {spec.camera_height:.3f} m is outside the range the shipped model was trained on "
            f"({REF_PLANE_Y} +- {TRAINED_HEIGHT_RANGE} m): the geometry is scaled exactly (cells "
            f"{100 * GEOMETRY_GRID.cell * s:.2f} cm, patch z {GEOMETRY_GRID.z_min * s:.2f}-{GEOMETRY_GRID.z_max * s:.2f} m), but the road "
            f"looks {1 / s:.2f}x the size it had in training, so accuracy is not measured there")


class ImageError(V.InputError):
    """A user's image that cannot be read; the message names the file."""


#: Where ``load_user_image`` records what it did to the image (``image_reading``).
READING_KEY = "bevgs_reading"
#: Where ``load_user_image`` records the file it read (messages about the image name it).
PATH_KEY = "bevgs_path"


def load_user_image(path: Path) -> Image.Image:
    """A user's image as 8-bit RGB, upright: its header checked before it is decoded
    (``validate.check_image_header``: size, memory, mode) and its EXIF orientation applied
    (a photo stored rotated is read as a viewer shows it), before any size check. What was
    done is in ``image_reading(image)``."""
    rgb, reading = V.read_rgb_image(Path(path), error=ImageError)
    rgb.info[READING_KEY] = reading
    rgb.info[PATH_KEY] = str(path)
    return rgb


def image_reading(image: Image.Image) -> dict:
    """What ``load_user_image`` did to ``image``: {"exif_orientation": n, "applied": what}."""
    return dict(image.info.get(READING_KEY, {"exif_orientation": 1, "applied": "none"}))


def prepare_input(image: Image.Image, spec: CameraSpec, cfg: Config):
    """(tensor [1, 3, H, W] in [0, 1], StereoCamera at the network input size in the
    model world (baseline divided by ``world_scale(spec)``), note)."""
    try:
        view = plan_view(spec, image.size, cfg.data.crop_rows)
    except CameraFileError as e:
        if PATH_KEY not in image.info:
            raise
        raise CameraFileError(f"{image.info[PATH_KEY]}: {e}") from None
    im = image
    if view.scale != 1.0:
        im = im.resize((round(im.size[0] * view.scale), round(im.size[1] * view.scale)), Image.BILINEAR)
    im = im.crop((0, view.top, im.size[0], view.top + cfg.data.crop_rows))
    h, w = cfg.data.input_size
    if cfg.data.image_scale != 1.0:
        im = im.resize((w, h), Image.BILINEAR)
    K = scale_intrinsics(view.K, cfg.data.image_scale)
    x = torch.from_numpy(np.asarray(im, dtype=np.uint8).copy()).permute(2, 0, 1).float().div_(255.0)[None]
    cam = StereoCamera(K, vert2cam(spec.pitch, spec.roll), (spec.baseline or DEFAULT_BASELINE) / world_scale(spec),
                       w, h)
    return x, cam, view.note


def lane_pitch_mount(image: Image.Image, spec: CameraSpec, cfg: Config):
    """(R_l2c [3, 3] to give a car-plane model, ``LanePitch``): the road's tilt against the
    car plane read from the lane markings of ``image`` (at the full crop's resolution,
    ``bevgs.plane.lanes``, with the priors of ``cfg.plane``) and, where it is usable, the mount (the calibration's, or a
    level car's for a camera file) turned so that the model's car-plane prior carries it."""
    from ..frames import LEVEL_CAR_FROM_VERTICAL
    from ..plane.lanes import lane_pitch

    full = copy.deepcopy(cfg)
    full.data.image_scale = 1.0
    x, camera, _ = prepare_input(image, spec, full)
    R_vert2cam = torch.as_tensor(camera.R_vert2cam, dtype=torch.float64)
    R_l2c = (torch.as_tensor(spec.R_l2c, dtype=torch.float64) if spec.R_l2c is not None
             else R_vert2cam @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float64))
    found = lane_pitch(x[0], torch.as_tensor(camera.K, dtype=torch.float32), R_vert2cam, R_l2c)
    return (found.mount(R_l2c, cfg.plane) if found.usable else R_l2c).numpy(), found


def predict(model: torch.nn.Module, image: torch.Tensor, camera: StereoCamera, scale: float = 1.0,
            R_l2c: np.ndarray | None = None, prior_offset_cm: float | None = None,
            source=None) -> Reconstruction:
    """Run a geometry-only or full model on one prepared image; ``scale`` is
    ``world_scale`` of the camera (the maps come back in real centimetres); ``R_l2c``
    the calibration's rotation where there is one (the car-plane prior reads it; without
    it the car is taken as level); ``prior_offset_cm`` (real cm) raises the car-plane prior
    (of an ONNX graph too, unless it was exported before graphs took it). A torch model runs
    as its inference copy (``bevgs.model.inference.inference_model``: the same outputs to
    float rounding, made once per state of the weights).

    The model's output is checked (``outputs.check_prediction``): a result with no valid
    cell (none of the road region in the image, or a model whose output is not finite or
    not an elevation) raises a ``ResultError`` that says why, naming ``source`` (the image);
    ``rec.validity`` says how much of the map is valid."""
    from ..model.inference import inference_model

    t = time.perf_counter()
    batch = {"image": image, "K": torch.as_tensor(camera.K, dtype=torch.float32)[None],
             "R_vert2cam": torch.as_tensor(camera.R_vert2cam, dtype=torch.float32)[None]}
    if R_l2c is not None:
        batch["R_l2c"] = torch.as_tensor(R_l2c, dtype=torch.float32)[None]
    if prior_offset_cm is not None:
        batch["prior_offset_cm"] = torch.tensor([prior_offset_cm / scale], dtype=torch.float32)
    model.eval()
    with torch.no_grad():
        out = run_model(inference_model(model), batch, missing_ok=True)
    elevation = out["elevation"][0].float().cpu().numpy()
    uncertainty = out["uncertainty"][0].float().cpu().numpy()
    valid, validity = O.check_prediction(elevation, uncertainty, camera, source, out.get("gaussians"))
    rec = Reconstruction((scale * np.where(valid, elevation, np.nan)).astype(np.float32),
                         (scale * uncertainty).astype(np.float32), camera, scale=float(scale))
    rec.validity = validity
    rec.model_elevation = elevation.astype(np.float32)
    if "gaussians" in out:
        g = out["gaussians"]
        rec.gaussians = g.scene(0)
    rec.timings["predict_s"] = time.perf_counter() - t
    return rec


def write_outputs(rec: Reconstruction, out: Path, real: dict | None = None, next_distance: float = DEFAULT_NEXT_DISTANCE,
                  video_frames: int = 40, backend: str = "auto", progress=print) -> list[Path]:
    """Write every output of a reconstruction into ``out``; returns the paths written."""
    out.mkdir(parents=True, exist_ok=True)
    real = real or {}
    written = []
    t = time.perf_counter()
    mask = np.isfinite(rec.elevation)
    O.save_map(out / "elevation.npy", rec.elevation)
    O.save_map(out / "uncertainty.npy", rec.uncertainty, mask)
    lim = float(np.nanmax(np.abs(rec.elevation))) if mask.any() else 1.0
    figures.map_figure(out / "elevation.png", rec.elevation, "elevation (cm)", "elevation (cm)", "RdBu_r", -lim, lim,
                 scale=rec.scale)
    figures.map_figure(out / "uncertainty.png", np.where(mask, rec.uncertainty, np.nan), "uncertainty (cm)",
                 f"{rec.uncertainty_kind} (cm)", "magma", 0.0, None if not mask.any() else float(np.nanpercentile(rec.uncertainty, 99)),
                 scale=rec.scale)
    figures.surface_figure(out / "surface.png", rec.elevation, scale=rec.scale)
    written += [out / n for n in ("elevation.npy", "uncertainty.npy", "elevation.png", "uncertainty.png", "surface.png")]
    rec.timings["maps_s"] = time.perf_counter() - t
    if rec.gaussians is None:
        progress("geometry-only model: no Gaussians, renders or video")
        return written
    t = time.perf_counter()
    save_ply(out / "gaussians.ply", rec.real_gaussians())
    written.append(out / "gaussians.ply")
    cam = rec.camera
    bev_cam, bev_view = O.birds_eye_camera()
    views = {"left": (cam, cam.viewmat_left()), "right": (cam, cam.viewmat_right()),
             "next": (cam, O.forward_viewmat(cam, next_distance / rec.scale)), "bev": (bev_cam, bev_view)}
    for name, (c, V) in views.items():
        rgb, alpha = O.render_view(rec.gaussians, c, V, backend)
        if name in real:
            if name != "left" and real[name].shape == rgb.shape:
                rec.scores[name] = view_scores(rgb, alpha, real[name])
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


def view_scores(rendered: np.ndarray, alpha: np.ndarray, real: np.ndarray) -> dict:
    """PSNR and SSIM of a render [H, W, 3] against the real image over its splatted pixels."""
    pred = torch.from_numpy(np.ascontiguousarray(rendered)).permute(2, 0, 1).float()
    target = torch.from_numpy(np.ascontiguousarray(real)).permute(2, 0, 1).float()
    mask = splat_mask(torch.from_numpy(alpha))
    return {"psnr": float(masked_psnr(pred, target, mask)[0]), "ssim": float(masked_ssim_metric(pred, target, mask)[0]),
            "splat_fraction": float(mask.float().mean()), "region": f"splatted pixels (rendered alpha >= {SPLAT_ALPHA})"}


def write_summary(out: Path, rec: Reconstruction, meta: dict, written: list[Path]) -> Path:
    summary = dict(meta)
    summary["timings_s"] = {k: round(v, 4) for k, v in rec.timings.items()}
    summary["camera_input"] = {"K": rec.camera.K.tolist(), "width": rec.camera.width, "height": rec.camera.height,
                               "baseline_m": rec.camera.baseline * rec.scale,
                               "R_vert2cam": rec.camera.R_vert2cam.tolist()}
    summary["grid"] = rec.grid()
    summary["novel_view_scores"] = rec.scores
    e = rec.elevation[np.isfinite(rec.elevation)]
    summary["elevation_cm"] = {"min": float(e.min()), "max": float(e.max()), "mean": float(e.mean()),
                               "seen_cells": int(e.size)} if e.size else None
    summary["valid_cells"] = rec.validity
    summary["outputs"] = sorted(p.name for p in written) + ["summary.json"]
    path = out / "summary.json"
    atomic_write_text(path, json.dumps(summary, indent=2) + "\n")
    return path

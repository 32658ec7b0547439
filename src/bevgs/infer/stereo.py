"""One image's road on the plane its stereo partner measures (``bevgs reconstruct --sources right``).

A single image's geometry is weakest in its plane: the suspension's pitch and bounce move
the camera against the road while the image hardly changes. The plane sweep over the right
image (``SweepRoad``, plane read-out; no learning) measures that plane from parallax. As
``model.sweep_plane.SweepPlaneGeometry`` does for evaluation, the reconstruction keeps the
network's shape and takes the sweep's plane::

    elevation = mono - plane(mono) + sweep plane     (plane(): least squares over the valid cells,
                                                      ``baselines.plane_coefficients``)

Both planes are affine in the grid's (x, z), so the correction is one plane: the Gaussians'
means move by it too, and the renders, the PLY and the video follow. Everything here is in
the model world of ``infer.reconstruct`` (the camera 1.1 m above the road; ``rec.scale`` turns
it into real units).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..frames import GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y
from ..model.baselines import SweepRoad, plane_coefficients
from ..model.inputs import run_model


@dataclass
class StereoPlane:
    """What the stereo sweep measured of one frame (model-world cm)."""

    coef: np.ndarray | None  # (a, b, c): elevation a + b x + c z of the sweep's plane; None: not measured
    sd_cm: np.ndarray | None  # [164, 64] the plane's own sd
    frame: dict  # the sweep's log entry: sources used, the reason of a fallback

    @property
    def found(self) -> bool:
        return self.coef is not None


def measure_stereo_plane(left: torch.Tensor, right: torch.Tensor, K: np.ndarray, R_vert2cam: np.ndarray,
                         baseline_m: float, R_l2c: np.ndarray | None = None,
                         prior_offset_cm: float | None = None, name: str = "frame") -> StereoPlane:
    """The sweep's plane of one frame: ``left``, ``right`` [1, 3, H, W] the cropped frame at
    full resolution, K its intrinsics, ``baseline_m`` the model world's; ``R_l2c`` the mount
    (None: a level car), ``prior_offset_cm`` (model-world cm) the car-plane prior's raise."""
    R_v = torch.as_tensor(np.asarray(R_vert2cam), dtype=torch.float32)[None]
    mount = (torch.as_tensor(np.asarray(R_l2c), dtype=torch.float32)[None] if R_l2c is not None
             else R_v @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32))
    batch = {"image": left, "right_image": right, "K": torch.as_tensor(np.asarray(K), dtype=torch.float32)[None],
             "R_vert2cam": R_v, "R_l2c": mount, "baseline": torch.tensor([float(baseline_m)]), "time": [name]}
    if prior_offset_cm is not None:
        batch["prior_offset_cm"] = torch.tensor([float(prior_offset_cm)])
    sweep = SweepRoad(sources=("right",), height=REF_PLANE_Y).eval()
    with torch.no_grad():
        out = run_model(sweep, batch)
    frame = out["sweep_frames"][0]
    if not bool(out["visible"][0].any()):
        return StereoPlane(None, None, frame)
    coef = plane_coefficients(out["elevation"], torch.ones_like(out["visible"]))[0].numpy()
    return StereoPlane(coef, out["plane_sd"][0].float().numpy(), frame)


def stereo_plane_of(image, right_image, spec, cfg, R_l2c=None, prior_offset_cm=None, name: str = "frame"):
    """``measure_stereo_plane`` of a user's image pair (PIL images of one size), framed as
    ``infer.reconstruct.prepare_input`` frames the left one, at full resolution."""
    from .reconstruct import prepare_input, world_scale

    full = copy.deepcopy(cfg)
    full.data.image_scale = 1.0
    if image.size != right_image.size:
        raise ValueError(f"the right image is {right_image.size[0]}x{right_image.size[1]} and the left "
                         f"{image.size[0]}x{image.size[1]}: a stereo pair is two images of one size")
    left, camera, _ = prepare_input(image, spec, full)
    right, _, _ = prepare_input(right_image, spec, full)
    offset = None if prior_offset_cm is None else prior_offset_cm / world_scale(spec)
    return measure_stereo_plane(left, right, camera.K, camera.R_vert2cam, camera.baseline, R_l2c, offset, name)


def apply_stereo_plane(rec, plane: StereoPlane) -> dict:
    """Put ``rec`` (``infer.reconstruct.Reconstruction``, in place) on the stereo ``plane``:
    its elevation, uncertainty and Gaussians; returns what ``summary.json`` records of it."""
    record = {"sources": ["right"], "frame": plane.frame, "measured": plane.found}
    if not plane.found:
        return record
    s = rec.scale
    mono = rec.elevation / s  # model-world cm, NaN where not valid
    valid = np.isfinite(mono)
    own = plane_coefficients(torch.as_tensor(mono)[None], torch.as_tensor(valid)[None])[0].numpy()
    delta = plane.coef - own  # the correction's (a, b, c)
    x, z = GEOMETRY_GRID.centres()
    shift = delta[0] + delta[1] * x + delta[2] * z
    rec.elevation = (s * (mono + shift)).astype(np.float32)
    rec.uncertainty = (s * np.sqrt((rec.uncertainty / s) ** 2 + plane.sd_cm ** 2)).astype(np.float32)
    rec.uncertainty_kind += " + stereo plane sd"
    if rec.gaussians is not None:
        g = rec.gaussians
        gx, gz = g.means[..., 0].double(), g.means[..., 2].double()
        dy = -(delta[0] + delta[1] * gx + delta[2] * gz) / 100.0  # elevation = 110 - 100 y (cm, y down)
        means = g.means.clone()
        means[..., 1] = (g.means[..., 1].double() + dy).to(g.means.dtype)
        rec.gaussians = replace(g, means=means)
    record["plane_shift_cm"] = {"mean": round(float(s * shift.mean()), 4),
                                "far_near": [round(float(s * shift[0].mean()), 4), round(float(s * shift[-1].mean()), 4)]}
    return record

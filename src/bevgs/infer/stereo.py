"""One image's road on the plane its other views measure, weighed against the model's own
(``bevgs reconstruct --sources right``, ``bevgs map --sources right``).

A single image's geometry is weakest in its plane: the suspension's pitch and bounce move
the camera against the road while the image hardly changes. The stereo partner measures
that plane from parallax, with no learning: ``SweepRoad(readout="direct")`` aligns the plane
directly on the full-resolution images (``sweep.align_plane``: every left pixel that sees the
grid) and gives its covariance. As ``model.sweep_plane.SweepPlaneGeometry`` does for
evaluation, the reconstruction keeps the network's shape and takes the inverse-covariance
weighted mean of the two planes (``weigh_planes``; the model's own plane has the covariance
``MONO_PLANE_COV``), so that a frame the views measure poorly keeps most of its own plane::

    own = plane(mono)                              (least squares over the valid cells,
                                                    ``baselines.plane_coefficients``)
    plane, cov = weigh_planes(own, views' plane, views' covariance)
    elevation = mono - own + plane,   uncertainty = sqrt(mono_sd^2 + sd(cov)^2)

Both planes are affine in the grid's (x, z), so the correction is one plane. The Gaussians
move onto the surface it raises along their rays from the camera (``along_rays``): their
colours were read along those rays, so the input view renders as before and the other views,
the PLY and the video get the new plane's parallax. A frame the views do
not measure (the alignment's reason is in its log entry) keeps the mono prediction exactly.
Everything here is in the model world of ``infer.reconstruct`` (the camera 1.1 m above the
road; ``rec.scale`` turns it into real units), where ``MONO_PLANE_COV`` was measured;
``summary.json`` gets the planes in real units.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import torch

from ..frames import GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y
from ..model.baselines import SweepRoad, plane_coefficients
from ..model.inputs import run_model
from ..model.sweep_plane import weigh_planes


@dataclass
class StereoPlane:
    """What the views measured of one frame (model world: elevation a + b x + c z in cm,
    x and z in m of the geometry grid)."""

    coef: np.ndarray | None  # (a, b, c) of the views' plane, float64; None: not measured
    cov: np.ndarray | None  # [3, 3] its covariance (cm^2, cm^2/m, cm^2/m^2)
    frame: dict  # the sweep's log entry: sources used, each fallback's reason, pixels, residual_sd
    sources: tuple = ("right",)  # the views asked for

    @property
    def found(self) -> bool:
        return self.coef is not None


def plane_values(coef: np.ndarray, x=None, z=None) -> np.ndarray:
    """a + b x + c z of ``coef`` (a, b, c) at (x, z) (m; default: the geometry grid's cell centres)."""
    if x is None:
        x, z = GEOMETRY_GRID.centres()
    return coef[0] + coef[1] * x + coef[2] * z


def plane_sd(cov: np.ndarray) -> np.ndarray:
    """[164, 64] the sd per grid cell of a plane of covariance ``cov`` [3, 3]."""
    x, z = GEOMETRY_GRID.centres()
    J = np.stack([np.ones_like(x), x, z], -1)
    return np.sqrt(np.einsum("hwi,ij,hwj->hw", J, np.asarray(cov, dtype=np.float64), J).clip(min=0.0))


def measure_stereo_plane(left: torch.Tensor, K: np.ndarray, R_vert2cam: np.ndarray, R_l2c: np.ndarray | None = None,
                         prior_offset_cm: float | None = None, name: str = "frame", *,
                         right: torch.Tensor | None = None, baseline_m: float | None = None) -> StereoPlane:
    """The views' plane of one frame (``SweepRoad``, direct read-out): ``left``, ``right``
    [1, 3, H, W] the cropped frame at full resolution, K its intrinsics, ``baseline_m`` the
    model world's; ``R_l2c`` the mount (None: a level car), ``prior_offset_cm`` (model-world
    cm) the car-plane prior's raise."""
    R_v = torch.as_tensor(np.asarray(R_vert2cam), dtype=torch.float32)[None]
    mount = (torch.as_tensor(np.asarray(R_l2c), dtype=torch.float32)[None] if R_l2c is not None
             else R_v @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32))
    batch = {"image": left, "K": torch.as_tensor(np.asarray(K), dtype=torch.float32)[None], "R_vert2cam": R_v,
             "R_l2c": mount, "time": [name]}
    sources = []
    if right is not None:
        sources.append("right")
        batch.update(right_image=right, baseline=torch.tensor([float(baseline_m)]))
    if not sources:
        raise ValueError("no view to measure the plane from: give the right image")
    if prior_offset_cm is not None:
        batch["prior_offset_cm"] = torch.tensor([float(prior_offset_cm)])
    sweep = SweepRoad(sources=tuple(sources), height=REF_PLANE_Y, readout="direct").eval()
    with torch.no_grad():
        out = run_model(sweep, batch)
    frame = out["sweep_frames"][0]
    cov = out["plane_cov"][0].double().numpy()
    if not np.isfinite(cov).all():
        return StereoPlane(None, None, frame, tuple(sources))
    return StereoPlane(out["plane_coef"][0].double().numpy(), cov, frame, tuple(sources))


def stereo_plane_of(image, spec, cfg, R_l2c=None, prior_offset_cm=None, name: str = "frame", *,
                    right=None) -> StereoPlane:
    """``measure_stereo_plane`` of a user's frame: ``image`` and its ``right`` partner (PIL
    images of one size), framed as ``infer.reconstruct.prepare_input`` frames the image, at
    full resolution; ``prior_offset_cm`` in real cm."""
    from .reconstruct import prepare_input, world_scale

    full = copy.deepcopy(cfg)
    full.data.image_scale = 1.0
    if right is not None and image.size != right.size:
        raise ValueError(f"the right image is {right.size[0]}x{right.size[1]} and the left "
                         f"{image.size[0]}x{image.size[1]}: a stereo pair is two images of one size")
    left, camera, _ = prepare_input(image, spec, full)
    views = {}
    if right is not None:
        views.update(right=prepare_input(right, spec, full)[0], baseline_m=camera.baseline)
    offset = None if prior_offset_cm is None else prior_offset_cm / world_scale(spec)
    return measure_stereo_plane(left, camera.K, camera.R_vert2cam, R_l2c, offset, name, **views)


def _real_plane(coef: np.ndarray, cov: np.ndarray, s: float) -> dict:
    """A model-world plane and its covariance in real units (a in cm, b and c in cm per m:
    the elevation and x, z all scale by ``s``), with its sd's mean over the grid."""
    D = np.diag([s, 1.0, 1.0])
    return {"coef": [float(v) for v in D @ coef], "cov": (D @ cov @ D).tolist(),
            "sd_cm": float(s * plane_sd(cov).mean())}


def along_rays(g, delta: np.ndarray):
    """The Gaussians ``g`` (model world, the camera at the origin of the vertical frame) moved
    onto the surface the plane ``delta`` (a, b, c; cm) raises, each along its ray from the left
    camera, and scaled with its distance: their colours were read along those rays, so the
    input view renders as it did and the other views get the new plane's parallax. Under each
    Gaussian the road is taken as level (the relief's slope times a few cm along the ray)::

        lambda = (100 y - a) / (100 y + b x + c z),   mean -> lambda mean,  scale -> lambda scale
    """
    p = g.means.double()
    y100 = 100.0 * p[..., 1]
    lam = (y100 - delta[0]) / (y100 + delta[1] * p[..., 0] + delta[2] * p[..., 2])
    return replace(g, means=(p * lam[..., None]).to(g.means.dtype),
                   scales=(g.scales.double() * lam[..., None]).to(g.scales.dtype))


def apply_stereo_plane(rec, plane: StereoPlane) -> dict:
    """Put ``rec`` (``infer.reconstruct.Reconstruction``, in place) on the weighted mean of
    its own plane and the views' ``plane``: its elevation, uncertainty and Gaussians; returns
    what ``summary.json`` records of it (``stereo_plane``)."""
    s = rec.scale
    mono = rec.elevation / s  # model-world cm, NaN where not valid
    valid = np.isfinite(mono)
    own = plane_coefficients(torch.as_tensor(mono, dtype=torch.float64)[None], torch.as_tensor(valid)[None])[0].numpy()
    record = {"sources": list(plane.sources), "measured": plane.found, "frame": plane.frame,
              "units": "real: elevation a + b x + c z (a in cm, b and c in cm per m; x, z in m of the grid); "
                       "cov its covariance; sd_cm the plane's sd, mean over the grid",
              "own_plane": {"coef": [float(v) for v in np.diag([s, 1.0, 1.0]) @ own]}}
    if not plane.found:  # the mono prediction as it is
        record.update(views_plane=None, weighted_plane=None)
        return record
    coef, cov = weigh_planes(torch.as_tensor(own)[None], torch.as_tensor(plane.coef)[None],
                             torch.as_tensor(plane.cov)[None])
    coef, cov = coef[0].numpy(), cov[0].numpy()
    delta = coef - own  # the correction's (a, b, c)
    shift = plane_values(delta)
    rec.elevation = (s * (mono + shift)).astype(np.float32)
    rec.uncertainty = (s * np.sqrt((rec.uncertainty / s) ** 2 + plane_sd(cov) ** 2)).astype(np.float32)
    rec.uncertainty_kind += " + weighted plane sd"
    if rec.gaussians is not None:
        rec.gaussians = along_rays(rec.gaussians, delta)
    record.update(views_plane=_real_plane(plane.coef, plane.cov, s), weighted_plane=_real_plane(coef, cov, s))
    record["plane_shift_cm"] = {"mean": round(float(s * shift.mean()), 4),
                                "far_near": [round(float(s * shift[0].mean()), 4), round(float(s * shift[-1].mean()), 4)]}
    return record

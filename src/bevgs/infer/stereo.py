"""One image's road on the plane its other views measure, weighed against the model's own
(``bevgs reconstruct --sources right,prev``, ``bevgs map --sources right``).

A single image's geometry is weakest in its plane: the suspension's pitch and bounce move
the camera against the road while the image hardly changes. The other views measure that
plane from parallax, with no learning: the stereo partner (``right``, the rig's baseline) and
the drive's previous frame (``prev``: its pose relative to this one from the two frames' INS
records, ``temporal_pose``, ``frames.frame_relative_pose`` through the calibration's mount, as
the dataset gives ``prev_R``, ``prev_T``; a frame of another drive, or one 5 m or more away,
is refused). ``SweepRoad(readout="direct")`` aligns the plane directly on the
full-resolution images (``sweep.align_plane``: every left pixel that sees the grid, the views
together) and gives its covariance. As ``model.sweep_plane.SweepPlaneGeometry`` does for
evaluation, the reconstruction keeps the network's shape and takes the inverse-covariance
weighted mean of the two planes (``weigh_planes``; the model's own plane has the covariance
``MONO_PLANE_COV``), so that a frame the views measure poorly keeps most of its own plane::

    own = plane(mono)                              (least squares over the valid cells,
                                                    ``baselines.plane_coefficients``)
    plane, cov = weigh_planes(own, views' plane, views' covariance)
    elevation = mono - own + plane,   uncertainty = sqrt(mono_sd^2 + sd(cov)^2)

Both planes are affine in the grid's (x, z), so the correction is one plane. The Gaussians
move onto the surface it raises along their rays from the camera (``along_rays``): their
colours were read along those rays, so the input view renders as before and the other
views, the PLY and the video get the new plane's parallax. A frame the views do not measure
(the alignment's reason is in its log entry) keeps the mono prediction exactly. Everything
here is in the model world of ``infer.reconstruct`` (the camera 1.1 m above the road;
``rec.scale`` turns it into real units, the previous frame's translation too), where
``MONO_PLANE_COV`` was measured; ``summary.json`` gets the planes in real units.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, replace

import numpy as np
import torch
import torch.nn.functional as F

from .. import validate as V
from ..frames import GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y
from ..model.baselines import SweepRoad, plane_coefficients
from ..model.inputs import run_model
from ..model.sweep_plane import relief_readout, resolve_relief_head, weigh_planes
from ..sweep import plane_map, plane_sd_map


#: The views' read-outs a reconstruction takes: their plane (``direct``), or that plane with
#: the relief about it (``relief``, read out with the network's shape by the relief head).
READOUTS = ("direct", "relief")
#: Fixed-point steps of a Gaussian's move along its ray onto the shape (``along_rays``): each
#: takes the shape where the last step put it; at the grazing angles of a road (a ray drops
#: 0.16-0.5 m per m) and the slopes of potholes and humps it is settled to well under 0.01 cm
#: in three.
SHAPE_STEPS = 3


def check_readout(readout: str, relief_head, has_views: bool, cli: bool = False) -> None:
    """Refuse a views' read-out that is not one of ``READOUTS``, the relief one with no view to
    measure it, and a relief head without it; worded for the command line's flags (``cli``) or
    for ``bevgs.reconstruct``'s arguments."""
    relief, head, views = (("--sweep-readout relief", "--relief-head", "--sources") if cli else
                           ("sweep_readout='relief'", "relief_head", "right= or prev="))
    if readout not in READOUTS:
        raise ValueError(f"the views' read-out is one of {', '.join(READOUTS)}, not {readout!r}")
    if readout == "relief" and not has_views:
        raise ValueError(f"{relief} reads the shape the other views measure: give {views}")
    if relief_head is not None and readout != "relief":
        raise ValueError(f"{head} is the relief read-out's: give {relief}")


@dataclass
class StereoPlane:
    """What the views measured of one frame (model world: elevation a + b x + c z in cm,
    x and z in m of the geometry grid)."""

    coef: np.ndarray | None  # (a, b, c) of the views' plane, float64; None: not measured
    cov: np.ndarray | None  # [3, 3] its covariance (cm^2, cm^2/m, cm^2/m^2)
    frame: dict  # the sweep's log entry: sources used, each fallback's reason, pixels, residual_sd
    sources: tuple = ("right",)  # the views asked for
    pose: dict | None = None  # the previous frame's relative pose (``temporal_pose``), real units
    #: with ``readout="relief"``: the relief the views measured about their plane, and its sd
    #: ([164, 64] model-world cm; None where it was not found or not asked for)
    relief_cm: np.ndarray | None = None
    relief_sd: np.ndarray | None = None
    readout: str = "direct"

    @property
    def found(self) -> bool:
        return self.coef is not None


def plane_values(coef: np.ndarray) -> np.ndarray:
    """[164, 64] a + b x + c z of ``coef`` (a, b, c) over the geometry grid (``sweep.plane_map``)."""
    return plane_map(torch.as_tensor(np.asarray(coef, dtype=np.float64))[None])[0].numpy()


def plane_sd(cov: np.ndarray) -> np.ndarray:
    """[164, 64] the sd per grid cell of a plane of covariance ``cov`` [3, 3] (``sweep.plane_sd_map``)."""
    return plane_sd_map(torch.as_tensor(np.asarray(cov, dtype=np.float64))[None])[0].numpy()


def temporal_pose(cur: dict, prev: dict, R_l2c: np.ndarray, T_l2c: np.ndarray, max_distance_m: float) -> dict:
    """The previous frame's pose relative to this one (p_prev = R p + T, real metres; the
    dataset's ``prev_R``, ``prev_T``) from the two frames' INS records ``cur``, ``prev``
    (``frames.frame_relative_pose`` through the mount ``R_l2c``, ``T_l2c``): {"R", "T_m",
    "distance_m", "time"}. Refused, with the reason, when a record lacks the position or the
    attitude, when they are of two drives (their ``path``), of one time, or when the camera
    moved ``max_distance_m`` or more between them (``sweep.MAX_SOURCE_DISTANCE_M``)."""
    from ..frames import frame_relative_pose
    from .camera_file import CameraFileError

    keys = ("lon", "lat", "alt") + V.ATTITUDE_KEYS
    for what, record in (("this frame's", cur), ("the previous frame's", prev)):
        missing = [k for k in keys if k not in record]
        if missing:
            raise CameraFileError(f"{what} INS record lacks {missing}: the previous frame's pose relative to this "
                                  f"one (--sources prev) needs both records' {', '.join(keys)}")
        V.ins_record(record, f"{what} INS record", keys=keys, error=CameraFileError)
    if cur.get("path") is not None and prev.get("path") is not None and cur["path"] != prev["path"]:
        raise CameraFileError(f"the previous frame ({prev.get('time', '?')}) is of the drive {prev['path']!r} and this "
                              f"frame of {cur['path']!r}: --sources prev takes the previous frame of the same drive")
    if cur.get("time") is not None and cur.get("time") == prev.get("time"):
        raise CameraFileError(f"the previous frame's INS record is this frame's own (time {cur['time']}): give the "
                              "record of the drive's previous frame")
    R, T = frame_relative_pose(cur, prev, np.asarray(R_l2c, dtype=np.float64), np.asarray(T_l2c, dtype=np.float64))
    distance = float(np.linalg.norm(T))
    if not distance < max_distance_m:
        raise CameraFileError(f"the previous frame ({prev.get('time', '?')}) is {distance:.1f} m from this one by "
                              f"their INS records; --sources prev takes a neighbour closer than {max_distance_m:g} m "
                              "(the drive's previous frame)")
    return {"R": R.tolist(), "T_m": T.tolist(), "distance_m": round(distance, 6), "time": prev.get("time")}


def temporal_mount(spec, calib=None) -> tuple[np.ndarray, np.ndarray]:
    """(R_l2c, T_l2c) the INS records are turned into camera poses by: an RSRD calibration
    pickle's (``calib``), or, for a camera file, its pitch and roll as the mount on a vehicle
    whose INS is at the camera (as ``bevgs map --images --camera`` takes it)."""
    if calib is not None:
        from pathlib import Path

        from ..data.rsrd import load_calibration

        cal = load_calibration(Path(calib))
        return cal.R, np.asarray(cal.T, dtype=np.float64).reshape(3)
    from .camera_file import camera_mount

    return camera_mount(spec.pitch, spec.roll), np.zeros(3)


def measure_stereo_plane(left: torch.Tensor, K: np.ndarray, R_vert2cam: np.ndarray, R_l2c: np.ndarray | None = None,
                         prior_offset_cm: float | None = None, name: str = "frame", *,
                         right: torch.Tensor | None = None, baseline_m: float | None = None,
                         prev: torch.Tensor | None = None, prev_R: np.ndarray | None = None,
                         prev_T: np.ndarray | None = None, readout: str = "direct") -> StereoPlane:
    """The views' plane of one frame (``SweepRoad``, the ``readout`` direct, or relief: the
    plane and the relief about it, aligned on the same pixels): ``left`` and the views,
    ``right`` and ``prev`` [1, 3, H, W], the cropped frames at full resolution, K their
    intrinsics; ``baseline_m`` and the previous frame's pose ``prev_R``, ``prev_T``
    (p_prev = R p + T) in the model world; ``R_l2c`` the mount (None: a level car),
    ``prior_offset_cm`` (model-world cm) the car-plane prior's raise."""
    R_v = torch.as_tensor(np.asarray(R_vert2cam), dtype=torch.float32)[None]
    mount = (torch.as_tensor(np.asarray(R_l2c), dtype=torch.float32)[None] if R_l2c is not None
             else R_v @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32))
    batch = {"image": left, "K": torch.as_tensor(np.asarray(K), dtype=torch.float32)[None], "R_vert2cam": R_v,
             "R_l2c": mount, "time": [name]}
    sources = []
    if right is not None:
        sources.append("right")
        batch.update(right_image=right, baseline=torch.tensor([float(baseline_m)]))
    if prev is not None:
        sources.append("prev")
        batch.update(prev_image=prev, has_prev=torch.tensor([True]),
                     prev_R=torch.as_tensor(np.asarray(prev_R), dtype=torch.float32)[None],
                     prev_T=torch.as_tensor(np.asarray(prev_T), dtype=torch.float32)[None])
    if not sources:
        raise ValueError("no view to measure the plane from: give the right image or the previous frame")
    if prior_offset_cm is not None:
        batch["prior_offset_cm"] = torch.tensor([float(prior_offset_cm)])
    check_readout(readout, None, has_views=bool(sources))
    sweep = SweepRoad(sources=tuple(sources), height=REF_PLANE_Y, readout=readout).eval()
    sweep.fallback_keeps = "the model's own prediction"
    with torch.no_grad():
        out = run_model(sweep, batch)
    frame = out["sweep_frames"][0]
    cov = out["plane_cov"][0].double().numpy()
    if not np.isfinite(cov).all():
        return StereoPlane(None, None, frame, tuple(sources), readout=readout)
    plane = StereoPlane(out["plane_coef"][0].double().numpy(), cov, frame, tuple(sources), readout=readout)
    if readout == "relief" and bool(out["relief_found"][0]):
        plane.relief_cm = out["relief_cm"][0].double().numpy()
        plane.relief_sd = out["relief_sd"][0].double().numpy()
    return plane


def stereo_plane_of(image, spec, cfg, R_l2c=None, prior_offset_cm=None, name: str = "frame", *,
                    right=None, prev=None, prev_pose: dict | None = None, readout: str = "direct") -> StereoPlane:
    """``measure_stereo_plane`` of a user's frame: ``image``, its ``right`` partner and the
    drive's ``prev`` frame (PIL images of one size; ``prev_pose`` its ``temporal_pose``, real
    metres), framed as ``infer.reconstruct.prepare_input`` frames the image, at full
    resolution; ``prior_offset_cm`` in real cm."""
    from .reconstruct import prepare_input, world_scale

    full = copy.deepcopy(cfg)
    full.data.image_scale = 1.0
    if right is not None and image.size != right.size:
        raise ValueError(f"the right image is {right.size[0]}x{right.size[1]} and the left "
                         f"{image.size[0]}x{image.size[1]}: a stereo pair is two images of one size")
    if prev is not None and image.size != prev.size:
        raise ValueError(f"the previous frame's image is {prev.size[0]}x{prev.size[1]} and this frame's "
                         f"{image.size[0]}x{image.size[1]}: the previous frame is an image of the same camera, "
                         "of one size")
    if prev is not None and prev_pose is None:
        raise ValueError("the previous frame needs its pose relative to this one (temporal_pose of the two "
                         "frames' INS records)")
    left, camera, _ = prepare_input(image, spec, full)
    s = world_scale(spec)
    views = {}
    if right is not None:
        views.update(right=prepare_input(right, spec, full)[0], baseline_m=camera.baseline)
    if prev is not None:  # the model world: translations divided by the world's scale
        views.update(prev=prepare_input(prev, spec, full)[0], prev_R=np.asarray(prev_pose["R"]),
                     prev_T=np.asarray(prev_pose["T_m"]) / s)
    offset = None if prior_offset_cm is None else prior_offset_cm / s
    plane = measure_stereo_plane(left, camera.K, camera.R_vert2cam, R_l2c, offset, name, readout=readout, **views)
    plane.pose = prev_pose
    return plane


def _real_plane(coef: np.ndarray, cov: np.ndarray, s: float) -> dict:
    """A model-world plane and its covariance in real units (a in cm, b and c in cm per m:
    the elevation and x, z all scale by ``s``), with its sd's mean over the grid."""
    D = np.diag([s, 1.0, 1.0])
    return {"coef": [float(v) for v in D @ coef], "cov": (D @ cov @ D).tolist(),
            "sd_cm": float(s * plane_sd(cov).mean())}


def grid_values(values: np.ndarray, x: torch.Tensor, z: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """``values`` [nz, nx] of the grid's cells at the points (x, z; m, tensors of one shape),
    bilinear between the cell centres and the edge cells' beyond them (float64)."""
    v = torch.as_tensor(np.asarray(values, dtype=np.float64))[None, None]
    u = (x.double() - grid.x_min) / (grid.x_max - grid.x_min) * 2.0 - 1.0
    w = (grid.z_max - z.double()) / (grid.z_max - grid.z_min) * 2.0 - 1.0  # row 0 is the far edge
    pts = torch.stack([u, w], -1).reshape(1, 1, -1, 2)
    return F.grid_sample(v, pts, mode="bilinear", padding_mode="border", align_corners=False).view(x.shape)


def along_rays(g, delta: np.ndarray, shape_cm: np.ndarray | None = None):
    """The Gaussians ``g`` (model world, the camera at the origin of the vertical frame) moved
    onto the surface the plane ``delta`` (a, b, c; cm) raises, each along its ray from the left
    camera, and scaled with its distance: their colours were read along those rays, so the
    input view renders as it did and the other views get the new plane's parallax. Under each
    Gaussian the road is taken as level (the relief's slope times a few cm along the ray)::

        lambda = (100 y - a) / (100 y + b x + c z),   mean -> lambda mean,  scale -> lambda scale

    ``shape_cm`` ([164, 64] cm, the relief read-out's change of shape) then raises each one
    along its ray the same way, by its value where the Gaussian lands (``grid_values``; a fixed
    point from where the plane put it, ``SHAPE_STEPS`` steps): lambda' = (100 y - s) / (100 y)."""
    p = g.means.double()
    y100 = 100.0 * p[..., 1]
    lam = (y100 - delta[0]) / (y100 + delta[1] * p[..., 0] + delta[2] * p[..., 2])
    if shape_cm is not None:
        q = p * lam[..., None]
        lam_s = torch.ones_like(lam)
        for _ in range(SHAPE_STEPS):
            r = q * lam_s[..., None]
            lam_s = (100.0 * q[..., 1] - grid_values(shape_cm, r[..., 0], r[..., 2])) / (100.0 * q[..., 1])
        lam = lam * lam_s
    return replace(g, means=(p * lam[..., None]).to(g.means.dtype),
                   scales=(g.scales.double() * lam[..., None]).to(g.scales.dtype))


def apply_stereo_plane(rec, plane: StereoPlane, relief_head=None) -> dict:
    """Put ``rec`` (``infer.reconstruct.Reconstruction``, in place) on the weighted mean of
    its own plane and the views' ``plane``: its elevation, uncertainty and Gaussians; returns
    what ``summary.json`` records of it (``stereo_plane``). Where the views measured a relief
    too (``readout="relief"``), the map is the relief read-out instead (``apply_relief``, with
    ``relief_head``)."""
    if plane.found and plane.relief_cm is not None:
        return apply_relief(rec, plane, relief_head)
    s = rec.scale
    mono = rec.elevation / s  # model-world cm, NaN where not valid
    valid = np.isfinite(mono)
    own = plane_coefficients(torch.as_tensor(mono, dtype=torch.float64)[None], torch.as_tensor(valid)[None])[0].numpy()
    record = _record(rec, plane, own)
    if plane.readout == "relief":
        record["relief"] = {"measured": False, "note": "the views measured no relief: the plane alone"}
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
    record["plane_shift_cm"] = _shift_said(s * shift)
    return record


def apply_relief(rec, plane: StereoPlane, relief_head=None) -> dict:
    """Put ``rec`` (in place) on the relief read-out of the views' ``plane`` and relief
    (``model.sweep_plane.relief_readout``, as ``bevgs eval --sweep-readout relief`` reads it):
    the views' surface plane weighed against the network's own (over the whole grid, from
    ``rec.model_elevation``) and the shape on it from the two shapes, by the relief head
    (``relief_head``: None the shipped one, a file, a ``ReliefHead``, or "none": their mean).
    The Gaussians move onto it along their rays (``along_rays``: the plane's change, then the
    shape's)."""
    head, head_source = resolve_relief_head(relief_head)
    s = rec.scale
    valid = np.isfinite(rec.elevation)
    mono = _whole_map(rec)
    e = torch.as_tensor(mono, dtype=torch.float32)[None]
    own = plane_coefficients(e.double(), torch.ones_like(e, dtype=torch.bool))
    sw = {"plane_coef": torch.as_tensor(plane.coef)[None], "plane_cov": torch.as_tensor(plane.cov)[None],
          "relief_cm": torch.as_tensor(plane.relief_cm)[None], "relief_sd": torch.as_tensor(plane.relief_sd)[None]}
    with torch.no_grad():
        coef, cov, elevation, uncertainty, _ = relief_readout(e, torch.as_tensor(rec.uncertainty / s)[None].float(),
                                                         own, sw, head)
    coef, cov, own = coef[0].numpy(), cov[0].numpy(), own[0].numpy()
    elevation = elevation[0].double().numpy()
    delta = coef - own
    shape_change = elevation - (mono + plane_values(delta))
    record = _record(rec, plane, own)
    rec.elevation = np.where(valid, s * elevation, np.nan).astype(np.float32)
    rec.uncertainty = (s * uncertainty[0].numpy()).astype(np.float32)
    rec.uncertainty_kind = "relief read-out: weighted plane sd and the relief's spread"
    if rec.gaussians is not None:
        rec.gaussians = along_rays(rec.gaussians, delta, shape_change)
    measured = np.isfinite(plane.relief_sd)
    record.update(views_plane=_real_plane(plane.coef, plane.cov, s),
                  weighted_plane=_real_plane(coef, cov, s),
                  plane_shift_cm=_shift_said(s * plane_values(delta)))
    record["relief"] = {
        "measured": True, "head": head_source or "none (the mean of the two shapes)",
        "cells_measured": int((measured & valid).sum()),
        "shape_change_cm": {"mean_abs": round(float(s * np.abs(shape_change[valid]).mean()), 4),
                            "max_abs": round(float(s * np.abs(shape_change[valid]).max()), 4)}}
    return record


def _whole_map(rec) -> np.ndarray:
    """[164, 64] model-world cm: the network's elevation on every cell (``rec.model_elevation``),
    or, for a reconstruction made without it, the valid cells' with their plane beyond them."""
    if rec.model_elevation is not None:
        return np.asarray(rec.model_elevation, dtype=np.float64)
    mono = rec.elevation / rec.scale
    valid = np.isfinite(mono)
    own = plane_coefficients(torch.as_tensor(mono, dtype=torch.float64)[None], torch.as_tensor(valid)[None])[0].numpy()
    return np.where(valid, mono, plane_values(own))


def _record(rec, plane: StereoPlane, own: np.ndarray) -> dict:
    s = rec.scale
    record = {"sources": list(plane.sources), "measured": plane.found, "frame": plane.frame, "readout": plane.readout,
              "units": "real: elevation a + b x + c z (a in cm, b and c in cm per m; x, z in m of the grid); "
                       "cov its covariance; sd_cm the plane's sd, mean over the grid",
              "own_plane": {"coef": [float(v) for v in np.diag([s, 1.0, 1.0]) @ own]}}
    if plane.pose is not None:
        record["prev_pose"] = {**plane.pose, "convention": "p_prev = R p + T (the camera frames, T in m)"}
    return record


def _shift_said(shift: np.ndarray) -> dict:
    return {"mean": round(float(shift.mean()), 4),
            "far_near": [round(float(shift[0].mean()), 4), round(float(shift[-1].mean()), 4)]}

"""A drive for the model: its camera, and each of its frames through the model in the units
a map fuses (``bevgs map``).

The frames and INS records are read by ``bevgs.data.drive``; here the drive gets its camera
(a ``CameraSpec``: from the dataset's rig calibration, a user's camera file or an RSRD
calibration pickle), and ``frame_maps`` runs the model on one frame for
``bevgs.mapping.build.build_map``.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from ..data.drive import Drive, DriveError, DriveFrame, dataset_drive, image_files, image_frames
from ..data.ins import read_ins_file
from ..data.rsrd import Calibration, load_calibration, load_gt
from ..frames import REF_PLANE_Y, valid_elevation_mask
from ..mapping.fusion import FrameMaps
from ..mapping.placement import FramePlacement
from .camera_file import CameraSpec, camera_mount, load_camera_file
from .reconstruct import load_user_image, predict, prepare_input, world_scale


def rig_camera(cal: Calibration) -> CameraSpec:
    """The left camera of an RSRD rig calibration, level (each frame's pitch and roll come
    from its INS attitude), at the reference plane's height."""
    return CameraSpec(cal.K, cal.width, cal.height, 0.0, 0.0, REF_PLANE_Y, cal.baseline_m)


def drive_from_dataset(root, sequence: str | None = None, layout=None) -> Drive:
    """The frames of ``sequence`` from an RSRD-layout dataset (``data.drive.dataset_drive``)
    with the camera of its rig calibration."""
    drive, cal = dataset_drive(root, sequence, layout)
    drive.camera = rig_camera(cal)
    return drive


def _user_camera(camera, calib) -> tuple[CameraSpec, np.ndarray, np.ndarray, dict]:
    """(camera, R_l2c, T_l2c, source) of a user's drive: a camera file (its pitch and roll the
    mount on the vehicle, the INS at the camera) or an RSRD calibration pickle (the rig's R, T)."""
    if (camera is None) == (calib is None):
        raise DriveError("give the camera as --camera FILE or as --calib PKL (one of them)")
    if camera is not None:
        spec = load_camera_file(camera)
        return (spec, camera_mount(spec.pitch, spec.roll), np.zeros(3),
                {"camera": str(camera), "mount": "camera file pitch/roll on the INS frame, INS at the camera"})
    cal = load_calibration(Path(calib))
    return rig_camera(cal), cal.R, cal.T, {"calibration": str(calib)}


def drive_from_images(images, ins, camera=None, calib=None, name: str | None = None) -> Drive:
    """A user's drive: a folder of images named by their time, an INS file (``data.ins``), and
    the camera (a camera file, whose pitch and roll are the mount on the vehicle, INS at the
    camera; or an RSRD calibration pickle with the rig's R, T)."""
    images = Path(images)
    paths = image_files(images)
    records = {r["time"]: r for r in read_ins_file(Path(ins), DriveError)}
    spec, R_l2c, T_l2c, src = _user_camera(camera, calib)
    frames, unposed = image_frames(paths, records, ins)
    return Drive(name or images.name, frames, R_l2c, np.asarray(T_l2c, float).reshape(3), spec,
                 dict(src, kind="images", images=str(images), ins=str(ins), unposed_images=unposed))


def frame_maps(model, cfg, drive: Drive, frame: DriveFrame, pl: FramePlacement, with_gt: bool = True,
               R_l2c: np.ndarray | None = None, prior_offset_cm: float | None = None, sources=(),
               prev: DriveFrame | None = None, readout: str = "direct", relief_head=None):
    """Run the model on one frame -> (FrameMaps in real units, seconds the model took);
    ``R_l2c``: the mount to give the model (default: the drive's); ``prior_offset_cm``: real
    cm to raise its car-plane prior by; ``sources`` ("right", "prev"): put the frame on the
    weighted mean of its own plane and the one the direct alignment over those views measures
    (``infer.stereo``; ``maps.stereo`` says what it did), the previous one ``prev``, the drive's
    frame before this one (None: the first); ``readout`` "relief" (``infer.stereo.READOUTS``):
    the views' relief too, read out with the network's shape by ``relief_head``
    (``infer.stereo.apply_relief``)."""
    spec = replace(drive.camera, pitch=pl.pitch, roll=pl.roll)
    image = load_user_image(frame.image)
    x, camera, _ = prepare_input(image, spec, cfg)
    s = world_scale(spec)
    mount = drive.R_l2c if R_l2c is None else R_l2c
    rec = predict(model, x, camera, scale=s, R_l2c=mount, prior_offset_cm=prior_offset_cm,  # the prior reads both
                  source=frame.image)
    said = _views_plane(rec, image, spec, cfg, drive, frame, prev, mount, prior_offset_cm, sources, readout,
                        relief_head) if sources else None
    maps = FrameMaps(rec.elevation, rec.uncertainty, s, spec.camera_height, stereo=said)
    if rec.gaussians is not None:
        g = rec.gaussians
        maps.gaussian_means = g.means.detach().double().cpu().numpy() * s
        maps.gaussian_sh = g.sh.detach().float().cpu().numpy()
    if with_gt and frame.gt is not None:
        gt, mask = load_gt(frame.gt)
        maps.gt, maps.gt_valid = gt, valid_elevation_mask(gt, mask)
    return maps, rec.timings.get("predict_s", 0.0)


def _views_plane(rec, image, spec, cfg, drive: Drive, frame: DriveFrame, prev: DriveFrame | None, mount,
                 prior_offset_cm, sources, readout: str = "direct", relief_head=None) -> dict:
    """Put ``rec`` on the weighted mean of its own plane and the views' (``frame_maps``'s
    ``sources``); returns what it did. A previous frame that is not there (the drive's first)
    or not usable (``infer.stereo.temporal_pose`` refuses it: too far, another drive) leaves the
    other views, or the frame's own plane, and the reason is recorded."""
    from ..sweep import MAX_SOURCE_DISTANCE_M
    from .camera_file import CameraFileError
    from .stereo import StereoPlane, apply_stereo_plane, stereo_plane_of, temporal_pose

    views, skipped = {}, {}
    if "right" in sources:
        if frame.right is None:
            raise DriveError(f"{frame.image}: no right image beside it (the stereo sweep of --sources right "
                             "reads the right_half image of an RSRD-layout drive)")
        views["right"] = load_user_image(frame.right)
    if "prev" in sources:
        if prev is None:
            skipped["prev"] = "the drive's first frame has no previous frame"
        else:
            try:
                views["prev_pose"] = temporal_pose(frame.record, prev.record, drive.R_l2c, drive.T_l2c,
                                                   MAX_SOURCE_DISTANCE_M)
                views["prev"] = load_user_image(prev.image)
            except CameraFileError as e:
                skipped["prev"] = str(e)
    if "right" in views or "prev" in views:
        plane = stereo_plane_of(image, spec, cfg, mount, prior_offset_cm, frame.time, readout=readout, **views)
    else:
        plane = StereoPlane(None, None, {"time": frame.time, "sources_used": [], "fallback": {}}, tuple(sources),
                            readout=readout)
    plane.frame.setdefault("fallback", {}).update(skipped)
    plane.sources = tuple(sources)
    return apply_stereo_plane(rec, plane, relief_head)

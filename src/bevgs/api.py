"""The Python API: what ``import bevgs`` offers (the CLI's commands, as functions).

::

    import bevgs
    model = bevgs.load_model()                       # the shipped model, or a file / training run
    rec = bevgs.reconstruct("road.jpg", camera="examples/camera.yaml", model=model)
    rec.elevation, rec.uncertainty                   # [164, 64] cm (NaN where unseen)
    rec.gaussians                                    # GridGaussians, real metres
    rec.save("rec/")                                 # the files of ``bevgs reconstruct``

``reconstruct`` runs the same steps as ``bevgs reconstruct`` (``bevgs.infer.reconstruct``):
the camera, the image's view, the model, and the plane the model's prior is built from.
This module holds no method of its own; it may import any bevgs package.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .infer.camera_file import CameraFileError, CameraSpec
from .model.loading import LoadedModel
from .plane import PLANES, check_plane  # PLANES: the planes reconstruct(plane=...) takes, as --plane


@dataclass
class Reconstruction:
    """The road ahead of one image, in real units.

    ``elevation``, ``uncertainty``: [164, 64] float32 cm, row 0 the far edge (NaN where a
    cell is not seen); ``gaussians``: ``bevgs.render.GridGaussians`` in metres in the
    vertical frame (None for a geometry-only model); ``grid``: the map's extent and cell
    size; ``notes``: what was done to the input and the plane (one line each)."""

    elevation: np.ndarray  # [164, 64] cm
    uncertainty: np.ndarray  # [164, 64] cm
    gaussians: object | None
    grid: dict
    camera: CameraSpec
    model: LoadedModel
    plane: str = "car"
    notes: list[str] = field(default_factory=list)
    meta: dict = field(default_factory=dict)  # what summary.json records of the plane fits
    _rec: object = None  # bevgs.infer.reconstruct.Reconstruction (model world)
    _image: object = None  # the network input [1, 3, H, W]

    def save(self, out, overwrite: bool = False, video_frames: int = 40, backend: str = "auto",
             progress=lambda line: None) -> list[Path]:
        """Write the files of ``bevgs reconstruct`` into the folder ``out`` (refused if it
        holds an earlier result, unless ``overwrite``); returns the paths written."""
        from .infer.reconstruct import write_outputs, write_summary
        from .outdir import result_folder

        with result_folder(out, "reconstruct", overwrite) as folder:
            real = {"left": self._image[0].permute(1, 2, 0).numpy()}
            written = write_outputs(self._rec, folder, real, video_frames=video_frames, backend=backend,
                                    progress=progress)
            meta = {"input": "; ".join(self.notes), "model": self.model.describe(), "preset": self.model.config.preset,
                    "camera": self.camera.to_dict(), "plane": self.plane, "refine_iterations": 0,
                    "warnings": [], "uncertainty": self._rec.uncertainty_kind, **self.meta}
            written.append(write_summary(folder, self._rec, meta, written))
        return written


def load_model(model: str | Path | None = None, device: str = "cpu") -> LoadedModel:
    """The model at ``model``: a ``.safetensors`` model file, an ``.onnx`` predictor
    (``bevgs export --format onnx``), a training run folder or checkpoint; None: the
    shipped model. ``.model`` is the ``torch.nn.Module`` (or the onnxruntime predictor),
    ``.config`` its ``Config``."""
    from .model.loading import load_model as _load

    return _load(model, device=device, onnx_ok=True)


def camera_spec(camera=None, calib=None, ins=None) -> CameraSpec:
    """A ``CameraSpec`` from a camera file (path), a spec, or an RSRD calibration pickle
    (``calib``) with the frame's INS record (``ins``: a dict, or a JSON file)."""
    from .infer.camera_file import camera_from_rsrd, load_camera_file, load_ins_record

    if isinstance(camera, CameraSpec):
        return camera
    if camera is not None:
        if calib is not None or ins is not None:
            raise CameraFileError("give either camera= or calib= with ins=, not both")
        return load_camera_file(camera)
    if calib is None or ins is None:
        raise CameraFileError("no camera: give camera= (a camera file or CameraSpec), or calib= with ins=")
    record = ins if isinstance(ins, dict) else load_ins_record(ins)
    return camera_from_rsrd(calib, record)


def reconstruct(image, camera=None, *, calib=None, ins=None, model: LoadedModel | str | Path | None = None,
                plane: str = "car", drive: list[dict] | None = None, right=None, prev=None,
                prev_ins=None, sweep_readout: str = "direct", relief_head=None) -> Reconstruction:
    """Reconstruct the road ahead of ``image`` (a path or a PIL image).

    ``camera``: a camera file or ``CameraSpec``; or ``calib`` (RSRD calibration pickle)
    with ``ins`` (the frame's INS record). ``model``: a ``load_model`` result or what it
    takes (default: the shipped model). ``plane`` (one of ``PLANES``, as ``--plane`` on the
    command line): what the model's car-plane prior is built from: ``car`` (the mount as
    calibrated), ``lanes`` (turned by the image's lane markings), ``track`` / ``track-past``
    (moved by the road under ``drive``: the INS records of the drive's other frames, or its
    earlier ones alone, e.g. an index chunk read with ``bevgs.data.rsrd.load_index``; records
    of other drives are left out; needs ``calib``), each with the priors of the model's
    config (``config.plane``, ``bevgs.config.PlaneConfig``). ``right`` (a path or a PIL image
    of the stereo partner, the same size): the map on the weighted mean of its own plane and the
    one the direct alignment over the pair measures, as ``--sources right`` (``bevgs.infer.stereo``;
    ``meta["stereo_plane"]`` says what it measured and did). ``prev`` (a path or a PIL image of
    the drive's previous frame, the same camera and size) with ``prev_ins`` (its INS record, a
    dict or a JSON file, as ``ins``; both with lon, lat, alt, yaw, pitch and roll) adds that
    frame to the views, as ``--sources prev`` with ``--prev-ins``: its pose relative to this
    frame from the two records, through ``calib``'s mount (with ``camera``, the camera's pitch
    and roll as the mount, the INS at the camera; ``ins`` then serves the pose alone).
    ``sweep_readout="relief"`` (as ``--sweep-readout relief``) has the views measure the shape
    about their plane too, read out with the model's own by ``relief_head`` (None: the shipped
    relief head; a ``bevgs train relief-head`` file; ``"none"``: the mean of the two shapes)."""
    from PIL import Image

    from .infer.reconstruct import height_note, load_user_image, predict, prepare_input, world_scale
    from .infer.stereo import check_readout

    check_plane(plane)
    check_readout(sweep_readout, relief_head, right is not None or prev is not None)
    spec = camera_spec(camera, calib, None if camera is not None and prev is not None else ins)
    prev_pose = _prev_pose(spec, calib, ins, prev, prev_ins)
    loaded = model if isinstance(model, LoadedModel) else load_model(model)
    pil = image if isinstance(image, Image.Image) else load_user_image(Path(image))
    cfg = loaded.config
    x, cam, note = prepare_input(pil, spec, cfg)
    notes = [note] + [w for w in [height_note(spec)] if w]
    R_l2c, offset, meta, track = spec.R_l2c, None, {}, None
    if plane != "car":
        from .model.inputs import require_mount

        require_mount(loaded.model, f"plane={plane!r}")
    if plane == "lanes":
        from .infer.reconstruct import lane_pitch_mount

        R_l2c, lanes = lane_pitch_mount(pil, spec, cfg)
        meta["lane_pitch"] = lanes.to_dict(cfg.plane)
    elif plane in ("track", "track-past"):
        R_l2c, offset, track = _track(loaded, spec, calib, ins, drive, plane)
        meta["track_plane"] = {**track.to_dict(), "offset_given": offset is not None}
    rec = predict(loaded.model, x, cam, scale=world_scale(spec), R_l2c=R_l2c, prior_offset_cm=offset)
    if track is not None:
        from .frames import GEOMETRY_GRID
        from .plane.track import elevation_sd

        rec.uncertainty = elevation_sd(rec.uncertainty, track.sd_map(GEOMETRY_GRID.scaled(rec.scale))).astype(np.float32)
        rec.uncertainty_kind = "bin spread + track plane sd"
    if right is not None or prev is not None:
        from .infer.stereo import apply_stereo_plane, stereo_plane_of

        views = {}
        for key, view in (("right", right), ("prev", prev)):
            if view is not None:
                views[key] = view if isinstance(view, Image.Image) else load_user_image(Path(view))
        name = "frame" if isinstance(image, Image.Image) else Path(image).name  # the sweep log's time, as the CLI's
        plane_of_views = stereo_plane_of(pil, spec, cfg, R_l2c, offset, name, prev_pose=prev_pose,
                                         readout=sweep_readout, **views)
        meta["stereo_plane"] = apply_stereo_plane(rec, plane_of_views, relief_head)
    return Reconstruction(rec.elevation, rec.uncertainty, rec.real_gaussians(), rec.grid(), spec, loaded, plane,
                          notes, meta, rec, x)


def _prev_pose(spec: CameraSpec, calib, ins, prev, prev_ins) -> dict | None:
    """The previous frame's pose relative to this one (``infer.stereo.temporal_pose``) of
    ``prev=`` from ``ins`` and ``prev_ins``; None without ``prev``."""
    from .infer.camera_file import load_ins_record
    from .infer.stereo import temporal_mount, temporal_pose
    from .sweep import MAX_SOURCE_DISTANCE_M

    if prev is None:
        if prev_ins is not None:
            raise CameraFileError("prev_ins= is the previous frame's INS record: give its image with prev=")
        return None
    if ins is None or prev_ins is None:
        raise CameraFileError("prev= needs the INS records of this frame and the previous one: give ins= and "
                              "prev_ins= (dicts or JSON files with lon, lat, alt, yaw, pitch, roll)")
    cur, before = (r if isinstance(r, dict) else load_ins_record(r) for r in (ins, prev_ins))
    R_l2c, T_l2c = temporal_mount(spec, calib)
    return temporal_pose(cur, before, R_l2c, T_l2c, MAX_SOURCE_DISTANCE_M)


def _track(loaded: LoadedModel, spec: CameraSpec, calib, ins, drive, plane: str):
    """(mount, prior offset in cm or None, TrackPlane) of ``plane="track"`` / ``"track-past"``."""
    import torch

    from .data.rsrd import load_calibration
    from .infer.camera_file import load_ins_record
    from .plane.track import frame_track_plane

    if calib is None or ins is None or not drive:
        raise CameraFileError(f"plane={plane!r} reads the other frames of the drive: give calib=, ins= and drive= "
                              "(the INS records of the drive's other frames)")
    record = ins if isinstance(ins, dict) else load_ins_record(ins)
    cal = load_calibration(Path(calib))
    tp = frame_track_plane(record, drive, cal.R, cal.T, spec.camera_height, plane == "track-past",
                           loaded.config.plane)
    if not tp.usable:
        return spec.R_l2c, None, tp
    takes_offset = "prior_offset_cm" in getattr(loaded.model, "optional_inputs", ())
    mount = tp.mount(torch.as_tensor(np.asarray(spec.R_l2c, dtype=np.float64))).numpy()
    return mount, tp.offset_cm if takes_offset else None, tp


def synth(out, sequences: int = 2, frames: int = 8, seed: int = 0, **options) -> dict:
    """Write a synthetic dataset in the RSRD layout into ``out`` (``bevgs synth``);
    ``options`` are ``bevgs.data.synth.SynthConfig`` fields. Returns its manifest."""
    from .data.synth import SynthConfig, write_dataset

    return write_dataset(Path(out), SynthConfig(sequences=sequences, frames=frames, seed=seed, **options))

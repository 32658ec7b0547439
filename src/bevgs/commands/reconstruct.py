"""``bevgs reconstruct IMAGE --out DIR``: the road ahead of one image, everything written."""

from __future__ import annotations

from pathlib import Path

from ._args import (OLD_LANE_PITCH, OLD_TRACK_PLANE, add_plane_argument, add_readout_arguments,
                    check_readout_arguments, sources_type)
from ._types import arg_float, arg_int

#: ``--sources`` here: the stereo partner and the drive's previous frame.
reconstruct_sources = sources_type("reconstruct", ("right", "prev"), "needs the frame after this one, which a "
                                   "reconstruction does not have (bevgs eval --sources)")


def register(sub):
    p = sub.add_parser(
        "reconstruct", help="reconstruct the road ahead of one image (elevation, Gaussians, renders, video)",
        description="Predict the elevation map and grid Gaussians of the road ahead of IMAGE and write maps, "
                    "figures, a PLY, novel-view renders, a fly-forward video and summary.json. The camera is a "
                    "YAML/JSON camera file (--camera, see examples/camera.yaml) or an RSRD calibration pickle "
                    "with the frame's INS record (--calib with --ins, or --index and --time).")
    p.add_argument("image", help="JPEG/PNG image of the road ahead")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier result in --out (the files bevgs wrote there are removed first)")
    p.add_argument("--camera", help="camera file (YAML/JSON): K, width, height, camera_height, pitch_deg, roll_deg")
    p.add_argument("--calib", help="RSRD calibration pickle (calib_<date>_half.pkl)")
    p.add_argument("--ins", help="the frame's INS record as JSON (keys yaw, pitch, roll in degrees)")
    p.add_argument("--index", help="RSRD index pickle holding the frame's record (with --time)")
    p.add_argument("--time", help="the frame's time string in --index (default: the image file name)")
    p.add_argument("--right", help="the real right image, shown beside the rendered right view (and, with "
                                   "--sources right, matched)")
    p.add_argument("--sources", type=reconstruct_sources,
                   help="right, prev or right,prev: put the model's shape on the weighted mean (inverse "
                        "covariances) of its own road plane and the one aligned directly on the image and these "
                        "views (no learning; bevgs.infer.stereo): right the --right image, prev the drive's "
                        "previous frame (--prev); the elevation and uncertainty move by one plane, the Gaussians "
                        "onto it along their rays, and summary.json says what was measured (stereo_plane)")
    add_readout_arguments(p, "the frame")
    p.add_argument("--prev", help="the drive's previous frame (its left image, of this camera and size), for "
                                  "--sources prev; its pose relative to this frame comes from the two frames' INS "
                                  "records: with --index from the index (--prev-time), with --ins from --prev-ins")
    p.add_argument("--prev-time", help="the previous frame's time string in --index, the same drive's record "
                                       "(default: the --prev file name)")
    p.add_argument("--prev-ins", help="the previous frame's INS record as JSON, beside --ins (both with lon, lat, "
                                      "alt, yaw, pitch, roll; with --camera, --ins gives this frame's for the pose "
                                      "alone, the camera file's pitch and roll the mount, the INS at the camera)")
    p.add_argument("--next", dest="next_image", help="the real next frame, shown beside the rendered next view")
    p.add_argument("--next-distance", type=arg_float(0.0, 50.0, open_lo=True), default=1.0,
                   help="metres ahead of the next-frame view (default 1.0)")
    p.add_argument("--ckpt", help="model: a .safetensors model file, a training run, or an .onnx predictor "
                                  "(bevgs export --format onnx; run by onnxruntime) (default: the shipped model)")
    add_plane_argument(p, "the model's car-plane prior", old={**OLD_LANE_PITCH, **OLD_TRACK_PLANE},
                       extra="; track and track-past read the drive's other frames: give --calib and --index, "
                             "which holds them")
    p.add_argument("--refine", type=arg_int(0, 100000), default=0, metavar="N",
                   help="test-time optimisation iterations (default 0)")
    p.add_argument("--video-frames", type=arg_int(1, 10000), default=40, help="frames of the fly-forward video")
    p.add_argument("--backend", default="auto", help="renderer backend: auto, cpu, torch, gsplat")
    p.set_defaults(func=run)


def camera_spec(args):
    from ..infer.camera_file import CameraFileError, camera_from_rsrd, load_camera_file, load_ins_record

    if args.camera:
        if args.calib or args.index or (args.ins and "prev" not in (args.sources or ())):
            raise CameraFileError("give either --camera or --calib with --ins/--index, not both (with --camera, "
                                  "--ins goes with --sources prev: this frame's INS record, for the previous "
                                  "frame's pose alone)")
        return load_camera_file(args.camera)
    if not args.calib:
        raise CameraFileError("no camera: give --camera FILE, or --calib PKL with --ins JSON or --index PKL")
    if args.ins:
        record = load_ins_record(args.ins)
    elif args.index:
        record, _ = index_records(args)
    else:
        raise CameraFileError("--calib needs the frame's INS record: --ins JSON or --index PKL")
    return camera_from_rsrd(args.calib, record)


def index_records(args) -> tuple[dict, list[dict]]:
    """(the frame's record in ``--index``, the other records of its drive there, in time order)."""
    from ..data.rsrd import load_index
    from ..infer.camera_file import CameraFileError

    time = args.time or Path(args.image).stem
    records = load_index(Path(args.index))
    found = [r for r in records if r["time"] == time]
    if not found:
        raise CameraFileError(f"{args.index}: no record with time {time!r}")
    record = found[0]
    others = sorted((r for r in records if r.get("path") == record.get("path") and r["time"] != time),
                    key=lambda r: r["time"])
    return record, others


def prev_pose_of(args, spec) -> dict | None:
    """The previous frame's pose relative to this one (``infer.stereo.temporal_pose``) for
    ``--sources prev``, from the two frames' INS records: this frame's as ``camera_spec``
    reads it, the previous frame's from ``--prev-ins`` (beside ``--ins``), or else from the
    same ``--index`` (its time ``--prev-time``, or the ``--prev`` file name); None without
    ``--sources prev``."""
    from ..data.rsrd import load_index
    from ..infer.camera_file import CameraFileError, load_ins_record
    from ..infer.stereo import temporal_mount, temporal_pose
    from ..sweep import MAX_SOURCE_DISTANCE_M

    wants = "prev" in (args.sources or ())
    given = [f"--{k.replace('_', '-')}" for k in ("prev", "prev_time", "prev_ins") if getattr(args, k)]
    if not wants:
        if given:
            raise CameraFileError(f"{', '.join(given)}: the previous frame is a view of --sources prev; add prev "
                                  "to --sources")
        return None
    if not args.prev:
        raise CameraFileError("--sources prev matches the drive's previous frame: give its image with --prev")
    if args.prev_ins:
        if not args.ins:
            raise CameraFileError("--prev-ins goes with --ins (this frame's record); with --index the previous "
                                  "frame's record is read from the index (its time: --prev-time, default the "
                                  "--prev file name)")
        if args.prev_time:
            raise CameraFileError("--prev-time looks the previous frame up in --index; --prev-ins gives its record")
        cur, prev = load_ins_record(args.ins), load_ins_record(args.prev_ins)
    elif args.index:  # this frame's record as camera_spec reads it (--ins first), the previous one from the index
        cur = load_ins_record(args.ins) if args.ins else index_records(args)[0]
        time = args.prev_time or Path(args.prev).stem
        found = [r for r in load_index(Path(args.index)) if r["time"] == time]
        if not found:
            raise CameraFileError(f"{args.index}: no record with time {time!r} (the --prev frame's, "
                                  f"{'--prev-time' if args.prev_time else 'from its file name'}): the previous "
                                  "frame must be of this frame's drive, in the same index")
        prev = found[0]
    elif args.ins:
        raise CameraFileError("--sources prev needs the previous frame's INS record: give it with --prev-ins "
                              "JSON (lon, lat, alt, yaw, pitch, roll), as --ins gives this frame's")
    else:
        raise CameraFileError("--sources prev needs the INS records of this frame and the previous one: --index "
                              "PKL (with --calib), or --ins JSON with --prev-ins JSON")
    R_l2c, T_l2c = temporal_mount(spec, args.calib)
    return temporal_pose(cur, prev, R_l2c, T_l2c, MAX_SOURCE_DISTANCE_M)


def track_plane_of(args, spec, config=None):
    """The ``TrackPlane`` of ``--plane track`` / ``track-past``: the frame's record and the other
    ones of its drive in ``--index`` (``track-past``: the earlier ones), with the calibration of
    ``--calib`` and the priors ``config`` (the model's ``PlaneConfig``)."""
    from ..data.rsrd import load_calibration
    from ..infer.camera_file import CameraFileError
    from ..plane.track import frame_track_plane

    if not (args.calib and args.index):
        raise CameraFileError(f"--plane {args.plane} reads the other frames of the drive: give --calib and --index")
    record, others = index_records(args)
    cal = load_calibration(Path(args.calib))
    return frame_track_plane(record, others, cal.R, cal.T, spec.camera_height, args.plane == "track-past", config)


def track_note(tp, takes_offset: bool) -> str:
    """One line on what ``--plane track`` / ``track-past`` found and did."""
    if not tp.usable:
        return "no other frame of this drive in reach in --index: the car plane as it is"
    said = f"{tp.points} frame(s) in reach, {tp.ahead} ahead: tilt {tp.tilt_cm_per_m:+.2f} cm/m"
    if not takes_offset:
        return said + " given to the car plane (this ONNX graph, exported before graphs took a prior offset, " \
                      f"takes none: its {tp.offset_cm:+.2f} cm is left out; export the model again)"
    return said + f", offset {tp.offset_cm:+.2f} cm given to the car plane"


def lane_note(lanes, plane=None) -> str:
    """One line on what ``--plane lanes`` found and did."""
    if not lanes.found:
        return f"{len(lanes.lines)} line(s), fewer than two: the car plane as it is"
    said = f"{len(lanes.lines)} lines, tilt {lanes.tilt_cm_per_m:+.2f} +- {lanes.se_cm_per_m:.2f} cm/m"
    if not lanes.usable:
        return said + ": too uncertain, the car plane as it is"
    return said + f": {lanes.to_dict(plane)['applied_cm_per_m']:+.2f} cm/m given to the car plane"


def stereo_note(said: dict) -> str:
    """One line on what ``--sources`` measured and did (``infer.stereo.apply_stereo_plane``'s record)."""
    frame = said["frame"]
    if not said["measured"]:
        return f"not measured ({frame['fallback']}): the model's own plane"
    left_out = f", left out: {frame['fallback']}" if frame["fallback"] else ""
    return (f"measured on {', '.join(frame['sources_used'])}{left_out} from {frame['pixels']} px (residual sd "
            f"{frame['residual_sd']:.4f}), sd {said['views_plane']['sd_cm']:.2f} cm, weighed with the model's own "
            f"plane {said['weighted_plane']['sd_cm']:.2f} cm: the plane moved {said['plane_shift_cm']['mean']:+.2f} "
            "cm on average" + relief_note(said.get("relief")))


def relief_note(relief: dict | None) -> str:
    """What ``--sweep-readout relief`` added to ``stereo_note``'s line."""
    if relief is None:
        return ""
    if not relief["measured"]:
        return f"; {relief['note']}"
    return (f"; the views' relief on {relief['cells_measured']} cells, read out by {relief['head']}: the shape moved "
            f"{relief['shape_change_cm']['mean_abs']:.2f} cm on average (at most "
            f"{relief['shape_change_cm']['max_abs']:.2f})")


def run(args) -> int:
    from ..outdir import result_folder

    with result_folder(args.out, "reconstruct", args.overwrite, swap=True) as out:
        return _reconstruct(args, out)


def _reconstruct(args, out: Path) -> int:
    import time

    import numpy as np

    from ..infer.outputs import validity_note
    from ..infer.reconstruct import (height_note, image_reading, lane_pitch_mount, load_user_image, predict,
                                     prepare_input, world_scale, write_outputs, write_summary)
    from ..model import load_model

    t0 = time.perf_counter()
    check_readout_arguments(args)
    spec = camera_spec(args)
    prev_pose = prev_pose_of(args, spec)
    if "right" in (args.sources or ()) and not args.right:
        raise ValueError("--sources right matches the right image: give it with --right")
    loaded = load_model(args.ckpt, onnx_ok=True)
    model, cfg = loaded.model, loaded.config
    image = load_user_image(Path(args.image))
    reading = image_reading(image)
    if reading["exif_orientation"] != 1:
        print(f"input: EXIF orientation {reading['exif_orientation']} applied ({reading['applied']}): the image "
              f"is read upright, {image.size[0]}x{image.size[1]}")
    x, camera, note = prepare_input(image, spec, cfg)
    print(f"input: {note}; network input {cfg.data.input_size[1]}x{cfg.data.input_size[0]} ({cfg.preset} preset)")
    warnings = [w for w in (height_note(spec),) if w]
    for w in warnings:
        print(f"warning: {w}")
    R_l2c, lanes, track, offset = spec.R_l2c, None, None, None
    if args.plane != "car":
        from ..model.inputs import require_mount

        require_mount(model, f"--plane {args.plane}")
    if args.plane == "lanes":
        R_l2c, lanes = lane_pitch_mount(image, spec, cfg)
        print(f"lane pitch: {lane_note(lanes, cfg.plane)}")
    if args.plane in ("track", "track-past"):
        import torch

        track = track_plane_of(args, spec, cfg.plane)
        takes_offset = "prior_offset_cm" in getattr(model, "optional_inputs", ())  # not an older ONNX graph
        if track.usable:
            R_l2c = track.mount(torch.as_tensor(np.asarray(spec.R_l2c, dtype=np.float64))).numpy()
            offset = track.offset_cm if takes_offset else None
        print(f"track plane: {track_note(track, takes_offset)}")
    rec = predict(model, x, camera, scale=world_scale(spec), R_l2c=R_l2c, prior_offset_cm=offset, source=args.image)
    partial = validity_note(rec.validity)
    if partial:
        warnings.append(partial)
        print(f"warning: {partial}")
    if track is not None:
        from ..frames import GEOMETRY_GRID
        from ..plane.track import elevation_sd

        rec.uncertainty = elevation_sd(rec.uncertainty, track.sd_map(GEOMETRY_GRID.scaled(rec.scale))).astype(np.float32)
        rec.uncertainty_kind = "bin spread + track plane sd"
    stereo = None
    if args.sources:
        from ..infer.stereo import apply_stereo_plane, stereo_plane_of

        views = {}
        if "right" in args.sources:
            views["right"] = load_user_image(Path(args.right))
        if prev_pose is not None:
            views.update(prev=load_user_image(Path(args.prev)), prev_pose=prev_pose)
        plane = stereo_plane_of(image, spec, cfg, R_l2c, offset, Path(args.image).name,
                                readout=args.sweep_readout, **views)
        stereo = apply_stereo_plane(rec, plane, args.relief_head)
        print(f"plane of the views ({', '.join(args.sources)}): {stereo_note(stereo)}")
    real = {}
    for name, path in (("right", args.right), ("next", args.next_image)):
        if path:
            xr, _, _ = prepare_input(load_user_image(Path(path)), spec, cfg)
            real[name] = xr[0].permute(1, 2, 0).numpy()
    real["left"] = x[0].permute(1, 2, 0).numpy()
    if args.refine > 0:
        if rec.gaussians is None:
            raise ValueError("--refine needs a full model (geometry + texture)")
        from ..infer.refine import RefineConfig, refine

        result = refine(rec.gaussians, camera, x[0], RefineConfig(iterations=args.refine, backend=args.backend))
        rec.gaussians = result.gaussians
        rec.timings["refine_s"] = result.total_s
        rec.timings["refine_ms_per_iteration"] = result.ms_per_iteration
    written = write_outputs(rec, out, real, args.next_distance, args.video_frames, args.backend)
    rec.timings["total_s"] = time.perf_counter() - t0
    meta = {"image": str(args.image), "input": note, "model": loaded.describe(), "preset": cfg.preset,
            "image_reading": reading, "camera": spec.to_dict(), "refine_iterations": args.refine, "warnings": warnings,
            "uncertainty": rec.uncertainty_kind}
    if lanes is not None:
        meta["lane_pitch"] = lanes.to_dict(cfg.plane)
    if track is not None:
        meta["track_plane"] = {**track.to_dict(), "offset_given": offset is not None}
    if stereo is not None:
        meta["stereo_plane"] = stereo
    summary = write_summary(out, rec, meta, written)
    e = rec.elevation[np.isfinite(rec.elevation)]
    if e.size:
        print(f"elevation {e.min():.2f} .. {e.max():.2f} cm over {e.size} cells "
              f"({100 * rec.validity.get('share', 1.0):.1f} % of the map valid)")
    for view, sc in rec.scores.items():
        print(f"{view} view: PSNR {sc['psnr']:.2f} dB, SSIM {sc['ssim']:.3f} against the real image (splatted pixels)")
    for p in written + [summary]:  # where they are once the result folder is in place (``outdir.result_folder``)
        print(f"wrote {Path(args.out) / p.relative_to(out)}")
    return 0

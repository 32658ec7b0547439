"""``bevgs map``: every frame of a drive reconstructed and fused into one georeferenced road map."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ._args import OLD_TRACK_PLANE, add_plane_argument, add_readout_arguments, check_readout_arguments, map_sources
from ._types import arg_float, arg_int

#: The planes ``bevgs map`` builds each frame's prediction from, and the track fit's mode of
#: each (``mapping.build.build_map``: the frames before and after, or before alone).
MAP_PLANES = ("car", "track", "track-past")
TRACK_MODES = {"car": None, "track": "drive", "track-past": "past"}

def register(sub):
    p = sub.add_parser(
        "map", help="fuse every frame of a drive into one georeferenced road map (elevation, colour, Gaussians)",
        description="Run the model on every frame of a drive, place each frame's elevation map and Gaussians "
                    "with its INS/GNSS pose (LLA -> local ENU, attitude) and fuse them per 3 cm cell, weighted by "
                    "the predicted uncertainty. Frames are streamed: memory grows with the map, not the drive. "
                    "Writes map.npy, uncertainty.npy, count.npy, map.tif (GeoTIFF), orthophoto.png/.tif, map.ply "
                    "(3DGS), overview.png, poses.json, frames.csv and summary.json (with the fused map's AAE "
                    "against the fused GT beside the single frames', when the data has GT).")
    src = p.add_argument_group("the drive: an RSRD-layout dataset, or your own images")
    src.add_argument("--data", help="dataset root in the RSRD layout (RSRD or bevgs synth)")
    src.add_argument("--sequence", help="sequence to map (default: the dataset's only one); its frames are "
                                        "gathered from the train and test index chunks alike")
    src.add_argument("--images", help="folder of your drive's images, each named by its time")
    src.add_argument("--ins", help="INS records of --images: .json (a list), .csv (header row) or an RSRD index .pkl; "
                                   "keys time, lon, lat, alt (mm) or alt_m, yaw, pitch, roll (deg, RSRD convention)")
    src.add_argument("--camera", help="camera file of --images (YAML/JSON, see examples/camera.yaml); its pitch_deg "
                                      "and roll_deg are the mount on the vehicle, the INS is taken at the camera")
    src.add_argument("--calib", help="or an RSRD calibration pickle of --images (K, B, R, T)")
    p.add_argument("--out", required=True, help="output folder (written as a new folder beside it and moved into "
                                                "place when the map is complete)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an earlier map in --out (only the files bevgs wrote there, listed in its manifest, "
                        "are removed, once the new map is complete)")
    p.add_argument("--ckpt", help="model (.safetensors or a run; default: the shipped model)")
    p.add_argument("--align", choices=["drive", "north"], default="drive",
                   help="map axes: drive (default): y along the drive's mean heading, a tight map of a long drive; "
                        "north: y north, x east")
    p.add_argument("--crs", choices=["utm", "local"], default="utm",
                   help="GeoTIFF CRS: utm (the origin's WGS 84 UTM zone, default) or local (transverse Mercator "
                        "centred on the origin)")
    p.add_argument("--max-gap", type=arg_float(0.0, 1e6, open_lo=True),
                   help="longest accepted interval between frames (s; default 2.5x the median, at most 1 s)")
    p.add_argument("--max-speed", type=arg_float(0.0, 1e9, open_lo=True),
                   help="fastest accepted speed between consecutive frames (m/s; default 60)")
    p.add_argument("--skip-unposed", action="store_true", help="drop images without INS records instead of refusing")
    p.add_argument("--start", type=arg_int(0), default=0, help="first frame (index in time order)")
    p.add_argument("--end", type=arg_int(1), help="stop before this frame")
    p.add_argument("--sigma-floor", type=arg_float(0.0, 100.0), help="cm added in quadrature to the predicted uncertainty in the "
                                                     "weights (default 0.2)")
    p.add_argument("--distance-power", type=arg_float(0.0, 64.0),
                   help="power p of the distance factor (z_min / z)^p in the weights of the frames' shapes (each "
                        "frame less its own plane): a cell seen nearer the camera "
                        "weighs more (default 4; 0: the uncertainty alone)")
    p.add_argument("--max-cells", type=arg_int(1), help="largest map accepted (cells; default 60M, about 22 GiB; "
                                                         "without it a map mostly empty between far-apart frames "
                                                         "is refused too)")
    add_plane_argument(p, "each frame's prediction", planes=MAP_PLANES, old=OLD_TRACK_PLANE)
    p.add_argument("--sources", type=map_sources,
                   help="right, prev or right,prev: put each frame on the weighted mean (inverse covariances) of "
                        "its own road plane and the one aligned directly on it and the views (no learning; "
                        "bevgs.infer.stereo) before it is fused. right: the frame's right image (--data drives, "
                        "their right_half images); prev: the drive's previous frame, through the two INS "
                        "records (the first frame, or one 5 m or more from its previous, keeps the other views "
                        "or its own plane, and says why). frames.csv says per frame (stereo_measured, "
                        "stereo_shift_cm)")
    add_readout_arguments(p, "each frame")
    p.add_argument("--threads", type=arg_int(1, 1024), help="torch CPU threads")
    p.set_defaults(func=run)


def drive_of(args):
    from ..data.drive import DriveError
    from ..infer.drive import drive_from_dataset, drive_from_images

    if args.data and args.images:
        raise DriveError("give either --data (an RSRD-layout dataset) or --images with --ins, not both")
    if args.data:
        if args.ins or args.camera or args.calib:
            raise DriveError("--ins, --camera and --calib go with --images; a dataset has its own index and calibration")
        return drive_from_dataset(args.data, args.sequence)
    if args.images:
        if not args.ins:
            raise DriveError("--images needs --ins: the INS/GNSS records that place each image")
        return drive_from_images(args.images, args.ins, args.camera, args.calib)
    raise DriveError("no drive: give --data ROOT [--sequence SEQ], or --images DIR --ins FILE --camera FILE")


def run(args) -> int:
    from ..outdir import result_folder

    # The map is written into a new folder beside --out and moved into place only when it is
    # complete: a failed run leaves an earlier map as it was (``outdir.result_folder``).
    with result_folder(args.out, "map", getattr(args, "overwrite", False), swap=True) as out:
        return _map(args, out, Path(args.out))


def _map(args, out: Path, final: Path) -> int:
    import time

    from ..data.drive import MAX_SPEED_M_S, check_drive
    from ..infer import drive as D
    from ..mapping.build import build_map, peak_rss_mb
    from ..frames import GEOMETRY_GRID
    from ..mapping.fusion import DISTANCE_POWER, SIGMA_FLOOR_CM, SUPERSAMPLE
    from ..mapping.grid import plan_grid
    from ..mapping.outputs import write_map_outputs, write_poses
    from ..mapping.placement import camera_poses
    from ..model import load_model
    from ..fileio import atomic_write_json

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    check_readout_arguments(args)
    drive = drive_of(args)
    timing = check_drive(drive, args.max_gap, args.skip_unposed, args.start, args.end,
                         getattr(args, "max_speed", None) or MAX_SPEED_M_S)
    grid = plan_grid(drive, args.align, args.max_cells)
    lon, lat, alt = grid.origin_lla
    print(f"drive {drive.name}: {len(drive.frames)} frames, {timing['median_dt_s'] or 0:.2f} s apart; map "
          f"{grid.rows} x {grid.cols} cells of {100 * grid.cell:.0f} cm ({grid.rows * grid.cell:.1f} m x "
          f"{grid.cols * grid.cell:.1f} m), origin lon {lon:.7f} lat {lat:.7f} alt {alt:.2f} m", flush=True)
    for note in drive.notes:
        print(f"note: {note}")
    loaded = load_model(args.ckpt)
    track_plane = TRACK_MODES[args.plane]  # None, "drive" or "past": build_map's words for the track planes
    if track_plane:
        from ..model.inputs import require_mount

        require_mount(loaded.model, f"--plane {args.plane}")

    def progress(k, n, row):
        if k == 1 or k == n or k % 25 == 0:
            aae = row["frame_aae_cm"]
            print(f"frame {k}/{n} {row['time']}: {row['model_ms']:.0f} ms model, {row['fuse_ms']:.0f} ms fusion"
                  + (f", AAE {aae:.2f} cm" if aae is not None else "") + f", RSS {row['rss_mb']:.0f} MB", flush=True)

    kw = {"sigma_floor": args.sigma_floor} if args.sigma_floor is not None else {}
    if args.distance_power is not None:
        kw["distance_power"] = args.distance_power
    sources = tuple(getattr(args, "sources", None) or ())
    if "right" in sources and drive.source.get("kind") != "dataset":
        raise ValueError("--sources right reads each frame's right image: give the drive as --data ROOT")
    previous = {f.time: drive.frames[k - 1] if k else None for k, f in enumerate(drive.frames)}

    def reconstruct(frame, *frame_args):  # the model on one frame (``D.frame_maps``, looked up as it runs)
        return D.frame_maps(loaded.model, loaded.config, drive, frame, *frame_args, sources=sources,
                            prev=previous[frame.time], readout=args.sweep_readout, relief_head=args.relief_head)

    fused, rows, timings = build_map(drive, reconstruct, grid, out / "frames.csv", progress,
                                     track_plane=track_plane, **kw)
    t = time.perf_counter()
    written = write_map_outputs(out, fused, args.crs, f"{drive.name}: ")
    write_poses(out / "poses.json", camera_poses(grid, drive, rows))
    timings["outputs_s"] = time.perf_counter() - t
    timings["total_s"] = time.perf_counter() - t0
    accuracy = _accuracy(fused, rows)
    seen = fused.count > 0
    summary = {
        "kind": "bevgs map", "command": "bevgs " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("bevgs") else None,
        "drive": drive.name, "source": {k: v for k, v in drive.source.items() if k != "unposed_images"},
        "frames": len(drive.frames), "timing": timing, "notes": drive.notes,
        "model": loaded.describe(), "preset": loaded.config.preset,
        "track_plane": ({"mode": track_plane,
                         "frames": sum(r["track_tilt_cm_per_m"] is not None for r in rows),
                         "given": "each frame's tilt and offset from the drive's other poses (frames.csv: "
                                  "track_tilt_cm_per_m, track_offset_cm)"}
                        if track_plane else None),
        **({"stereo_plane": stereo_summary(sources, rows, args.sweep_readout, args.relief_head)} if sources else {}),
        "grid": grid.to_dict(), **written,
        "elevation_reference": "map.npy (cm) = fused height - the fused height of the frames' reference planes (the "
                               "horizontal plane camera_height below each camera that saw the cell, weighted alike); "
                               "height.npy (m) = fused ENU up from the origin",
        "fusion": {"weights": f"each frame's own least-squares plane with w0 = 1 / (sigma^2 + "
                              f"{kw.get('sigma_floor', SIGMA_FLOOR_CM)}^2 cm^2), sigma the predicted uncertainty (the "
                              "offset bins' spread); its shape (the frame less that plane) with w1 = (z_min / z)^"
                              f"{kw.get('distance_power', DISTANCE_POWER):g} w0, z the cell's distance ahead of the "
                              f"camera, z_min the grid's near edge ({GEOMETRY_GRID.z_min:g} m); each frame averages its "
                              "own samples in a cell first",
                   "samples_per_cell_axis": SUPERSAMPLE,
                   "uncertainty": "uncertainty.npy = sqrt(sum of w1^2 (sigma^2 + sigma_floor^2)) / sum of w1 (cm; "
                                  "the shapes' weighted mean's sd for independent frames); spread.npy = "
                                  "the frames' weighted standard deviation (cm)",
                   "gt": "GT maps placed and binned like the predictions, equal weights"},
        "cells_seen": int(seen.sum()), "mean_frames_per_cell": float(fused.count[seen].mean()) if seen.any() else 0,
        "accuracy": accuracy,
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
        "memory": {"peak_rss_mb": round(peak_rss_mb(), 1), "accumulator_mb": round(timings["accumulator_mb"], 1),
                   "rss_first_frame_mb": round(rows[0]["rss_mb"], 1), "rss_last_frame_mb": round(rows[-1]["rss_mb"], 1)},
        "view": f"bevgs view {final}",
    }
    atomic_write_json(out / "summary.json", summary)  # strict JSON: a missing value is null, never NaN
    print(f"{len(drive.frames)} frames in {timings['wall_s']:.1f} s ({1000 * timings['per_frame_s']:.0f} ms per "
          f"frame: {1000 * timings['model_per_frame_s']:.0f} model, {1000 * timings['fuse_per_frame_s']:.0f} fusion); "
          f"peak RSS {summary['memory']['peak_rss_mb']:.0f} MB, map sums {timings['accumulator_mb']:.0f} MB")
    if accuracy and accuracy.get("cells"):
        print(f"accuracy on {accuracy['cells']} cells: fused AAE {accuracy['fused_aae_cm']:.3f} cm vs mean "
              f"single-frame AAE {accuracy['single_frame_aae_cm']:.3f} cm (equal-weight fusion "
              f"{accuracy['fused_equal_weights_aae_cm']:.3f} cm)")
        if accuracy.get("map_relief_corr") is not None:
            print(f"relief on the frames' grids: map gain {_fmt(accuracy['map_relief_gain'])} / corr "
                  f"{_fmt(accuracy['map_relief_corr'])}, the frames themselves {_fmt(accuracy['frame_relief_gain'])} / "
                  f"{_fmt(accuracy['frame_relief_corr'])}")
    print(f"wrote {final} ({', '.join(sorted(written['files'].values()))}, poses.json, frames.csv, summary.json)")
    print(f"view it: bevgs view {final}")
    return 0


def _fmt(value, digits: int = 3) -> str:
    """A score to ``digits`` decimals, or "-" where there is none."""
    return "-" if value is None else f"{value:.{digits}f}"


def _accuracy(fused, rows: list[dict]) -> dict | None:
    """The fused map's accuracy (``FusedMap.accuracy``; None without GT) with the frames' own
    mean AAE beside it."""
    accuracy = fused.accuracy()
    aae = [r["frame_aae_cm"] for r in rows if r["frame_aae_cm"] is not None]
    if accuracy is not None and aae:
        accuracy["frame_grid_aae_cm"] = sum(aae) / len(aae)
        accuracy["frame_grid_aae_definition"] = ("mean over frames of each frame's AAE on its own [164, 64] grid "
                                                 "(valid, seen cells), as bevgs eval computes it")
    return accuracy


def stereo_summary(sources, rows: list[dict], readout: str, relief_head) -> dict:
    """summary.json's ``stereo_plane`` of a map made with ``--sources``: what was asked, how many
    frames the views measured, and with ``--sweep-readout relief`` how many had their relief."""
    said = {"sources": list(sources), "frames": len(rows),
            "measured": sum(bool(r.get("stereo_measured")) for r in rows),
            "given": "each frame on the weighted mean of its own plane and the one aligned on it and its views, "
                     f"{' and '.join(sources)} (frames.csv: stereo_measured, stereo_shift_cm, the shift the "
                     "weighted plane made)",
            "readout": readout}
    if readout == "relief":
        said["relief"] = {"head": relief_head or "the shipped relief head",
                          "measured": sum(r.get("relief_measured") is True for r in rows),
                          "given": "each measured frame's shape read out from its own and the views' relief "
                                   "(frames.csv: relief_measured, relief_shape_change_cm)"}
    return said


def demo_map(data_root: Path, out: Path, ckpt=None) -> dict:
    """``bevgs map`` on the demo's test sequence (the sequence of its first test frame, all its
    frames from both splits); returns the map's summary."""
    from ..data.rsrd import DatasetError, RSRDLayout, load_index
    from ..data.safe_paths import rsrd_sequence

    layout = RSRDLayout(root=data_root)
    test = layout.index_files("test") if (layout.filenames / "test").is_dir() else []
    records = load_index(test[0]) if test else []
    sequence = rsrd_sequence(records[0]["path"], f"{test[0]}: record 0", error=DatasetError) if records else None
    argv = ["map", "--data", str(data_root), "--out", str(out), "--overwrite"] \
        + (["--sequence", sequence] if sequence else []) + (["--ckpt", str(ckpt)] if ckpt else [])
    from ..cli import build_parser

    args = build_parser().parse_args(argv)
    run(args)
    summary = json.loads((Path(out) / "summary.json").read_text())
    summary["command"] = "bevgs " + " ".join(argv)
    return summary


def map_report_lines(demo_out: Path) -> list[str]:
    """The demo report's section on the drive map (empty when the demo made none)."""
    path = Path(demo_out) / "map" / "summary.json"
    if not path.is_file():
        return []
    s = json.loads(path.read_text())
    g, a, tm = s["grid"], s.get("accuracy") or {}, s["timings_s"]
    lines = ["## The test sequence as one road map", "",
             f"`bevgs map` fused the {s['frames']} frames of {s['drive']} into one map of "
             f"{g['shape'][0]} x {g['shape'][1]} cells of {100 * g['cell_m']:.0f} cm "
             f"({g['shape'][0] * g['cell_m']:.1f} m along the drive), each frame placed by its INS/GNSS pose; "
             f"{s['mean_frames_per_cell']:.1f} frames per cell on average, {1000 * tm['per_frame_s']:.0f} ms per "
             f"frame, peak memory {s['memory']['peak_rss_mb']:.0f} MB. GeoTIFF `map/map.tif` ({s['georeference']['crs']}).",
             ""]
    if a.get("cells"):
        lines += ["| AAE on the same cells (cm) | fused (the map's weights) | fused (equal weights) | single frames |",
                  "|---|---|---|---|",
                  f"| {a['cells']} cells | {a['fused_aae_cm']:.3f} | {a['fused_equal_weights_aae_cm']:.3f} | "
                  f"{a['single_frame_aae_cm']:.3f} |", ""]
    if a.get("map_relief_corr") is not None:
        lines += [f"Potholes and humps on the frames' grids ({a['map_relief_cells']} cells of GT relief over 1 cm): "
                  f"relief gain {_fmt(a['map_relief_gain'], 2)} and correlation {_fmt(a['map_relief_corr'], 2)} in the map, "
                  f"{_fmt(a['frame_relief_gain'], 2)} and {_fmt(a['frame_relief_corr'], 2)} in the frames themselves.", ""]
    lines += ["![drive map overview](map/overview.png)", "",
              "Look at it in the browser (Gaussians, the elevation surface, the camera poses, click to read the "
              "elevation):", "", "```", f"bevgs view {Path(demo_out) / 'map'}", "```", ""]
    return lines

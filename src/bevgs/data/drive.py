"""A drive: its frames in time order, their INS records, and the checks a drive passes
before any frame of it is mapped (``bevgs map``).

A drive is read from an RSRD-layout dataset (``dataset_drive``: a sequence's frames from
both splits' index chunks) or from a folder of a user's images named by their time and an
INS file (``image_files``, ``image_frames``; the INS file is read by ``ins.read_ins_file``,
the one INS reader). The camera that took the drive is not read here: ``bevgs.infer.drive``
gives the drive its camera (a ``CameraSpec``) from the rig's calibration or a camera file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from .. import validate as V
from ..frames import ins_pose, lla_to_enu
from .ins import INS_KEYS, record_origin
from .rsrd import SPLITS, Calibration, DatasetError, RSRDLayout, load_calibration, load_index
from .safe_paths import rsrd_sequence

#: Frames are expected at a steady rate; a gap of more than this many median intervals is refused.
GAP_FACTOR = 2.5
#: And a gap longer than this (s) is refused whatever the median (a short drive has no
#: reliable median; RSRD's frames are 0.2 s apart): ``--max-gap`` replaces both bounds.
MAX_GAP_S = 1.0
#: Fastest plausible speed between two consecutive frames (m/s, 216 km/h): faster is a GNSS
#: jump or frames of two drives, never a car.
MAX_SPEED_M_S = 60.0
#: The image files of a user's drive.
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class DriveError(V.InputError):
    """Input for a drive map that cannot be used; the message names the problem and the fix."""


@dataclass
class DriveFrame:
    """One frame of a drive: its image, INS record and (when known) its ground truth."""

    time: str
    seconds: float  # from the time string
    image: Path
    record: dict  # INS record: lon, lat (deg), alt (mm), yaw, pitch, roll (deg; RSRD convention)
    gt: Path | None = None  # preprocessed [ele_gt, ele_mask] pickle
    right: Path | None = None  # the stereo partner's image, where the drive has one


@dataclass
class Drive:
    """The frames of one drive in time order and the camera rig that took them.

    ``R_l2c``, ``T_l2c`` map the LiDAR/INS frame to the left camera (p_cam = R p + T);
    ``camera`` is a ``CameraSpec`` (``bevgs.infer.camera_file``) whose pitch and roll are
    replaced per frame from the INS attitude; ``camera_height`` (m) sets the model world's scale.
    """

    name: str
    frames: list[DriveFrame]
    R_l2c: np.ndarray
    T_l2c: np.ndarray
    camera: object  # infer.camera_file.CameraSpec (K, width, height, camera_height, baseline)
    source: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def time_seconds(time: str, source: str = "") -> float:
    """Seconds of an RSRD time string ``YYYYMMDDhhmmss.fff`` (or a plain number of seconds);
    refuses anything else, and a time that is not finite (``nan``, ``inf``)."""
    where = f"{source}: " if source else ""
    try:
        t = float(time) if len(time.split(".")[0]) != 14 else \
            datetime.strptime(time[:14], "%Y%m%d%H%M%S").timestamp() + float("0." + (time.split(".") + ["0"])[1])
    except (ValueError, OverflowError):
        raise DriveError(f"{where}frame time {time!r} is neither YYYYMMDDhhmmss.fff (RSRD) nor a number of "
                         "seconds") from None
    if not math.isfinite(t):
        raise DriveError(f"{where}frame time {time!r} is not a finite number of seconds: expected "
                         "YYYYMMDDhhmmss.fff (RSRD) or a number of seconds")
    return t


def check_timing(frames: list[DriveFrame], max_gap: float | None = None, source: str = "") -> dict:
    """Refuse repeated times and gaps; returns the timing statistics.

    A gap is an interval longer than ``max_gap`` s (default: ``GAP_FACTOR`` times the median
    interval, and at most ``MAX_GAP_S``): frames missing from a drive leave holes in its map
    and usually mean two drives were put together.
    """
    if len(frames) < 2:
        return {"frames": len(frames), "median_dt_s": None, "max_dt_s": None}
    t = np.array([f.seconds for f in frames])
    dt = np.diff(t)
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0))
        raise DriveError(f"{source + ': ' if source else ''}frames {frames[k].time} and {frames[k + 1].time} have "
                         "the same time or are out of order: each frame of a drive needs its own time")
    med = float(np.median(dt))
    limit = max_gap if max_gap is not None else min(GAP_FACTOR * med, MAX_GAP_S)
    gaps = np.flatnonzero(dt > limit)
    if gaps.size:
        k = int(gaps[0])
        rule = "--max-gap" if max_gap is not None else f"{GAP_FACTOR:g} x the median, at most {MAX_GAP_S:g} s"
        raise DriveError(f"{source + ': ' if source else ''}the sequence has {gaps.size} gap(s) in time: "
                         f"{dt[k]:.2f} s between frames "
                         f"{frames[k].time} and {frames[k + 1].time} (median interval {med:.2f} s, limit "
                         f"{limit:.2f} s: {rule}). Map the parts separately (--start/--end), or accept the gap "
                         f"with --max-gap {math.ceil(float(dt.max()) * 10) / 10:.1f}")
    return {"frames": len(frames), "median_dt_s": med, "max_dt_s": float(dt.max()), "max_gap_s": limit}


# ----------------------------------------------------------------------- reading a drive


def _listed(names) -> str:
    """Up to 20 sequence names for a message."""
    names = sorted(names)
    return ", ".join(names[:20]) + (" ..." if len(names) > 20 else "")


def _sequence_records(layout: RSRDLayout) -> dict[str, list[tuple[str, dict]]]:
    """Sequence -> its (split, INS record) pairs from both splits' index chunks. The index
    files, and every path built from their records (the layout's), are checked to stay
    inside the dataset root (``bevgs.data.safe_paths``)."""
    by_seq: dict[str, list[tuple[str, dict]]] = {}
    for split in SPLITS:
        for path in layout.index_files(split) if (layout.filenames / split).is_dir() else []:
            for i, rec in enumerate(load_index(path)):
                seq = rsrd_sequence(rec["path"], f"{path}: record {i}", error=DatasetError)
                by_seq.setdefault(seq, []).append((split, rec))
    if not by_seq:
        raise DriveError(f"{layout.filenames}: no index chunks (train/*.pkl, test/*.pkl) found")
    return by_seq


def _pick_sequence(layout: RSRDLayout, by_seq: dict, sequence: str | None) -> str:
    """``sequence``, or the dataset's only one; refused when it is not in the index."""
    if sequence is None:
        if len(by_seq) != 1:
            raise DriveError(f"{layout.filenames}: the dataset holds {len(by_seq)} sequences; name one with "
                             "--sequence: " + _listed(by_seq))
        sequence = next(iter(by_seq))
    if sequence not in by_seq:
        raise DriveError(f"{layout.filenames}: sequence {sequence!r} is not in the index; the dataset has: "
                         + _listed(by_seq))
    return sequence


def dataset_drive(root, sequence: str | None = None, layout=None) -> tuple[Drive, Calibration]:
    """The frames of ``sequence`` from an RSRD-layout dataset, gathered from both splits'
    index chunks (chunks split a sequence between train and test), in time order, and the
    rig's calibration. The drive's ``camera`` is left None: ``bevgs.infer.drive`` makes it
    from the calibration."""
    layout = layout or RSRDLayout(root=root)
    by_seq = _sequence_records(layout)
    sequence = _pick_sequence(layout, by_seq, sequence)
    entries = sorted(by_seq[sequence], key=lambda e: time_seconds(e[1]["time"], str(layout.filenames)))
    dates = sorted({rec["time"][:8] for _, rec in entries})
    if len(dates) != 1:
        raise DriveError(f"{layout.filenames}: sequence {sequence!r} spans calibration dates {dates}; one drive has "
                         "one rig calibration")
    cal = load_calibration(layout.calib_path(dates[0]))
    frames = []
    for split, rec in entries:
        gt = layout.gt_path(split, rec["time"])
        right = layout.image_path(split, sequence, rec["time"], "right")
        frames.append(DriveFrame(rec["time"], time_seconds(rec["time"], str(layout.filenames)),
                                 layout.image_path(split, sequence, rec["time"]), rec, gt if gt.is_file() else None,
                                 right if right.is_file() else None))
    drive = Drive(sequence, frames, cal.R, cal.T, None,
                  {"kind": "dataset", "root": str(layout.images), "index": str(layout.filenames),
                   "sequence": sequence,
                   "calibration": str(layout.calib_path(dates[0])),
                   "splits": sorted({s for s, _ in entries})})
    # Images in the sequence's folders that no index record places.
    indexed = {f.time for f in frames}
    seen_dirs = {f.image.parent for f in frames}
    unposed = sorted(p for d in seen_dirs if d.is_dir() for p in d.glob("*.jpg") if p.stem not in indexed)
    drive.source["unposed_images"] = [str(p) for p in unposed]
    return drive, cal


def image_files(images) -> list[Path]:
    """The images of a user's drive: the ``IMAGE_SUFFIXES`` files of the folder ``images``."""
    images = Path(images)
    if not images.is_dir():
        raise DriveError(f"{images}: image folder not found")
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not paths:
        raise DriveError(f"{images}: no .jpg/.png images")
    return paths


def image_frames(paths: list[Path], records: dict[str, dict], ins) -> tuple[list[DriveFrame], list[str]]:
    """(the frames in time order, the images without a record) of a user's drive: each image
    is placed by the record (of the INS file ``ins``) whose time is its file name."""
    frames, unposed = [], []
    for p in paths:
        rec = records.get(p.stem)
        if rec is None:
            unposed.append(str(p))
            continue
        frames.append(DriveFrame(p.stem, time_seconds(p.stem, f"{p} (INS file {ins})"), p, rec))
    frames.sort(key=lambda f: f.seconds)
    return frames, unposed


# ----------------------------------------------------------------------- checking a drive


def frame_source(drive: Drive, frame: DriveFrame) -> str:
    """Where a frame comes from, for messages: its image and (a user's drive) the INS file."""
    ins = drive.source.get("ins")
    return f"frame {frame.time} ({frame.image}{f', INS file {ins}' if ins else ''})"


def check_speed(drive: Drive, max_speed: float = MAX_SPEED_M_S) -> float | None:
    """Refuse a drive whose position moves faster than ``max_speed`` (m/s) between two
    consecutive frames (a GNSS jump, or two drives put together); returns the fastest speed."""
    fastest = None
    for a, b in zip(drive.frames, drive.frames[1:]):
        dt = b.seconds - a.seconds
        d = float(np.linalg.norm(lla_to_enu(b.record["lon"], b.record["lat"], b.record["alt"] / 1000.0,
                                            *record_origin(a.record))))
        v = d / dt if dt > 0 else math.inf
        if not math.isfinite(v) or v > max_speed:
            raise DriveError(f"the position moves {d:.1f} m in {dt:.2f} s ({v:.0f} m/s) between "
                             f"{frame_source(drive, a)} and {frame_source(drive, b)}: faster than the "
                             f"{max_speed:g} m/s a car drives, so a GNSS jump or two drives put together. Fix or drop "
                             "the records (map the parts separately with --start/--end), or accept it with "
                             f"--max-speed {math.ceil(v):.0f}")
        fastest = v if fastest is None else max(fastest, v)
    return fastest


def check_drive(drive: Drive, max_gap: float | None = None, skip_unposed: bool = False,
                start: int = 0, end: int | None = None, max_speed: float = MAX_SPEED_M_S) -> dict:
    """Validate a drive before any frame is run: INS records for every image, no gaps in
    time, a plausible speed between frames, a camera attitude within ``validate.LIMITS`` in
    every frame, images of the camera's size. Trims to frames [start, end). Returns the timing."""
    unposed = drive.source.get("unposed_images", [])
    if unposed and not skip_unposed:
        raise DriveError(f"{len(unposed)} image(s) have no INS record, so they cannot be placed on the map "
                         f"(first: {unposed[0]}). Add their records to the INS file/index, or drop them with "
                         "--skip-unposed")
    if unposed:
        drive.notes.append(f"{len(unposed)} image(s) without INS records skipped")
    drive.frames = drive.frames[start:end]
    if not drive.frames:
        raise DriveError(f"no frames of {drive.name!r} have both an image and an INS record")
    timing = check_timing(drive.frames, max_gap, drive.source.get("ins") or drive.source.get("index", ""))
    timing["max_speed_m_s"] = check_speed(drive, max_speed)
    for f in drive.frames:
        # a drive built by hand (the API) has records no reader checked
        V.ins_record(f.record, frame_source(drive, f), keys=INS_KEYS[1:], error=DriveError)
        pitch, roll, _, _ = ins_pose(f.record, drive.R_l2c)
        V.camera_attitude(pitch, roll, f"{frame_source(drive, f)} with the camera mount", error=DriveError)
    for f in drive.frames:
        _check_image(f, drive.camera)
    return timing


def _check_image(frame: DriveFrame, camera) -> None:
    """A frame's image exists, is an image and has the camera's size."""
    from PIL import Image

    if not frame.image.is_file():
        raise DriveError(f"{frame.image}: image not found (frame {frame.time} of the index)")
    try:
        with Image.open(frame.image) as im:
            size = V.check_image_header(im, frame.image, error=DriveError)  # as the image is shown: upright
    except DriveError:
        raise
    except Exception as e:  # not an image PIL can read
        raise DriveError(f"{frame.image}: unreadable image ({type(e).__name__}: {str(e)[:120]})") from None
    if size != (camera.width, camera.height):
        raise DriveError(f"{frame.image}: the image is {size[0]}x{size[1]} but the camera is for "
                         f"{camera.width}x{camera.height} images; give the camera of these images (or scale K)")

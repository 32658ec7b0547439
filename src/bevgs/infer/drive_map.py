"""A road map along a whole drive: every frame reconstructed, placed by its INS/GNSS pose and
fused into one georeferenced map (``bevgs map``).

Data flow (shapes per frame; R x C is the map)::

    INS records (all, small) --plan_grid--> MapGrid: origin LLA, heading, 3 cm cells, R x C
    for each frame (streamed, one at a time):
        image --model--> elevation, uncertainty [164, 64] cm, Gaussians [N, ...]
        FramePlacement: vertical frame -> ENU -> map frame (R_cur2enu, R_l2c, T_l2c, R_vert2cam, LLA)
        every geometry cell as f x f samples --bin--> this frame's mean per map cell
        MapAccumulator += weight * height, weight, ... (flat [R * C] arrays)
    MapAccumulator.result() -> FusedMap (elevation, uncertainty, count, colour, GT, errors)

The chain that places a frame (docs/formulas.md): a vertical-frame point p goes to the
camera by R_vert2cam p, to the LiDAR/INS frame by R_l2c^T (p_cam - T_l2c), to ENU by
R_cur2enu p_ins + enu(record), with enu(record) = lla_to_enu of the record's position from
the map's origin (altitudes in the record are in mm). The map frame is ENU turned about Up
so that its y axis points along the drive (``align="drive"``) or north (``align="north"``):
x right (across), y forward (along), z up; rows run along y with **row 0 the far end**
(largest y), as in the frame maps, and columns along x.

Fusion is a per-cell weighted mean of absolute heights (ENU up) with weights
1 / (sigma^2 + sigma_0^2) from the predicted uncertainty sigma (cm), the offset bins' spread
(with ``--track-plane`` too: weighing a frame by its plane's sd as well was measured and
not kept, see the README's geometry section). Each frame first
averages its own samples in a map cell, so a cell's ``count`` is the number of frames that
saw it. Memory is the accumulators, about 100 bytes per map cell, whatever the drive's length.
"""

from __future__ import annotations

import csv
import json
import math
import resource
import time as _time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .. import validate as V
from ..frames import (CELL, GEOMETRY_GRID, HALF_PI, REF_PLANE_Y, ins_pose, lla_to_enu, rot_x, rot_y,
                      valid_elevation_mask)

#: Added to the predicted uncertainty in the weights, so that no frame's weight is unbounded (cm).
SIGMA_FLOOR_CM = 0.2
#: Samples per geometry cell and axis when a frame is binned into the map (a 3 cm cell
#: becomes 3 x 3 samples at 1 cm, so each map cell gets the area-weighted mean of the frame).
SUPERSAMPLE = 3
#: Margin (m) around the planned extent of the drive's frames.
MARGIN_M = 0.5
#: Largest map accepted by default (cells): about 100 bytes each in memory.
MAX_CELLS = 60_000_000
#: The degree-1 SH basis constant (3DGS, gsplat; ``render`` evaluates the same).
SH_C1 = 0.4886025119029199
#: Frames are expected at a steady rate; a gap of more than this many median intervals is refused.
GAP_FACTOR = 2.5
#: And a gap longer than this (s) is refused whatever the median (a short drive has no
#: reliable median; RSRD's frames are 0.2 s apart): ``--max-gap`` replaces both bounds.
MAX_GAP_S = 1.0
#: Fastest plausible speed between two consecutive frames (m/s, 216 km/h): faster is a GNSS
#: jump or frames of two drives, never a car.
MAX_SPEED_M_S = 60.0
#: A map of more cells than this that is also over ``SPARSE_FACTOR`` times larger than its
#: frames' ROIs together is refused unless --max-cells is given (a GNSS jump far away).
SPARSE_MIN_CELLS = 2_000_000
SPARSE_FACTOR = 50
#: Bytes the map's sums take per cell (``MapAccumulator``: 68 without GT, 164 with it) and
#: about as much again while the result is made.
BYTES_PER_CELL = 330
#: The INS keys of a user's drive (``read_ins_file``).
INS_KEYS = ("time", "lon", "lat", "alt", "yaw", "pitch", "roll")


class DriveError(V.InputError):
    """Input for a drive map that cannot be used; the message names the problem and the fix."""


# ----------------------------------------------------------------------- the drive


@dataclass
class DriveFrame:
    """One frame of a drive: its image, INS record and (when known) its ground truth."""

    time: str
    seconds: float  # from the time string
    image: Path
    record: dict  # INS record: lon, lat (deg), alt (mm), yaw, pitch, roll (deg; RSRD convention)
    gt: Path | None = None  # preprocessed [ele_gt, ele_mask] pickle


@dataclass
class Drive:
    """The frames of one drive in time order and the camera rig that took them.

    ``R_l2c``, ``T_l2c`` map the LiDAR/INS frame to the left camera (p_cam = R p + T);
    ``camera`` is a ``CameraSpec`` whose pitch and roll are replaced per frame from the
    INS attitude; ``camera_height`` (m) sets the model world's scale.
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


def drive_from_dataset(root, sequence: str | None = None, layout=None) -> Drive:
    """The frames of ``sequence`` from an RSRD-layout dataset, gathered from both splits'
    index chunks (chunks split a sequence between train and test), in time order."""
    from ..data.rsrd import SPLITS, DatasetError, RSRDLayout, load_calibration, load_index
    from ..data.safe_paths import rsrd_sequence

    layout = layout or RSRDLayout(root=root)
    by_seq: dict[str, list[tuple[str, dict]]] = {}
    for split in SPLITS:
        # the index files, and every path built from their records (the layout's), are checked
        # to stay inside the dataset root (``bevgs.data.safe_paths``)
        for path in layout.index_files(split) if (layout.filenames / split).is_dir() else []:
            for i, rec in enumerate(load_index(path)):
                seq = rsrd_sequence(rec["path"], f"{path}: record {i}", error=DatasetError)
                by_seq.setdefault(seq, []).append((split, rec))
    if not by_seq:
        raise DriveError(f"{layout.filenames}: no index chunks (train/*.pkl, test/*.pkl) found")
    if sequence is None:
        if len(by_seq) != 1:
            raise DriveError(f"{layout.filenames}: the dataset holds {len(by_seq)} sequences; name one with "
                             "--sequence: "
                             + ", ".join(sorted(by_seq)[:20]) + (" ..." if len(by_seq) > 20 else ""))
        sequence = next(iter(by_seq))
    if sequence not in by_seq:
        raise DriveError(f"{layout.filenames}: sequence {sequence!r} is not in the index; the dataset has: "
                         + ", ".join(sorted(by_seq)[:20]) + (" ..." if len(by_seq) > 20 else ""))
    entries = sorted(by_seq[sequence], key=lambda e: time_seconds(e[1]["time"], str(layout.filenames)))
    dates = sorted({rec["time"][:8] for _, rec in entries})
    if len(dates) != 1:
        raise DriveError(f"{layout.filenames}: sequence {sequence!r} spans calibration dates {dates}; one drive has "
                         "one rig calibration")
    cal = load_calibration(layout.calib_path(dates[0]))
    frames = []
    for split, rec in entries:
        gt = layout.gt_path(split, rec["time"])
        frames.append(DriveFrame(rec["time"], time_seconds(rec["time"], str(layout.filenames)),
                                 layout.image_path(split, sequence, rec["time"]), rec, gt if gt.is_file() else None))
    from ..infer.camera_file import CameraSpec

    spec = CameraSpec(cal.K, cal.width, cal.height, 0.0, 0.0, REF_PLANE_Y, cal.baseline_m)
    drive = Drive(sequence, frames, cal.R, cal.T, spec,
                  {"kind": "dataset", "root": str(layout.images), "index": str(layout.filenames),
                   "sequence": sequence,
                   "calibration": str(layout.calib_path(dates[0])),
                   "splits": sorted({s for s, _ in entries})})
    # Images in the sequence's folders that no index record places.
    indexed = {f.time for f in frames}
    seen_dirs = {f.image.parent for f in frames}
    unposed = sorted(p for d in seen_dirs if d.is_dir() for p in d.glob("*.jpg") if p.stem not in indexed)
    drive.source["unposed_images"] = [str(p) for p in unposed]
    return drive


def _ins_number(value, key: str, source: str) -> float:
    """A CSV cell or JSON value of an INS record as a float (``validate.ins_record`` then
    checks it is finite and plausible)."""
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            raise DriveError(str(V.fail(source, key, value, "a number"))) from None
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DriveError(str(V.fail(source, key, value, "a number")))
    return float(value)


def read_ins_file(path: Path) -> list[dict]:
    """INS records of a user's drive: JSON (a list of records), CSV (a header row) or an RSRD
    index pickle. Keys: time (the image's file name without extension), lon, lat (deg),
    alt (mm, as RSRD; or alt_m in metres), yaw, pitch, roll (deg, RSRD convention).

    Every record goes through ``validate.ins_record``, the check of the INS pickles (finite
    values within ``validate.LIMITS``); a refusal names the file, the row and the field. A
    time given twice is refused."""
    path = Path(path)
    if not path.is_file():
        raise DriveError(f"{path}: INS file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".pkl":
            from ..data.rsrd import load_index

            return _unique_times(load_index(path), path)
        if suffix == ".json":  # utf-8-sig: a byte-order mark (as some editors write) is not part of the text
            records = json.loads(path.read_text(encoding="utf-8-sig"))
            where = "record {i}"
        elif suffix == ".csv":
            with path.open(newline="", encoding="utf-8-sig") as f:
                records = list(csv.DictReader(f))
            where = "row {i} (line {line})"
        else:
            raise DriveError(f"{path}: INS file must be .json, .csv or an RSRD index .pkl")
    except (ValueError, RecursionError, csv.Error, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise DriveError(f"{path}: unreadable INS file ({str(e)[:200]})") from None
    except OSError as e:
        raise DriveError(f"{path}: cannot read the INS file ({e.strerror or e})") from None
    if not isinstance(records, list):
        raise DriveError(f"{path}: expected a list of INS records, got {V.describe(records)}")
    out = []
    for i, r in enumerate(records):
        source = f"{path}: " + where.format(i=i + 1 if suffix == ".csv" else i, line=i + 2)
        if not isinstance(r, dict):
            raise DriveError(f"{source} is {V.describe(r)}, expected a mapping of {', '.join(INS_KEYS)}")
        r = {k: v for k, v in r.items() if isinstance(k, str)}  # a CSV row's extra cells have the key None
        if "alt" not in r and r.get("alt_m") not in (None, ""):
            r["alt"] = _ins_number(r["alt_m"], "alt_m", source) * 1000.0
        missing = [k for k in INS_KEYS if r.get(k) in (None, "")]
        if missing:
            raise DriveError(f"{source} is missing {missing} (keys: time, lon, lat, alt in mm or alt_m, yaw, pitch, "
                             "roll in degrees)")
        rec = {k: _ins_number(r[k], k, source) for k in INS_KEYS if k != "time"}
        t = r["time"]
        rec["time"] = t.strip() if isinstance(t, str) else (repr(t) if isinstance(t, (int, float)) and
                                                             not isinstance(t, bool) else t)
        out.append(V.ins_record(rec, source, keys=INS_KEYS, error=DriveError))
    return _unique_times(out, path)


def _unique_times(records: list[dict], path: Path) -> list[dict]:
    seen = {}
    for i, r in enumerate(records):
        if r["time"] in seen:
            raise DriveError(f"{path}: records {seen[r['time']]} and {i} have the same time {r['time']!r}; "
                             "each frame needs one record")
        seen[r["time"]] = i
    return records


def camera_mount(pitch: float, roll: float) -> np.ndarray:
    """R_l2c of a camera pitched ``pitch`` down and rolled ``roll`` (rad) on a vehicle whose
    INS frame is x right, y forward, z up (RSRD's): the rotation for which
    ``frames.camera_pitch_roll(R, I)`` is (pitch, roll) on a level vehicle."""
    return rot_x(pitch + HALF_PI) @ rot_y(roll)


def drive_from_images(images, ins, camera=None, calib=None, name: str | None = None) -> Drive:
    """A user's drive: a folder of images named by their time, an INS file, and the camera
    (a camera file, whose pitch and roll are the mount on the vehicle, INS at the camera;
    or an RSRD calibration pickle with the rig's R, T)."""
    from .camera_file import load_camera_file

    images = Path(images)
    if not images.is_dir():
        raise DriveError(f"{images}: image folder not found")
    paths = sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not paths:
        raise DriveError(f"{images}: no .jpg/.png images")
    records = {r["time"]: r for r in read_ins_file(Path(ins))}
    if (camera is None) == (calib is None):
        raise DriveError("give the camera as --camera FILE or as --calib PKL (one of them)")
    if camera is not None:
        spec = load_camera_file(camera)
        R_l2c, T_l2c = camera_mount(spec.pitch, spec.roll), np.zeros(3)
        src = {"camera": str(camera), "mount": "camera file pitch/roll on the INS frame, INS at the camera"}
    else:
        from ..data.rsrd import load_calibration
        from .camera_file import CameraSpec

        cal = load_calibration(Path(calib))
        spec = CameraSpec(cal.K, cal.width, cal.height, 0.0, 0.0, REF_PLANE_Y, cal.baseline_m)
        R_l2c, T_l2c = cal.R, cal.T
        src = {"calibration": str(calib)}
    frames, unposed = [], []
    for p in paths:
        rec = records.get(p.stem)
        if rec is None:
            unposed.append(str(p))
            continue
        frames.append(DriveFrame(p.stem, time_seconds(p.stem, f"{p} (INS file {ins})"), p, rec))
    frames.sort(key=lambda f: f.seconds)
    drive = Drive(name or images.name, frames, R_l2c, np.asarray(T_l2c, float).reshape(3), spec,
                  dict(src, kind="images", images=str(images), ins=str(ins), unposed_images=unposed))
    return drive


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
    from PIL import Image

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
    fastest = check_speed(drive, max_speed)
    timing["max_speed_m_s"] = fastest
    spec = drive.camera
    for f in drive.frames:
        V.ins_record(f.record, frame_source(drive, f), keys=INS_KEYS[1:], error=DriveError)
        pitch, roll, _, _ = ins_pose(f.record, drive.R_l2c)
        V.camera_attitude(pitch, roll, f"{frame_source(drive, f)} with the camera mount", error=DriveError)
    for f in drive.frames:
        if not f.image.is_file():
            raise DriveError(f"{f.image}: image not found (frame {f.time} of the index)")
        try:
            with Image.open(f.image) as im:
                size = V.check_image_header(im, f.image, error=DriveError)  # as the image is shown: upright
        except DriveError:
            raise
        except Exception as e:  # not an image PIL can read
            raise DriveError(f"{f.image}: unreadable image ({type(e).__name__}: {str(e)[:120]})") from None
        if size != (spec.width, spec.height):
            raise DriveError(f"{f.image}: the image is {size[0]}x{size[1]} but the camera is for "
                             f"{spec.width}x{spec.height} images; give the camera of these images (or scale K)")
    return timing


# ------------------------------------------------------------------------- placing


@dataclass
class FramePlacement:
    """Where one frame's vertical frame lies: p_enu = A p_vert + t (m), from its INS record."""

    A: np.ndarray  # [3, 3] vertical frame -> ENU
    t: np.ndarray  # [3] the vertical frame's origin (the left camera) in ENU, m from the map origin
    R_vert2cam: np.ndarray
    pitch: float
    roll: float

    @classmethod
    def of(cls, record: dict, R_l2c, T_l2c, origin_lla) -> "FramePlacement":
        pitch, roll, R_vert2cam, R_cur2enu = ins_pose(record, R_l2c)
        enu = lla_to_enu(record["lon"], record["lat"], record["alt"] / 1000.0, *origin_lla)
        M = R_cur2enu @ np.asarray(R_l2c).T  # camera -> ENU
        return cls(M @ R_vert2cam, enu - M @ np.asarray(T_l2c, float).reshape(3), R_vert2cam, pitch, roll)

    def to_enu(self, p_vert: np.ndarray) -> np.ndarray:
        return apply_rotation(self.A, p_vert) + self.t


def apply_rotation(M: np.ndarray, p: np.ndarray) -> np.ndarray:
    """M p for points [..., 3], written out: a [N, 3] x [3, 3] BLAS call is slow on a busy machine."""
    return p[..., 0, None] * M[:, 0] + p[..., 1, None] * M[:, 1] + p[..., 2, None] * M[:, 2]


def record_origin(record: dict) -> tuple[float, float, float]:
    """(lon, lat, alt in m) of an INS record: the map origin when it is the first frame."""
    return float(record["lon"]), float(record["lat"]), float(record["alt"]) / 1000.0


@dataclass(frozen=True)
class MapGrid:
    """The drive's map: ``CELL`` cells in the map frame (ENU turned by ``heading`` about Up).

    ``heading`` (rad, from East towards North) is the direction of the map's +y axis
    (forward); +x is 90 deg clockwise from it (right). Rows run along y, row 0 at
    ``y_max`` (the far end); columns along x from ``x_min``.
    """

    origin_lla: tuple[float, float, float]  # lon, lat (deg), alt (m, as the INS gives it)
    heading: float
    x_min: float
    y_max: float
    cell: float
    rows: int
    cols: int

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def R_enu2map(self) -> np.ndarray:
        c, s = math.cos(self.heading), math.sin(self.heading)
        return np.array([[s, -c, 0.0], [c, s, 0.0], [0.0, 0.0, 1.0]])  # rows: right, forward, up

    def to_map(self, p_enu: np.ndarray) -> np.ndarray:
        return apply_rotation(self.R_enu2map, p_enu)

    def cell_index(self, p_map: np.ndarray):
        """(flat index [...], inside [...]) of map-frame points [..., 3]."""
        col = np.floor((p_map[..., 0] - self.x_min) / self.cell).astype(np.int64)
        row = np.floor((self.y_max - p_map[..., 1]) / self.cell).astype(np.int64)
        inside = (col >= 0) & (col < self.cols) & (row >= 0) & (row < self.rows)
        return row * self.cols + col, inside

    def centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(x [cols], y [rows]) cell centres in the map frame (m)."""
        return (self.x_min + (np.arange(self.cols) + 0.5) * self.cell,
                self.y_max - (np.arange(self.rows) + 0.5) * self.cell)

    def to_dict(self) -> dict:
        lon, lat, alt = self.origin_lla
        return {"origin": {"lon_deg": lon, "lat_deg": lat, "alt_m": alt},
                "frame": "map frame = local ENU at the origin (frames.lla_to_enu) turned about Up by heading: "
                         "x right, y forward (heading), z up (m)",
                "heading_deg_from_east": math.degrees(self.heading), "cell_m": self.cell,
                "shape": [self.rows, self.cols], "x_range_m": [self.x_min, self.x_min + self.cols * self.cell],
                "y_range_m": [self.y_max - self.rows * self.cell, self.y_max],
                "rows": "row 0 is the far end (largest y)"}


def _roi_corners(camera_height: float) -> np.ndarray:
    """[4, 3] vertical-frame corners of the ROI on the reference plane, in real metres."""
    g, s = GEOMETRY_GRID, camera_height / REF_PLANE_Y
    return np.array([[x * s, camera_height, z * s] for x in (g.x_min, g.x_max) for z in (g.z_min, g.z_max)])


def plan_grid(drive: Drive, align: str = "drive", max_cells: int | None = None) -> MapGrid:
    """The map covering every frame's ROI, from the INS records alone (no image is read).

    Refused before anything map-sized is allocated: a map of more than ``max_cells`` cells
    (default ``MAX_CELLS``) and, unless ``max_cells`` is given, a map of more than
    ``SPARSE_MIN_CELLS`` cells that is over ``SPARSE_FACTOR`` times larger than all its frames'
    ROIs together (frames far apart: a GNSS jump). The message names the two frames of the
    longest step."""
    if align not in ("drive", "north"):
        raise DriveError(f"unknown --align {align!r}; expected 'drive' or 'north'")
    origin = record_origin(drive.frames[0].record)
    corners = _roi_corners(drive.camera.camera_height)
    pts, fwd, centres = [], np.zeros(2), []
    for f in drive.frames:
        pl = FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, origin)
        pts.append(pl.to_enu(corners))
        centres.append(pl.t[:2])
        d = pl.A[:2, 2]  # the vertical frame's forward (z) axis in ENU, horizontal part
        fwd += d / max(np.linalg.norm(d), 1e-9)
    fwd /= len(drive.frames)
    heading = math.pi / 2
    if align == "drive" and np.linalg.norm(fwd) > 0.5:  # a loop has no one direction: north-up then
        heading = math.atan2(fwd[1], fwd[0])
        # Over a long drive the path's own direction is what keeps the map narrow (a camera
        # mounted 1 deg off the car's axis would widen a 1 km map by 17 m): the principal
        # axis of the camera positions, pointing the way the car drove.
        c = np.array(centres)
        if np.linalg.norm(c[-1] - c[0]) > GEOMETRY_GRID.z_max:
            axis = np.linalg.svd(c - c.mean(0), full_matrices=False)[2][0]
            axis = axis if axis @ (c[-1] - c[0]) > 0 else -axis
            heading = math.atan2(axis[1], axis[0])
    pts = np.concatenate(pts)
    probe = MapGrid(origin, heading, 0.0, 0.0, CELL, 1, 1)
    q = probe.to_map(pts)
    x_min = math.floor((q[:, 0].min() - MARGIN_M) / CELL) * CELL
    y_max = math.ceil((q[:, 1].max() + MARGIN_M) / CELL) * CELL
    cols = int(math.ceil((q[:, 0].max() + MARGIN_M - x_min) / CELL))
    rows = int(math.ceil((y_max - q[:, 1].min() + MARGIN_M) / CELL))
    cells = rows * cols
    roi_cells = float(np.ptp(corners[:, 0]) * np.ptp(corners[:, 2])) / CELL ** 2
    sparse = (max_cells is None and cells > SPARSE_MIN_CELLS
              and cells > SPARSE_FACTOR * len(drive.frames) * roi_cells)
    limit = MAX_CELLS if max_cells is None else max_cells
    if cells > limit or sparse:  # refused before anything map-sized is allocated
        step = ""
        if len(centres) > 1:
            c = np.array(centres)
            k = int(np.argmax(np.linalg.norm(np.diff(c, axis=0), axis=1)))
            step = (f"; the longest step is {float(np.linalg.norm(c[k + 1] - c[k])):.1f} m, between "
                    f"{frame_source(drive, drive.frames[k])} and {frame_source(drive, drive.frames[k + 1])}")
        why = (f"more than --max-cells {limit}" if cells > limit else
               f"over {SPARSE_FACTOR} times the {len(drive.frames) * roi_cells / 1e6:.2f}M cells its "
               f"{len(drive.frames)} frames can cover (frames far apart)")
        raise DriveError(f"the drive's map would be {rows} x {cols} cells ({cells / 1e6:.1f}M, about "
                         f"{cells * BYTES_PER_CELL / 2 ** 30:.1f} GiB), {why}{step}: map it in parts (--start/--end), "
                         "use --align drive for a straight drive, or give --max-cells to accept it")
    return MapGrid(origin, heading, x_min, y_max, CELL, rows, cols)


# -------------------------------------------------------------------------- fusion


def rotate_sh_degree1(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """SH coefficients [N, K, 3] of Gaussians moved by rotation R (old -> new frame).

    The degree-1 band is C1 (-y c1 + z c2 - x c3) = C1 d . v with v = (-c3, -c1, c2): v turns
    like a direction. Higher bands are dropped (the models predict degree 1).
    """
    out = sh[:, : min(sh.shape[1], 4)].copy()
    if out.shape[1] == 4:
        v = np.stack([-out[:, 3], -out[:, 1], out[:, 2]], axis=1)  # [N, 3 (xyz), 3 (rgb)]
        v = np.einsum("ij,njc->nic", R, v)
        out[:, 1], out[:, 2], out[:, 3] = -v[:, 1], v[:, 2], -v[:, 0]
    return out


def _frame_means(index: np.ndarray, *values: np.ndarray):
    """(unique flat cells, count per cell, per-cell mean of each value) of one frame's samples."""
    cells, inverse, count = np.unique(index, return_inverse=True, return_counts=True)
    means = [np.bincount(inverse, weights=v, minlength=cells.size) / count for v in values]
    return cells, count, means


@dataclass
class FrameMaps:
    """One frame, reconstructed, in real units (vertical frame)."""

    elevation: np.ndarray  # [164, 64] cm, NaN unseen
    uncertainty: np.ndarray  # [164, 64] cm
    scale: float  # real metres per model-world metre
    camera_height: float  # m
    gaussian_means: np.ndarray | None = None  # [N, 3] real metres, vertical frame
    gaussian_sh: np.ndarray | None = None  # [N, K, 3]
    gt: np.ndarray | None = None  # [164, 64] cm
    gt_valid: np.ndarray | None = None  # [164, 64] bool


class MapAccumulator:
    """Running sums over the map's cells (flat [R * C] arrays); frames are added one at a time."""

    def __init__(self, grid: MapGrid, sigma_floor: float = SIGMA_FLOOR_CM, supersample: int = SUPERSAMPLE,
                 sh_coeffs: int = 4, with_gt: bool = False):
        n = grid.rows * grid.cols
        self.grid, self.sigma_floor, self.f = grid, sigma_floor, supersample
        self.w = np.zeros(n)  # sum of weights (1 / cm^2)
        self.wh = np.zeros(n)  # sum of weight * height (m, ENU up from the origin)
        self.whh = np.zeros(n)
        self.wref = np.zeros(n)  # sum of weight * the frame's reference plane height (m)
        self.hsum = np.zeros(n)  # equal-weight sum of heights (the comparison fusion)
        self.count = np.zeros(n, np.int32)
        self.cw = np.zeros(n, np.float32)  # colour weights
        self.csh = np.zeros((n, sh_coeffs, 3), np.float32)
        self.with_gt = with_gt
        if with_gt:
            self.gsum, self.gref = np.zeros(n), np.zeros(n)
            self.gcount = np.zeros(n, np.int32)
            # the evaluation: only (frame, cell) pairs with both a prediction and GT, so that the
            # fused and the single-frame errors are over the same frames of each cell
            self.esum = np.zeros(n, np.float32)  # sum over frames of |pred - gt| (cm)
            self.ecount = np.zeros(n, np.int32)
            self.ew, self.ewp, self.ewg = np.zeros(n), np.zeros(n), np.zeros(n)  # weights, w pred, w gt
            self.ep, self.eg = np.zeros(n), np.zeros(n)  # equal-weight sums of pred and gt
        sub = GEOMETRY_GRID.refined(supersample)
        self._sub_x, self._sub_z = sub.centres()  # [164 f, 64 f] model-world metres
        rows, cols = np.meshgrid(np.arange(sub.nz) // supersample, np.arange(sub.nx) // supersample, indexing="ij")
        self._parent = (rows * GEOMETRY_GRID.nx + cols).ravel()
        self.frames = 0

    def nbytes(self) -> int:
        """Bytes held by the map-sized sums (the memory that grows with the map)."""
        return sum(v.nbytes for k, v in vars(self).items() if isinstance(v, np.ndarray) and not k.startswith("_"))

    def _samples(self, maps: FrameMaps, pl: FramePlacement, heights_cm: np.ndarray):
        """(flat map cell, inside, height up m, reference up m) of every sample of a [164, 64] map."""
        s = maps.scale
        h = heights_cm.ravel()[self._parent]
        x, z = self._sub_x.ravel() * s, self._sub_z.ravel() * s
        B = self.grid.R_enu2map @ pl.A  # vertical frame -> map frame
        ref = np.stack([x, np.full_like(x, maps.camera_height), z], -1)
        qref = apply_rotation(B, ref) + self.grid.to_map(pl.t)
        q = qref - (np.nan_to_num(h) / 100.0)[:, None] * B[:, 1]  # h cm up: the vertical y is h / 100 m less
        idx, inside = self.grid.cell_index(q)
        return idx, inside & np.isfinite(h), q[:, 2], qref[:, 2]

    def add(self, maps: FrameMaps, pl: FramePlacement) -> dict:
        """Fuse one frame; returns its per-frame numbers (cells touched, single-frame error)."""
        idx, ok, up, ref = self._samples(maps, pl, maps.elevation)
        sig = maps.uncertainty.ravel()[self._parent].astype(np.float64)
        w = 1.0 / (np.nan_to_num(sig, nan=1e3) ** 2 + self.sigma_floor ** 2)
        cells, _, (h, r, wm) = _frame_means(idx[ok], up[ok], ref[ok], w[ok])
        self.w[cells] += wm
        self.wh[cells] += wm * h
        self.whh[cells] += wm * h * h
        self.wref[cells] += wm * r
        self.hsum[cells] += h
        self.count[cells] += 1
        out = {"cells": int(cells.size)}
        if maps.gaussian_means is not None:
            self._add_colour(maps, pl)
        if self.with_gt and maps.gt is not None:
            gidx, gok, gup, gref = self._samples(maps, pl, np.where(maps.gt_valid, maps.gt, np.nan))
            gcells, _, (gh, gr) = _frame_means(gidx[gok], gup[gok], gref[gok])
            self.gsum[gcells] += gh
            self.gref[gcells] += gr
            self.gcount[gcells] += 1
            both = ok & gok
            ecells, _, (eh, egh, ew) = _frame_means(gidx[both], up[both], gup[both], w[both])
            self.esum[ecells] += (100.0 * np.abs(eh - egh)).astype(np.float32)
            self.ecount[ecells] += 1
            self.ew[ecells] += ew
            self.ewp[ecells] += ew * eh
            self.ewg[ecells] += ew * egh
            self.ep[ecells] += eh
            self.eg[ecells] += egh
            valid = maps.gt_valid & np.isfinite(maps.elevation)
            out["frame_aae_cm"] = float(np.abs(maps.elevation - maps.gt)[valid].mean()) if valid.any() else None
        self.frames += 1
        return out

    def _add_colour(self, maps: FrameMaps, pl: FramePlacement) -> None:
        n = maps.gaussian_means.shape[0]
        f = int(round(math.sqrt(n / (GEOMETRY_GRID.nz * GEOMETRY_GRID.nx))))
        gz, gx = GEOMETRY_GRID.nz * f, GEOMETRY_GRID.nx * f
        rows, cols = np.meshgrid(np.arange(gz) // f, np.arange(gx) // f, indexing="ij")
        parent = (rows * GEOMETRY_GRID.nx + cols).ravel()
        seen = np.isfinite(maps.elevation.ravel()[parent])
        sig = np.nan_to_num(maps.uncertainty.ravel()[parent].astype(np.float64), nan=1e3)
        w = 1.0 / (sig ** 2 + self.sigma_floor ** 2)
        q = self.grid.to_map(pl.to_enu(maps.gaussian_means))
        idx, inside = self.grid.cell_index(q)
        keep = inside & seen
        R = self.grid.R_enu2map @ pl.A
        sh = rotate_sh_degree1(maps.gaussian_sh[keep].astype(np.float64), R)
        k = sh.shape[1]
        cells, inverse, cnt = np.unique(idx[keep], return_inverse=True, return_counts=True)
        wk = w[keep]
        wsum = np.bincount(inverse, weights=wk, minlength=cells.size)
        flat = (sh * wk[:, None, None]).reshape(len(wk), -1)
        shsum = np.stack([np.bincount(inverse, weights=flat[:, j], minlength=cells.size)
                          for j in range(flat.shape[1])], -1).reshape(-1, k, 3)
        # each frame adds its weight-averaged colour once per cell, with the mean weight
        wmean = wsum / cnt
        self.cw[cells] += wmean.astype(np.float32)
        self.csh[cells, :k] += (shsum / cnt[:, None, None]).astype(np.float32)

    def result(self) -> "FusedMap":
        shape = self.grid.shape
        seen = self.count > 0
        with np.errstate(invalid="ignore", divide="ignore"):
            height = np.where(seen, self.wh / self.w, np.nan)
            ref = np.where(seen, self.wref / self.w, np.nan)
            var = np.maximum(self.whh / self.w - height ** 2, 0.0)
            fused = FusedMap(
                grid=self.grid, frames=self.frames,
                height_m=height.reshape(shape),
                elevation_cm=(100.0 * (height - ref)).astype(np.float32).reshape(shape),
                uncertainty_cm=np.where(seen, 1.0 / np.sqrt(self.w), np.nan).astype(np.float32).reshape(shape),
                spread_cm=np.where(self.count > 1, 100.0 * np.sqrt(var), np.nan).astype(np.float32).reshape(shape),
                count=self.count.reshape(shape).copy(),
                height_equal_m=np.where(seen, self.hsum / np.maximum(self.count, 1), np.nan).reshape(shape),
                sh=np.where((self.cw > 0)[:, None, None], self.csh / np.maximum(self.cw, 1e-12)[:, None, None],
                            np.nan).astype(np.float32).reshape(shape + self.csh.shape[1:]),
            )
            if self.with_gt and self.gcount.any():
                gseen = self.gcount > 0
                gh = np.where(gseen, self.gsum / np.maximum(self.gcount, 1), np.nan)
                gref = np.where(seen, ref, np.where(gseen, self.gref / np.maximum(self.gcount, 1), np.nan))
                fused.gt_height_m = gh.reshape(shape)
                fused.gt_elevation_cm = (100.0 * (gh - gref)).astype(np.float32).reshape(shape)
                fused.gt_count = self.gcount.reshape(shape).copy()
                fused.single_frame_error_cm = np.where(self.ecount > 0, self.esum / np.maximum(self.ecount, 1),
                                                       np.nan).astype(np.float32).reshape(shape)
                fused.single_frame_pairs = self.ecount.reshape(shape).copy()
                e = self.ecount > 0
                n_e = np.maximum(self.ecount, 1)
                fused.eval_error_cm = np.where(e, 100.0 * np.abs(self.ewp - self.ewg) / np.maximum(self.ew, 1e-300),
                                               np.nan).astype(np.float32).reshape(shape)
                fused.eval_error_equal_cm = np.where(e, 100.0 * np.abs(self.ep - self.eg) / n_e,
                                                     np.nan).astype(np.float32).reshape(shape)
        return fused


@dataclass
class FusedMap:
    """The fused map's arrays, each [R, C] over ``grid`` (NaN where no frame saw a cell)."""

    grid: MapGrid
    frames: int
    height_m: np.ndarray  # ENU up from the origin, weighted mean
    elevation_cm: np.ndarray  # height - the fused reference plane (the plane camera_height below the cameras)
    uncertainty_cm: np.ndarray  # 1 / sqrt(sum of weights): the weighted mean's sigma for independent frames
    spread_cm: np.ndarray  # weighted standard deviation of the frames' heights (2+ frames)
    count: np.ndarray  # frames that saw the cell
    height_equal_m: np.ndarray  # equal-weight mean (for comparison)
    sh: np.ndarray  # [R, C, K, 3] fused SH coefficients of the Gaussians (map frame)
    gt_height_m: np.ndarray | None = None
    gt_elevation_cm: np.ndarray | None = None
    gt_count: np.ndarray | None = None
    single_frame_error_cm: np.ndarray | None = None  # per cell: mean over frames of |pred - gt|
    single_frame_pairs: np.ndarray | None = None
    eval_error_cm: np.ndarray | None = None  # |fused pred - fused gt| (cm) over the frames with both
    eval_error_equal_cm: np.ndarray | None = None  # the same with equal weights

    def colour(self, direction=(0.0, 0.0, -1.0)) -> np.ndarray:
        """[R, C, 3] colour in [0, 1] seen along ``direction`` (map frame; default straight down)."""
        from ..render import SH_C0

        c = SH_C0 * self.sh[..., 0, :] + 0.5
        if self.sh.shape[-2] >= 4:
            x, y, z = direction
            c = c + SH_C1 * (-y * self.sh[..., 1, :] + z * self.sh[..., 2, :] - x * self.sh[..., 3, :])
        return np.clip(c, 0.0, 1.0)

    def accuracy(self) -> dict | None:
        """The fused map against the fused GT, beside the single frames, on the same cells and
        frames (None without GT). See ``definition`` in the result."""
        if self.gt_height_m is None:
            return None
        cells = np.isfinite(self.eval_error_cm)
        if not cells.any():
            return {"cells": 0}
        pairs = self.single_frame_pairs[cells]
        single = self.single_frame_error_cm[cells]
        multi = self.single_frame_pairs >= 2
        as_made = cells & np.isfinite(self.height_m) & np.isfinite(self.gt_height_m)
        return {
            "cells": int(cells.sum()),
            "fused_aae_cm": float(self.eval_error_cm[cells].mean()),
            "fused_equal_weights_aae_cm": float(self.eval_error_equal_cm[cells].mean()),
            "single_frame_aae_cm": float(single.mean()),
            "single_frame_aae_pairs_cm": float((single * pairs).sum() / pairs.sum()),
            "fused_rmse_cm": float(np.sqrt((self.eval_error_cm[cells] ** 2).mean())),
            "mean_frames_per_cell": float(pairs.mean()),
            "cells_two_frames_or_more": int(multi.sum()),
            "fused_aae_cm_two_frames_or_more": float(self.eval_error_cm[multi].mean()) if multi.any() else None,
            "single_frame_aae_cm_two_frames_or_more": float(self.single_frame_error_cm[multi].mean())
            if multi.any() else None,
            "map_aae_cm": float(100.0 * np.abs(self.height_m - self.gt_height_m)[as_made].mean()),
            "definition": "AAE (cm) of absolute heights (ENU up) per map cell, averaged over the cells where at "
                          "least one frame has both a prediction and GT, over those (frame, cell) pairs. "
                          "fused: |uncertainty-weighted mean of the frames' predictions - the GT maps placed and "
                          "fused the same way (same frames, same weights)|; fused_equal_weights: the same with "
                          "equal weights; single_frame: the mean over the frames of |that frame's prediction - "
                          "its GT| (pairs: averaged over (frame, cell) pairs instead of cells). map_aae: the "
                          "delivered map (every prediction, GT or not) against the fused GT.",
        }


# ----------------------------------------------------------------------- streaming


def peak_rss_mb() -> float:
    """This process's peak resident memory (MiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20
    except OSError:
        return float("nan")


def frame_maps(model, cfg, drive: Drive, frame: DriveFrame, pl: FramePlacement, with_gt: bool = True,
               R_l2c: np.ndarray | None = None, prior_offset_cm: float | None = None):
    """Run the model on one frame -> (FrameMaps in real units, seconds the model took);
    ``R_l2c``: the mount to give the model (default: the drive's); ``prior_offset_cm``: real
    cm to raise its car-plane prior by."""
    from dataclasses import replace

    from ..data.rsrd import load_gt
    from .reconstruct import load_user_image, predict, prepare_input, world_scale

    spec = replace(drive.camera, pitch=pl.pitch, roll=pl.roll)
    x, camera, _ = prepare_input(load_user_image(frame.image), spec, cfg)
    s = world_scale(spec)
    mount = drive.R_l2c if R_l2c is None else R_l2c
    rec = predict(model, x, camera, scale=s, R_l2c=mount, prior_offset_cm=prior_offset_cm,  # the prior reads both
                  source=frame.image)
    maps = FrameMaps(rec.elevation, rec.uncertainty, s, spec.camera_height)
    if rec.gaussians is not None:
        g = rec.gaussians
        maps.gaussian_means = g.means.detach().double().cpu().numpy() * s
        maps.gaussian_sh = g.sh.detach().float().cpu().numpy()
    if with_gt and frame.gt is not None:
        gt, mask = load_gt(frame.gt)
        maps.gt, maps.gt_valid = gt, valid_elevation_mask(gt, mask)
    return maps, rec.timings.get("predict_s", 0.0)


class TrackMount(NamedTuple):
    """What ``--track-plane`` gives one frame of a drive map."""

    R_l2c: np.ndarray  # the mount turned by the tilt (the drive's, with nothing in reach)
    tilt_cm_per_m: float | None  # None: no other frame in reach
    offset_cm: float | None
    plane: object  # the TrackPlane (its sd: the fit's, or the priors' with nothing in reach)


def track_mounts(drive: Drive, causal: bool = False) -> list[TrackMount]:
    """Per frame: the mount turned by the tilt the drive's other poses show, that tilt in
    cm/m, the fitted offset in real cm (both None for a frame with no other in reach) and the
    fit itself (``bevgs.model.track_plane``; ``causal``: the earlier frames alone)."""
    import torch

    from ..model.track_plane import along_drive

    planes = along_drive([f.record for f in drive.frames], drive.R_l2c, drive.T_l2c, drive.camera.camera_height,
                         causal)
    R = torch.as_tensor(np.asarray(drive.R_l2c, dtype=np.float64))
    return [TrackMount(tp.mount(R).numpy(), tp.tilt_cm_per_m, tp.offset_cm, tp) if tp.usable
            else TrackMount(drive.R_l2c, None, None, tp) for tp in planes]


def build_map(drive: Drive, model, cfg, grid: MapGrid, frames_csv: Path | None = None,
              progress=None, sigma_floor: float = SIGMA_FLOOR_CM, supersample: int = SUPERSAMPLE,
              track_plane: str | None = None):
    """Stream every frame of ``drive`` through the model into the map; with ``track_plane``
    ("drive": all other frames, "past": the earlier ones) each frame's car-plane prior is
    moved by the tilt and offset the drive's other poses show (``track_mounts``).

    Returns (FusedMap, per-frame rows [dict], timings). Frames are read, reconstructed,
    fused and dropped one at a time; the rows are a few numbers per frame.
    """
    mounts = (track_mounts(drive, track_plane == "past") if track_plane
              else [TrackMount(drive.R_l2c, None, None, None)] * len(drive.frames))
    with_gt = any(f.gt is not None for f in drive.frames)
    acc = MapAccumulator(grid, sigma_floor, supersample, with_gt=with_gt)
    rows, t_model, t_fuse = [], 0.0, 0.0
    t0 = _time.perf_counter()
    writer = None
    fh = frames_csv.open("w", newline="") if frames_csv else None
    try:
        for k, frame in enumerate(drive.frames):
            pl = FramePlacement.of(frame.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
            m = mounts[k]
            maps, dt_model = frame_maps(model, cfg, drive, frame, pl, with_gt, m.R_l2c, m.offset_cm)
            t = _time.perf_counter()
            info = acc.add(maps, pl)
            dt_fuse = _time.perf_counter() - t
            t_model += dt_model
            t_fuse += dt_fuse
            cam = grid.to_map(pl.t)
            row = {"index": k, "time": frame.time, "x_m": float(cam[0]), "y_m": float(cam[1]), "z_m": float(cam[2]),
                   "pitch_deg": math.degrees(pl.pitch), "roll_deg": math.degrees(pl.roll),
                   "cells": info["cells"], "frame_aae_cm": info.get("frame_aae_cm"),
                   "track_tilt_cm_per_m": m.tilt_cm_per_m, "track_offset_cm": m.offset_cm,
                   "track_sd_cm": None if m.plane is None else m.plane.rms_sd(GEOMETRY_GRID.scaled(maps.scale)),
                   "model_ms": 1000 * dt_model, "fuse_ms": 1000 * dt_fuse, "rss_mb": current_rss_mb()}
            rows.append(row)
            if fh is not None:
                if writer is None:
                    writer = csv.DictWriter(fh, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow({k2: ("" if v is None else (f"{v:.4f}" if isinstance(v, float) else v))
                                 for k2, v in row.items()})
                fh.flush()
            if progress:
                progress(k + 1, len(drive.frames), row)
    finally:
        if fh is not None:
            fh.close()
    wall = _time.perf_counter() - t0
    n = max(len(drive.frames), 1)
    timings = {"frames": len(drive.frames), "wall_s": wall, "per_frame_s": wall / n,
               "model_per_frame_s": t_model / n, "fuse_per_frame_s": t_fuse / n,
               "accumulator_mb": acc.nbytes() / 2 ** 20}
    return acc.result(), rows, timings


def camera_poses(grid: MapGrid, drive: Drive, rows: list[dict]) -> list[dict]:
    """Per frame: the left camera's centre and camera -> map rotation (OpenCV axes) in the map frame."""
    out = []
    for frame, row in zip(drive.frames, rows):
        pl = FramePlacement.of(frame.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
        R_cam2map = grid.R_enu2map @ pl.A @ pl.R_vert2cam.T
        out.append({"time": frame.time, "position": grid.to_map(pl.t).tolist(), "R_cam2map": R_cam2map.tolist()})
    return out


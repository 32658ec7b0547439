"""Reading the RSRD dataset, or any data written in its layout (docs/rsrd_layout.md).

```
<root>/train/<sequence>/left_half/<time>.jpg     960x540 rectified left image
<root>/train/<sequence>/right_half/<time>.jpg    960x540 rectified right image
<root>/train/<sequence>/pcd/<time>.pcd           optional LiDAR point cloud
<root>/calib/calib_<YYYYMMDD>_half.pkl           K, B (mm), R, T (LiDAR -> left camera), Width, Height
<root>/filenames/{train,test}/<chunk>.pkl        list of INS records, one per frame
<root>/preprocessed/{train,test}/<time>.pkl      [ele_gt float32 [164,64] cm, ele_mask bool [164,64]]
```

Image folders are looked up under ``<root>/<split>/<sequence>`` first and then under
``<root>/train/<sequence>`` (RSRD keeps every sequence under ``train/``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ..config import RSRD_IMAGE_HEIGHT, RSRD_IMAGE_WIDTH, DataConfig
from ..fileio import safe_pickle_load
from .. import validate as V
from . import safe_paths as SP
from .ins import read_ins_file
from .manifest import stale_gt_warning
from ..frames import (GEOMETRY_GRID, StereoCamera, frame_relative_pose, ins_pose, scale_intrinsics,
                      valid_elevation_mask)

SPLITS = ("train", "test")
RECORD_KEYS = tuple(V.RECORD_FIELDS)  # checked by ``validate.ins_record``
CALIB_KEYS = ("K", "B", "R", "T", "Width", "Height")


class DatasetError(V.InputError):
    """Bad input in an RSRD-layout dataset; the message names the file and the problem."""


@dataclass
class RSRDLayout:
    """Where the four parts of a dataset live; each defaults to its folder under ``root``."""

    root: Path | None = None
    images: Path | None = None  # holds train/<sequence>/... (default: root)
    calib: Path | None = None  # holds calib_<date>_half.pkl (default: root/calib)
    filenames: Path | None = None  # holds {train,test}/<chunk>.pkl (default: root/filenames)
    preprocessed: Path | None = None  # holds {train,test}/<time>.pkl (default: root/preprocessed)

    def __post_init__(self):
        self._bases = {}

        def pick(given, sub, name):
            if given is not None:
                self._bases[name] = Path(given)  # a part given on its own is its own root
                return Path(given)
            if self.root is None:
                raise DatasetError(f"no dataset root given and no '{sub or 'images'}' directory")
            self._bases[name] = Path(self.root)
            return Path(self.root) / sub if sub else Path(self.root)

        self.images = pick(self.images, "", "images")
        self.calib = pick(self.calib, "calib", "calib")
        self.filenames = pick(self.filenames, "filenames", "filenames")
        self.preprocessed = pick(self.preprocessed, "preprocessed", "preprocessed")

    # Every path below is built from index data (a record's time, its sequence): each part
    # goes through ``safe_paths`` and the result must stay inside the dataset root (or the
    # part's own folder when it was given on its own), symbolic links included.
    def _inside(self, part: str, path: Path, what: str) -> Path:
        return SP.inside(self._bases[part], path, what, error=DatasetError)

    @staticmethod
    def _split(split: str) -> str:
        if split not in SPLITS:
            raise DatasetError(f"unknown split {V.describe(split)}; expected one of {SPLITS}")
        return split

    def calib_path(self, date: str) -> Path:
        if not isinstance(date, str) or not (len(date) == 8 and date.isascii() and date.isdigit()):
            raise DatasetError(f"{self.calib}: calibration date {V.describe(date)} is not YYYYMMDD (8 digits)")
        return self._inside("calib", self.calib / f"calib_{date}_half.pkl", "calibration file")

    def find_calibration(self, date: str, needed_by: str = "") -> Path:
        """The one calibration file of ``date``; refuses a date with none, or with several
        files it could mean (``calib_<date>*.pkl``: which one applies would be a guess)."""
        path = self.calib_path(date)
        others = sorted(p for p in self.calib.glob(f"calib_{date}*.pkl") if p != path) if self.calib.is_dir() else []
        by = f" (needed by frame {needed_by})" if needed_by else ""
        if not path.is_file():
            hint = f"; found {', '.join(p.name for p in others)}: rename the one that applies" if others else ""
            raise DatasetError(f"{path}: no calibration for date {date}{by}{hint}")
        if others:
            raise DatasetError(f"{self.calib}: {len(others) + 1} calibration files for date {date}{by}: "
                               f"{', '.join(p.name for p in [path, *others])}; bevgs reads {path.name}, so keep "
                               "only that one (move the others out of the folder)")
        return path

    def sequence_dir(self, split: str, sequence: str) -> Path:
        SP.safe_name(sequence, "sequence", self.images, error=DatasetError)
        own = self.images / self._split(split) / sequence
        path = own if own.is_dir() else self.images / "train" / sequence
        return self._inside("images", path, "sequence folder")

    def image_path(self, split: str, sequence: str, time: str, side: str = "left") -> Path:
        if side not in ("left", "right"):
            raise DatasetError(f"unknown image side {V.describe(side)}; expected 'left' or 'right'")
        SP.rsrd_time(time, self.images, error=DatasetError)
        return self._inside("images", self.sequence_dir(split, sequence) / f"{side}_half" / f"{time}.jpg", "image")

    def pcd_path(self, split: str, sequence: str, time: str) -> Path:
        SP.rsrd_time(time, self.images, error=DatasetError)
        return self._inside("images", self.sequence_dir(split, sequence) / "pcd" / f"{time}.pcd", "point cloud")

    def gt_path(self, split: str, time: str) -> Path:
        SP.rsrd_time(time, self.preprocessed, error=DatasetError)
        return self._inside("preprocessed", self.preprocessed / self._split(split) / f"{time}.pkl",
                            "ground-truth file")

    def index_files(self, split: str) -> list[Path]:
        d = self.filenames / self._split(split)
        if not d.is_dir():
            raise DatasetError(f"{d}: index directory for split '{split}' not found")
        return [self._inside("filenames", p, "index file") for p in sorted(d.glob("*.pkl"))]


# ------------------------------------------------------------------ file readers


@dataclass
class Calibration:
    K: np.ndarray  # [3, 3] half-resolution intrinsics (OpenCV convention)
    baseline_m: float
    R: np.ndarray  # [3, 3] LiDAR -> left camera
    T: np.ndarray  # [3] LiDAR -> left camera (m)
    width: int
    height: int


def load_calibration(path: Path) -> Calibration:
    """Read and check a calibration pickle: K a pinhole matrix for the image size, B a
    baseline in mm, R a proper rotation, T finite, all within ``validate.LIMITS``."""
    if not path.is_file():
        raise DatasetError(f"{path}: calibration file not found")
    d = safe_pickle_load(path)
    if not isinstance(d, dict):
        raise DatasetError(f"{path}: calibration must be a dict with keys {CALIB_KEYS}, got {V.describe(d)}")
    missing = [k for k in CALIB_KEYS if k not in d]
    if missing:
        raise DatasetError(f"{path}: calibration is missing key(s) {missing}; expected {list(CALIB_KEYS)}")
    err = DatasetError
    width = V.number(d["Width"], "Width", path, "image_side_px", integer=True, error=err)
    height = V.number(d["Height"], "Height", path, "image_side_px", integer=True, error=err)
    K = V.intrinsics(V.matrix(d["K"], (3, 3), "K", path, error=err), path, size=(width, height), error=err)
    B = V.number(float(V.matrix(d["B"], (1,), "B", path, error=err)[0]), "B", path, "baseline_mm", error=err)
    R = V.rotation(V.matrix(d["R"], (3, 3), "R", path, error=err), path, error=err)
    T = V.matrix(d["T"], (3,), "T", path, error=err)
    for i, t in enumerate(T):
        V.number(t, f"T[{i}]", path, "lidar_offset_m", error=err)
    return Calibration(K, B / 1000.0, R, T, width, height)


def load_index(path: Path) -> list[dict]:
    """Read and check an index pickle: a list of INS records, each through
    ``validate.ins_record``, their time and path checked as the names of files and folders
    (``ins.read_ins_file``, the one INS reader)."""
    return read_ins_file(path, DatasetError, dataset_index=True)


def load_gt(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """[ele_gt float32 [164, 64] cm, ele_mask bool [164, 64]] from a preprocessed pickle."""
    if not path.is_file():
        raise DatasetError(f"{path}: ground-truth file not found")
    obj = safe_pickle_load(path)
    if not isinstance(obj, (list, tuple)) or len(obj) != 2 or \
            not all(isinstance(o, np.ndarray) for o in obj):
        raise DatasetError(f"{path}: ground truth must be [ele_gt, ele_mask] (two arrays), got {V.describe(obj)}")
    gt, mask = obj
    shape = GEOMETRY_GRID.shape
    if gt.shape != shape or mask.shape != shape:
        raise DatasetError(f"{path}: ele_gt {gt.shape} / ele_mask {mask.shape}, expected {shape} each")
    if not np.issubdtype(gt.dtype, np.floating):
        raise DatasetError(f"{path}: ele_gt has dtype {gt.dtype}, expected float32 (cm)")
    if mask.dtype != np.bool_:
        raise DatasetError(f"{path}: ele_mask has dtype {mask.dtype}, expected bool")
    rng = V.LIMITS["elevation_cm"]
    bad = mask & ~(np.isfinite(gt) & (np.abs(gt) <= rng.hi))
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise DatasetError(f"{path}: ele_gt has {int(bad.sum())} masked cell(s) that are not {rng.text()}, "
                           f"first [{r}, {c}] = {V.describe(float(gt[r, c]))}")
    return gt.astype(np.float32), mask


def load_image(path: Path, size: tuple[int, int]) -> Image.Image:
    """Open an RGB image and check it is ``size`` = (width, height)."""
    im, _ = V.read_rgb_image(path, error=DatasetError)  # the header checked before decoding, shown upright
    if im.size != tuple(size):
        raise DatasetError(f"{path}: image is {im.size[0]}x{im.size[1]}, expected {size[0]}x{size[1]} "
                           "(rectified half-resolution RSRD frames)")
    return im


def image_to_tensor(im: Image.Image, crop_rows: int, scale: float) -> torch.Tensor:
    """Crop the top ``crop_rows`` rows, resize by ``scale`` -> float32 [3, H, W] in [0, 1]."""
    im = im.crop((0, 0, im.size[0], crop_rows))
    if scale != 1.0:
        im = im.resize((round(im.size[0] * scale), round(crop_rows * scale)), Image.BILINEAR, reducing_gap=None)
    return torch.from_numpy(np.asarray(im, dtype=np.uint8).copy()).permute(2, 0, 1).float().div_(255.0)


# ---------------------------------------------------------------------- dataset


@dataclass
class Frame:
    """One indexed frame: its record, where it came from, and its neighbours in the chunk."""

    record: dict
    split: str
    chunk: str
    sequence: str
    next_record: dict | None = None
    prev_record: dict | None = None


@dataclass
class SkipReport:
    reasons: list[str] = field(default_factory=list)

    def __len__(self):
        return len(self.reasons)


class RSRDDataset(torch.utils.data.Dataset):
    """Frames of one split of an RSRD-layout dataset.

    Each sample is a dict: ``image``, ``right_image`` float32 [3, H, W] in [0, 1];
    ``K`` float32 [3, 3] for that image size; ``baseline`` (m); ``R_vert2cam``
    [3, 3]; ``pitch``, ``roll`` (rad); ``ele_gt`` float32 [164, 64] cm; ``ele_mask``
    and ``valid`` bool [164, 64]; ``time``, ``sequence`` str. With
    ``config.with_next``: ``has_next``, ``next_image`` (zeros when there is no next
    frame in the chunk) and ``next_R``, ``next_T`` mapping a point in this left
    camera frame to the next frame's left camera frame. With ``config.with_prev`` the
    same of the previous frame of the chunk: ``has_prev``, ``prev_image``, ``prev_R``, ``prev_T``.

    Construction checks the index, calibration and ground-truth files; with
    ``config.skip_bad`` broken frames are dropped and listed in ``self.skipped``.
    """

    def __init__(self, root=None, split: str = "train", config: DataConfig | None = None,
                 layout: RSRDLayout | None = None):
        if split not in SPLITS:
            raise DatasetError(f"unknown split {split!r}; expected one of {SPLITS}")
        self.split = split
        self.config = config or DataConfig()
        self.layout = layout or RSRDLayout(root=root)
        self.skipped = SkipReport()
        self._calib: dict[str, Calibration] = {}
        self.frames = self._index()
        stale = stale_gt_warning(self.layout.root) if self.layout.root is not None else None
        if stale:
            warnings.warn(stale, stacklevel=2)

    # -- indexing
    def _index(self) -> list[Frame]:
        files = self.layout.index_files(self.split)
        if not files:
            raise DatasetError(f"{self.layout.filenames / self.split}: no index pickles (*.pkl) found")
        frames = []
        for path in files:
            records = load_index(path)
            for i, rec in enumerate(records):
                nxt = records[i + 1] if i + 1 < len(records) else None
                seq = SP.rsrd_sequence(rec["path"], f"{path}: record {i}", error=DatasetError)
                if nxt is not None and nxt["path"] != rec["path"]:
                    nxt = None
                prv = records[i - 1] if i > 0 and records[i - 1]["path"] == rec["path"] else None
                frame = Frame(rec, self.split, path.stem, seq, nxt, prv)
                try:
                    self._check_frame(frame)
                except DatasetError as e:
                    if not self.config.skip_bad:
                        raise
                    self.skipped.reasons.append(str(e))
                    continue
                frames.append(frame)
        return frames

    def _check_frame(self, frame: Frame) -> None:
        rec = frame.record
        cal = self.calibration(rec["time"])
        pitch, roll, _, _ = ins_pose(rec, cal.R)
        V.camera_attitude(pitch, roll, f"{self.layout.filenames / self.split / frame.chunk}.pkl: frame {rec['time']} "
                          f"with {self.layout.calib_path(rec['time'][:8]).name}", error=DatasetError)
        if not self.layout.gt_path(self.split, frame.record["time"]).is_file():
            raise DatasetError(f"{self.layout.gt_path(self.split, frame.record['time'])}: ground-truth file not found")

    def calibration(self, time: str) -> Calibration:
        date = time[:8]
        if date not in self._calib:
            path = self.layout.find_calibration(date, needed_by=time)
            cal = load_calibration(path)
            if (cal.width, cal.height) != (RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT):
                raise DatasetError(f"{path}: calibration is for {cal.width}x{cal.height} images; bevgs reads "
                                   f"RSRD half-resolution {RSRD_IMAGE_WIDTH}x{RSRD_IMAGE_HEIGHT} frames "
                                   "(resize your images and scale K to match)")
            self._calib[date] = cal
        return self._calib[date]

    def __len__(self) -> int:
        return len(self.frames)

    # -- samples
    def camera(self, index: int) -> StereoCamera:
        """The frame's stereo camera for the network input size (cropped and scaled)."""
        rec = self.frames[index].record
        cal = self.calibration(rec["time"])
        _, _, R_vert2cam, _ = ins_pose(rec, cal.R)
        h, w = self.config.input_size
        return StereoCamera(scale_intrinsics(cal.K, self.config.image_scale), R_vert2cam, cal.baseline_m, w, h)

    def _image(self, frame: Frame, time: str, side: str) -> torch.Tensor:
        cal = self.calibration(time)
        path = self.layout.image_path(self.split, frame.sequence, time, side)
        im = load_image(path, (cal.width, cal.height))
        if cal.height < self.config.crop_rows:
            raise DatasetError(f"{path}: image has {cal.height} rows, fewer than the {self.config.crop_rows} kept")
        return image_to_tensor(im, self.config.crop_rows, self.config.image_scale)

    def __getitem__(self, index: int) -> dict:
        frame = self.frames[index]
        rec = frame.record
        cal = self.calibration(rec["time"])
        pitch, roll, R_vert2cam, _ = ins_pose(rec, cal.R)
        gt, mask = load_gt(self.layout.gt_path(self.split, rec["time"]))
        K = scale_intrinsics(cal.K, self.config.image_scale)
        sample = {
            "image": self._image(frame, rec["time"], "left"),
            "right_image": self._image(frame, rec["time"], "right"),
            "K": torch.tensor(K, dtype=torch.float32),
            "baseline": torch.tensor(cal.baseline_m, dtype=torch.float32),
            "R_vert2cam": torch.tensor(R_vert2cam, dtype=torch.float32),
            "R_l2c": torch.tensor(cal.R, dtype=torch.float32),  # the mount: the car's up axis is R_l2c @ e_z
            "pitch": torch.tensor(pitch, dtype=torch.float32),
            "roll": torch.tensor(roll, dtype=torch.float32),
            "ele_gt": torch.from_numpy(gt),
            "ele_mask": torch.from_numpy(mask),
            "valid": torch.from_numpy(valid_elevation_mask(gt, mask)),
            "time": rec["time"],
            "sequence": frame.sequence,
        }
        if self.config.with_next:
            sample.update(self._neighbour(frame, frame.next_record, "next", cal, sample["image"]))
        if self.config.with_prev:
            sample.update(self._neighbour(frame, frame.prev_record, "prev", cal, sample["image"]))
        return sample

    def _neighbour(self, frame: Frame, record: dict | None, name: str, cal: Calibration, like: torch.Tensor) -> dict:
        """``has_<name>``, ``<name>_image`` (zeros without one), ``<name>_R``, ``<name>_T`` of the
        chunk's next or previous frame ``record``."""
        if record is None:
            return {f"has_{name}": torch.tensor(False), f"{name}_image": torch.zeros_like(like),
                    f"{name}_R": torch.eye(3), f"{name}_T": torch.zeros(3)}
        # p_other = R p_cur + T: the other frame is the reference of the relative pose.
        R, T = frame_relative_pose(frame.record, record, cal.R, cal.T)
        return {f"has_{name}": torch.tensor(True), f"{name}_image": self._image(frame, record["time"], "left"),
                f"{name}_R": torch.tensor(R, dtype=torch.float32), f"{name}_T": torch.tensor(T, dtype=torch.float32)}

"""The camera of a user's image: a small YAML/JSON file, or RSRD calibration + INS record.

A camera file (YAML or JSON; see ``examples/camera.yaml``)::

    width: 960            # image size the intrinsics refer to (px)
    height: 540
    K: [[1004.78, 0.0, 498.22], [0.0, 1004.78, 259.52], [0.0, 0.0, 1.0]]  # or fx, fy, cx, cy
    camera_height: 1.10   # m above the road surface under the car
    pitch_deg: 19.0       # downward tilt of the optical axis (positive = looking down)
    roll_deg: 0.0         # rotation about the optical axis
    baseline: 0.1188      # m, optional: a right camera this far to the right (stereo)

K uses the OpenCV convention (pixel centres at integer coordinates). Every value must
be finite and within the physical ranges of ``bevgs.validate.LIMITS``; the error
names the file, the key, the value and the range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..config import RSRD_CROP_ROWS, RSRD_IMAGE_HEIGHT, RSRD_IMAGE_WIDTH
from ..data.rsrd import load_calibration
from ..frames import (GEOMETRY_GRID, HALF_PI, REF_PLANE_Y, StereoCamera, ins_pose, rot_x, rot_y,
                      scale_intrinsics, vert2cam)
from .. import validate as V

NETWORK_WIDTH = RSRD_IMAGE_WIDTH  # images are brought to RSRD's 960 px width


class CameraFileError(V.InputError):
    """A camera description that cannot be used; the message says why."""


@dataclass
class CameraSpec:
    K: np.ndarray  # [3, 3] for an image of (width, height)
    width: int
    height: int
    pitch: float  # rad
    roll: float  # rad
    camera_height: float = REF_PLANE_Y  # m
    baseline: float | None = None  # m
    #: [3, 3] the calibration's LiDAR/body -> camera rotation (RSRD): the car's up axis for
    #: the geometry's car-plane prior; None (a camera file): the car is level
    R_l2c: np.ndarray | None = None
    #: the file(s) this camera was read from, for messages
    source: str | None = field(default=None, compare=False)

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "width": self.width, "height": self.height,
                "pitch_deg": float(np.rad2deg(self.pitch)), "roll_deg": float(np.rad2deg(self.roll)),
                "camera_height": self.camera_height, "baseline": self.baseline}


def _number(d: dict, key: str, path, default=None, limit: str | V.Range | None = None,
            integer: bool = False) -> float:
    """``d[key]``, finite and within ``limit`` (a ``validate.LIMITS`` name or a Range)."""
    if key not in d:
        if default is not None:
            return default
        raise CameraFileError(f"{path}: missing '{key}'")
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise CameraFileError(f"{path}: '{key}' must be a number, got {V.describe(v)}")
    return V.number(v, key, path, limit, integer=integer, error=CameraFileError)


#: The keys a camera file may hold (any other is refused, with the nearest of these suggested).
CAMERA_KEYS = ("width", "height", "K", "fx", "fy", "cx", "cy", "camera_height", "pitch_deg", "roll_deg", "baseline")
#: The keys of a ``--ins`` record file: the attitude, and the rest of an RSRD index record.
INS_FILE_KEYS = tuple(V.RECORD_FIELDS)


def read_small_file(path: str | Path, what: str, error=CameraFileError, fmt: str | None = None):
    """The parsed content of a small YAML/JSON file a user writes (``fmt`` "json" or "yaml";
    by default from the suffix: .json is JSON, anything else YAML): refused when missing, too
    large, not text, not valid or holding a key twice; every message names the file."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} not found")
    size = path.stat().st_size
    if size > V.MAX_SMALL_FILE:
        raise error(f"{path}: {size} bytes, too large for {what} (at most {V.MAX_SMALL_FILE} bytes)")
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as e:
        raise error(f"{path}: not a readable text file ({type(e).__name__}); expected {what} as UTF-8 "
                    "YAML or JSON") from None
    fmt = fmt or ("json" if path.suffix.lower() == ".json" else "yaml")
    if fmt == "json":
        return V.load_json_text(text, path, error=error)
    return V.load_yaml_text(text, path, error=error)


def load_camera_file(path: str | Path) -> CameraSpec:
    """Read a YAML/JSON camera file (see the module docstring). Unknown and duplicate keys
    are refused (a misspelt ``camera_heigth`` would otherwise leave 1.1 m in use), as are K
    together with fx/fy/cx/cy, and a K with skew (``validate.intrinsics``)."""
    path = Path(path)
    d = read_small_file(path, "camera file")
    if not isinstance(d, dict):
        raise CameraFileError(f"{path}: expected a mapping of camera parameters, got {V.describe(d)}")
    V.known_keys(d, CAMERA_KEYS, path, error=CameraFileError)
    width = _number(d, "width", path, limit="image_side_px", integer=True)
    height = _number(d, "height", path, limit="image_side_px", integer=True)
    if "K" in d:
        if V.numbers_of(d["K"], 9) is None:
            raise CameraFileError(f"{path}: 'K' must be a 3x3 matrix of numbers, got {V.describe(d['K'])}")
        K = V.matrix(d["K"], (3, 3), "K", path, error=CameraFileError)
        # fx, fy, cx, cy beside K must say the same (one of them would otherwise be ignored)
        for key, (r, c) in (("fx", (0, 0)), ("fy", (1, 1)), ("cx", (0, 2)), ("cy", (1, 2))):
            if key in d:
                v = _number(d, key, path)
                if abs(v - K[r, c]) > 1e-6 * max(1.0, abs(K[r, c])):
                    raise CameraFileError(f"{path}: '{key}' = {V.describe(v)} but K[{r}][{c}] = "
                                          f"{V.describe(float(K[r, c]))}; give the intrinsics once (K, or fx, fy, "
                                          "cx, cy), or the same values in both")
    else:
        fx = _number(d, "fx", path, limit="focal_px")
        K = np.array([[fx, 0.0, _number(d, "cx", path)], [0.0, _number(d, "fy", path, default=fx), _number(d, "cy", path)],
                      [0.0, 0.0, 1.0]])
    K = V.intrinsics(K, path, size=(width, height), error=CameraFileError)
    pitch = np.deg2rad(_number(d, "pitch_deg", path, limit="camera_pitch_deg"))
    roll = np.deg2rad(_number(d, "roll_deg", path, default=0.0, limit="camera_roll_deg"))
    cam_h = _number(d, "camera_height", path, default=REF_PLANE_Y, limit="camera_height_m")
    baseline = _number(d, "baseline", path, limit="baseline_m") if d.get("baseline") is not None else None
    return CameraSpec(K, width, height, float(pitch), float(roll), cam_h, baseline, source=str(path))


def load_ins_record(path: str | Path) -> dict:
    """A frame's INS record from a JSON file (``--ins``): yaw, pitch and roll in degrees,
    finite and within ``validate.LIMITS``; the other keys of an RSRD record may be there too
    (checked the same way), any other key or a key given twice is refused."""
    path = Path(path)
    record = read_small_file(path, "INS record", fmt="json")
    if not isinstance(record, dict):
        raise CameraFileError(f"{path}: INS record is {V.describe(record)}, expected a JSON object with keys "
                              f"{list(V.ATTITUDE_KEYS)}")
    V.known_keys(record, INS_FILE_KEYS, f"{path}: INS record", error=CameraFileError)
    keys = V.ATTITUDE_KEYS + tuple(k for k in INS_FILE_KEYS if k in record and k not in V.ATTITUDE_KEYS)
    return V.ins_record(record, f"{path}: INS record", keys=keys, error=CameraFileError)


def camera_mount(pitch: float, roll: float) -> np.ndarray:
    """R_l2c of a camera pitched ``pitch`` down and rolled ``roll`` (rad) on a vehicle whose
    INS frame is x right, y forward, z up (RSRD's): the rotation for which
    ``frames.camera_pitch_roll(R, I)`` is (pitch, roll) on a level vehicle."""
    return rot_x(pitch + HALF_PI) @ rot_y(roll)


def camera_from_rsrd(calib_path: str | Path, record: dict) -> CameraSpec:
    """The camera of one RSRD frame: calibration pickle + INS record (dict)."""
    cal = load_calibration(Path(calib_path))
    record = V.ins_record(record, "INS record", keys=V.ATTITUDE_KEYS, error=CameraFileError)
    pitch, roll, _, _ = ins_pose(record, cal.R)
    V.camera_attitude(pitch, roll, f"{calib_path} with the INS record", error=CameraFileError)
    return CameraSpec(cal.K, cal.width, cal.height, pitch, roll, REF_PLANE_Y, cal.baseline_m, R_l2c=cal.R,
                      source=str(calib_path))


@dataclass
class PreparedView:
    """How a user image was brought to the network's framing."""

    scale: float  # resize factor to 960 px width
    top: int  # first row kept (after scaling)
    K: np.ndarray  # intrinsics of the 960 x 528 crop
    note: str  # what was done, for the user


def plan_view(spec: CameraSpec, image_size: tuple[int, int], rows: int = RSRD_CROP_ROWS) -> PreparedView:
    """Scale the image to 960 px width and choose the 528-row band that holds the ROI.

    RSRD frames (960 x 540) keep their top 528 rows, as in training. Another size is
    scaled (K with it); if it is taller than 528 rows after scaling, the band is
    centred on the projected ROI (cy shifted accordingly). Raises when the camera
    file does not match the image or the image is too short to hold the band.
    """
    w, h = image_size
    if (w, h) != (spec.width, spec.height):
        of = f" (camera {spec.source})" if spec.source else ""
        raise CameraFileError(f"the camera is for {spec.width}x{spec.height} images but the image is {w}x{h}{of}; "
                              "give the camera of this image (or scale K to it)")
    s = NETWORK_WIDTH / w
    hs = int(round(h * s))
    if hs < rows:
        raise CameraFileError(f"the image is {w}x{h}: scaled to {NETWORK_WIDTH} px wide it has {hs} rows, fewer "
                              f"than the {rows} the network needs (aspect ratio wider than {NETWORK_WIDTH}:{rows})")
    K = scale_intrinsics(spec.K, s)
    top = 0
    if (w, h) != (RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT):
        cam = StereoCamera(K, vert2cam(spec.pitch, spec.roll), 0.0, NETWORK_WIDTH, hs)
        x, z = GEOMETRY_GRID.centres()
        # The ROI scaled with the camera height projects where the 1.1 m ROI does (see infer.reconstruct).
        uv, _ = cam.project_vertical(np.stack([x, np.full_like(x, REF_PLANE_Y), z], -1))
        centre = 0.5 * (np.nanmin(uv[..., 1]) + np.nanmax(uv[..., 1]))
        top = int(np.clip(round(centre - rows / 2), 0, hs - rows))
    K = K.copy()
    K[1, 2] -= top
    note = "RSRD framing: top 528 rows kept"
    if (w, h) != (RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT):
        note = (f"image {w}x{h} scaled by {s:.4f} to {NETWORK_WIDTH}x{hs}, rows {top}..{top + rows - 1} kept "
                "(the band centred on the road region); K scaled and cy shifted to match")
    return PreparedView(s, top, K, note)

"""One validation layer for everything bevgs reads from outside.

RSRD and users' own data arrive as pickles, point clouds, images, calibration and
camera files. Every value taken from them passes through a check here before it is
used: numbers must be finite and within the physical ranges of ``LIMITS`` (the one
place they are declared), matrices must have their shape (a rotation must be a
proper one), headers must agree with the data they describe. A failed check raises
an ``InputError`` whose message names the file, the field, the value and what was
expected; a value is described by type and size (``describe``), never by a repr
that could be gigabytes long.

The ranges are generous but finite: they hold every real rig and every frame of
``bevgs synth`` (camera pitch 14-24 deg, INS pitch a few degrees), and refuse
values no camera or car produces (a NaN pitch, a 70 deg INS pitch, a reflection
as calibration R), which would otherwise give an empty or all-NaN map and a run
that "succeeds".
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np


class InputError(ValueError):
    """Bad input from outside (a file, a record, an option); the message says what and why.

    The readers' own errors (``DatasetError``, ``CameraFileError``, ``ModelFileError``,
    ``UnsafePickleError``, ``data.pcd.PCDError``) are InputErrors; the command line prints them
    without a traceback and exits with status 2.
    """


@dataclass(frozen=True)
class Range:
    """An open or closed interval of plausible values, with its unit and meaning."""

    lo: float
    hi: float
    unit: str = ""
    what: str = ""
    open_lo: bool = False  # lo itself is refused (e.g. a focal length of 0)

    def contains(self, v: float) -> bool:
        return (self.lo < v if self.open_lo else self.lo <= v) and v <= self.hi

    def text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"a finite number in {'(' if self.open_lo else '['}{self.lo:g}, {self.hi:g}]{unit}" + \
            (f" ({self.what})" if self.what else "")


#: Every physical range a value read from outside must lie in, in one place.
LIMITS = {
    # cameras (camera files, calibration pickles)
    "focal_px": Range(50.0, 20000.0, "px", "fx, fy of the image the intrinsics refer to"),
    "image_side_px": Range(16, 20000, "px", "image width or height"),
    "camera_pitch_deg": Range(-10.0, 60.0, "deg", "downward tilt of the optical axis", open_lo=True),
    "camera_roll_deg": Range(-15.0, 15.0, "deg", "rotation about the optical axis"),
    "camera_height_m": Range(0.3, 3.0, "m", "camera above the road"),
    "baseline_m": Range(0.01, 2.0, "m", "stereo baseline"),
    "baseline_mm": Range(10.0, 2000.0, "mm", "stereo baseline B of an RSRD calibration"),
    "lidar_offset_m": Range(-10.0, 10.0, "m", "each component of T, LiDAR -> camera"),
    # INS records (RSRD index pickles, --ins)
    "ins_pitch_deg": Range(-30.0, 30.0, "deg", "INS pitch of a car on a road"),
    "ins_roll_deg": Range(-30.0, 30.0, "deg", "INS roll of a car on a road"),
    "ins_yaw_deg": Range(-720.0, 720.0, "deg", "INS heading"),
    "lon_deg": Range(-180.0, 180.0, "deg", "longitude"),
    "lat_deg": Range(-90.0, 90.0, "deg", "latitude"),
    "alt_mm": Range(-1e6, 1e7, "mm", "altitude"),
    "velocity_mm_s": Range(-1e5, 1e5, "mm/s", "velocity component (100 m/s at most)"),
    # point clouds and ground truth
    "point_m": Range(-1000.0, 1000.0, "m", "LiDAR point coordinate"),
    "elevation_cm": Range(-100.0, 100.0, "cm", "ground-truth elevation of a valid cell"),
}

#: Longest string field of an INS record (time, path).
MAX_RECORD_STRING = 512
#: Image modes read as 8-bit colour (``convert("RGB")`` keeps their values).
EIGHT_BIT_MODES = {"RGB", "RGBA", "RGBX", "L", "LA", "P", "PA", "CMYK", "YCbCr", "LAB", "HSV"}
#: Largest camera file / INS record file read (bytes).
MAX_SMALL_FILE = 1 << 20
#: Largest skew K[0][1] accepted, relative to fx (and then taken as 0): under 1e-3 px across any image.
MAX_SKEW = 1e-6
#: Largest image read (pixels, from its header, before it is decoded): an 8K frame has 33M.
MAX_IMAGE_PIXELS = 40_000_000
#: Largest memory an image's decoding may take (bytes: the decoded image and its RGB copy).
MAX_IMAGE_BYTES = 320 << 20


# ------------------------------------------------------------------ describing values


def describe(value) -> str:
    """A short description of ``value``: numbers as they are, everything else by type
    and size (a string by its first characters). Never longer than ~80 characters."""
    if isinstance(value, bool) or value is None:
        return repr(value)
    if isinstance(value, numbers.Number) and not isinstance(value, np.ndarray):
        try:
            return repr(float(value)) if not isinstance(value, numbers.Integral) else _short_int(int(value))
        except (TypeError, ValueError, OverflowError):
            return type(value).__name__
    if isinstance(value, str):
        return repr(value) if len(value) <= 40 else f"str of {len(value)} characters ({value[:24]!r}...)"
    if isinstance(value, (bytes, bytearray, memoryview)):
        return f"{type(value).__name__} of {len(value)} bytes"
    if isinstance(value, np.ndarray):
        return f"array {value.dtype} {tuple(value.shape)}"
    if isinstance(value, (list, tuple, dict, set, frozenset)):
        return f"{type(value).__name__} of {len(value)} items"
    return type(value).__name__


def _short_int(v: int) -> str:
    s = str(v) if abs(v) < 10 ** 30 else f"an integer of {v.bit_length()} bits"
    return s


def fail(source, field: str | None, value, expected: str, problem: str = "") -> InputError:
    """The InputError "<source>: '<field>' = <value> <problem>: expected <expected>"."""
    where = f"{source}: " if source else ""
    what = f"'{field}' = {describe(value)}" if field else describe(value)
    return InputError(f"{where}{what}{' ' + problem if problem else ''}: expected {expected}")


# ------------------------------------------------------------------ numbers and matrices


def number(value, field: str, source, limit: str | Range | None = None, integer: bool = False,
           error=InputError) -> float:
    """``value`` as a float (an int with ``integer``), finite and within ``LIMITS[limit]``."""
    rng = LIMITS[limit] if isinstance(limit, str) else limit
    expected = rng.text() if rng else "a finite number"
    if integer:
        expected = expected.replace("a finite number", "a whole number")
    if isinstance(value, bool) or not isinstance(value, (numbers.Real, np.ndarray)):
        raise error(str(fail(source, field, value, expected)))
    if isinstance(value, np.ndarray):
        if value.shape != () and value.size != 1:
            raise error(str(fail(source, field, value, expected)))
        value = value.reshape(()).item()
        if isinstance(value, bool):
            raise error(str(fail(source, field, value, expected)))
    try:
        v = float(value)
    except (TypeError, ValueError, OverflowError):
        raise error(str(fail(source, field, value, expected))) from None
    problem = ("is not finite" if not math.isfinite(v) else
               "is outside the plausible range" if rng is not None and not rng.contains(v) else
               "is not a whole number" if integer and v != round(v) else "")
    if problem:
        raise error(str(fail(source, field, value, expected, problem)))
    return int(round(v)) if integer else v


def matrix(value, shape: tuple[int, ...], field: str, source, error=InputError) -> np.ndarray:
    """``value`` (nested lists or an array) as a finite float64 array of ``shape``.

    The structure is checked before it is converted, so a huge or deeply nested value
    is refused without being expanded."""
    expected = "a finite number" if shape == (1,) else f"a finite {'x'.join(map(str, shape))} matrix of numbers"
    if isinstance(value, np.ndarray):
        if value.size != math.prod(shape) or value.dtype.kind not in "biuf":
            raise error(str(fail(source, field, value, expected)))
        arr = value.astype(np.float64).reshape(shape)
    else:
        flat = numbers_of(value, math.prod(shape))
        if flat is None:
            raise error(str(fail(source, field, value, expected)))
        arr = np.array(flat, dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise error(f"{source}: '{field}' holds non-finite values (NaN or inf): expected {expected}")
    return arr


def numbers_of(value, n: int) -> list | None:
    """The numbers of a nested list/tuple holding exactly ``n`` of them (at most 3 levels),
    else None. Stops as soon as the count is exceeded."""
    out = []
    stack = [(value, 0)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (list, tuple)):
            if depth >= 3 or len(v) > n:
                return None
            stack.extend((x, depth + 1) for x in reversed(v))
        elif isinstance(v, numbers.Real) and not isinstance(v, bool):
            out.append(v)
            if len(out) > n:
                return None
        elif isinstance(v, np.ndarray) and v.size == 1 and v.dtype.kind in "iuf":
            out.append(v.item())
        else:
            return None
    if len(out) != n:
        return None
    try:
        return [float(x) for x in out]
    except (OverflowError, TypeError, ValueError):
        return None


def intrinsics(K: np.ndarray, source, field: str = "K", size: tuple[int, int] | None = None,
               error=InputError) -> np.ndarray:
    """Check a pinhole K [3, 3]: focal lengths in ``LIMITS['focal_px']``, K[1][0] = 0, last row
    (0, 0, 1), no skew (K[0][1] = 0: the projection code assumes none; one below ``MAX_SKEW``
    fx is set to 0), the principal point inside the image of ``size`` = (width, height) when
    given. Returns K (a copy where a negligible skew was set to 0). The error names the entry."""
    expected = "a pinhole intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"
    for (r, c), want in (((1, 0), 0.0), ((2, 0), 0.0), ((2, 1), 0.0), ((2, 2), 1.0)):
        if abs(K[r, c] - want) > 1e-9:
            raise error(f"{source}: '{field}[{r}][{c}]' = {describe(float(K[r, c]))}: expected {want:g} "
                        f"({expected}), got {np.round(K, 4).tolist()}")
    number(K[0, 0], f"{field} fx", source, "focal_px", error=error)
    number(K[1, 1], f"{field} fy", source, "focal_px", error=error)
    skew = float(K[0, 1])
    if abs(skew) > MAX_SKEW * abs(K[0, 0]):
        raise error(f"{source}: '{field}[0][1]' (the skew) = {describe(skew)}: expected 0 ({expected}); bevgs "
                    "projects with zero skew (the images of RSRD and of rectified cameras have none), so a "
                    "skewed camera is refused rather than misread; rectify the images or give a K without skew")
    if skew != 0.0:  # below MAX_SKEW * fx: under a thousandth of a pixel anywhere in the image
        K = K.copy()
        K[0, 1] = 0.0
    if size is not None:
        w, h = size
        number(K[0, 2], f"{field} cx", source, Range(0.0, float(w), "px", "inside the image width"), error=error)
        number(K[1, 2], f"{field} cy", source, Range(0.0, float(h), "px", "inside the image height"), error=error)
    return K


def rotation(R: np.ndarray, source, field: str = "R", error=InputError) -> np.ndarray:
    """Check R [3, 3] is a proper rotation: orthonormal and det +1 (not a reflection)."""
    with np.errstate(all="ignore"):  # a huge entry overflows: err is then inf or nan, refused below
        err = float(np.abs(R @ R.T - np.eye(3)).max())
    if not err <= 1e-4:
        raise error(f"{source}: '{field}' is not a rotation matrix (R R^T differs from I by {err:.3g}; "
                    "expected an orthonormal 3x3 matrix)")
    det = float(np.linalg.det(R))
    if det < 0:
        raise error(f"{source}: '{field}' is a reflection (det {det:.4f}), expected a proper rotation (det +1); "
                    "an axis of the calibration is flipped")
    return R


# ------------------------------------------------------------------ small files a user writes


def suggestion(key, known) -> str:
    """" (did you mean 'x'?)" for the known name nearest ``key``, or ""."""
    import difflib

    near = difflib.get_close_matches(str(key), [str(k) for k in known], n=1, cutoff=0.6)
    return f" (did you mean '{near[0]}'?)" if near else ""


def known_keys(d: dict, known, source, what: str = "key", error=InputError) -> dict:
    """Refuse keys of ``d`` that are not in ``known`` (a typo must not be dropped silently),
    suggesting the nearest known one; every key must be a string."""
    for k in d:
        if not isinstance(k, str):
            raise error(f"{source}: {what} {describe(k)} is not a name; expected one of {sorted(known)}")
    unknown = [k for k in d if k not in known]
    if unknown:
        k = unknown[0]
        more = f" (and {len(unknown) - 1} more: {[describe(u) for u in unknown[1:4]]})" if len(unknown) > 1 else ""
        raise error(f"{source}: unknown {what} {describe(k)}{suggestion(k, known)}{more}; expected keys "
                    f"{sorted(known)}")
    return d


def _json_pairs(source, error):
    def hook(pairs):
        out = {}
        for k, v in pairs:
            if k in out:
                raise error(f"{source}: duplicate key {describe(k)} in a JSON object; each key may appear once "
                            "(the file would otherwise mean its last value silently)")
            out[k] = v
        return out
    return hook


def load_json_text(text: str, source, error=InputError):
    """JSON ``text`` of the file ``source``, refusing duplicate keys; a syntax error is one
    line, ``file:line:col: problem``."""
    import json

    try:
        return json.loads(text, object_pairs_hook=_json_pairs(source, error))
    except json.JSONDecodeError as e:
        raise error(f"{source}:{e.lineno}:{e.colno}: not valid JSON: {e.msg}") from None
    except RecursionError:
        raise error(f"{source}: not valid JSON: nested too deeply") from None
    except ValueError as e:  # a number too long to convert, an unpaired surrogate
        if isinstance(e, InputError):
            raise
        raise error(f"{source}: not valid JSON: {str(e)[:200]}") from None


def _strict_yaml_loader():
    import yaml

    class StrictLoader(yaml.SafeLoader):
        """The safe loader, refusing a key that appears twice in one mapping."""

        def construct_mapping(self, node, deep=False):
            if isinstance(node, yaml.MappingNode):
                seen = {}
                for key_node, _ in node.value:
                    if key_node.tag == "tag:yaml.org,2002:merge":
                        continue
                    key = self.construct_object(key_node, deep=True)
                    try:
                        hash(key)
                    except TypeError:
                        raise yaml.constructor.ConstructorError(
                            None, None, f"a {type(key).__name__} as a key (expected a name)",
                            key_node.start_mark) from None
                    if key in seen:
                        first = seen[key]
                        raise yaml.constructor.ConstructorError(
                            None, None, f"duplicate key {describe(key)} (first at line {first.line + 1}); each key "
                            "may appear once (the file would otherwise mean its last value silently)",
                            key_node.start_mark)
                    seen[key] = key_node.start_mark
            return super().construct_mapping(node, deep=deep)

    return StrictLoader


def load_yaml_text(text: str, source, error=InputError):
    """YAML ``text`` of the file ``source`` (the safe loader: plain data only), refusing
    duplicate keys; an error is one line, ``file:line:col: problem``."""
    import yaml

    try:
        return yaml.load(text, Loader=_strict_yaml_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else str(source)
        problem = " ".join(str(e.problem or e.context or "invalid YAML").split())
        context = f" ({' '.join(str(e.context).split())})" if e.context and e.problem else ""
        raise error(f"{where}: not valid YAML: {problem}{context}"[:400]) from None
    except yaml.YAMLError as e:  # a reader error: a character YAML does not allow
        raise error(f"{source}: not valid YAML: {' '.join(str(e).split())[:300]}") from None
    except RecursionError:
        raise error(f"{source}: not valid YAML: nested too deeply") from None
    except (ValueError, TypeError, OverflowError) as e:  # a constructor's own error (a date out of range)
        raise error(f"{source}: not valid YAML: {' '.join(str(e).split())[:200]}") from None


# ------------------------------------------------------------------ records


#: INS record keys: (type, range name or None).
RECORD_FIELDS = {"time": (str, None), "lon": (float, "lon_deg"), "lat": (float, "lat_deg"),
                 "alt": (float, "alt_mm"), "vel_e": (float, "velocity_mm_s"), "vel_n": (float, "velocity_mm_s"),
                 "yaw": (float, "ins_yaw_deg"), "roll": (float, "ins_roll_deg"), "pitch": (float, "ins_pitch_deg"),
                 "path": (str, None)}
#: What reconstruct's ``--ins`` record needs (the attitude).
ATTITUDE_KEYS = ("yaw", "pitch", "roll")


def ins_record(rec, source, keys=tuple(RECORD_FIELDS), error=InputError) -> dict:
    """Check one INS record (a dict) for ``keys``: strings are short strings, numbers are
    finite and within their ``LIMITS`` range. Returns the record with numbers as floats."""
    if not isinstance(rec, dict):
        raise error(f"{source}: {describe(rec)}, expected a dict (an INS record)")
    out = dict(rec)
    for key in keys:
        typ, limit = RECORD_FIELDS[key]
        if key not in rec:
            raise error(f"{source} is missing key '{key}'; expected keys {sorted(keys)}")
        v = rec[key]
        if typ is str:
            if not isinstance(v, str):
                raise error(f"{source} key '{key}' is {describe(v)}, expected str")
            if len(v) > MAX_RECORD_STRING:
                raise error(str(fail(source, key, v, f"a string of at most {MAX_RECORD_STRING} characters")))
        else:
            if isinstance(v, bool) or not isinstance(v, numbers.Real):
                raise error(f"{source} key '{key}' is {type(v).__name__} ({describe(v)}), expected a number "
                            f"({LIMITS[limit].text()})")
            out[key] = number(v, key, source, limit, error=error)
    return out


def camera_attitude(pitch_rad: float, roll_rad: float, source, error=InputError) -> None:
    """The camera pitch and roll a calibration and an INS record give must be a camera's."""
    number(float(np.rad2deg(pitch_rad)), "camera pitch (from R and the INS record)", source, "camera_pitch_deg",
           error=error)
    number(float(np.rad2deg(roll_rad)), "camera roll (from R and the INS record)", source, "camera_roll_deg",
           error=error)


# ------------------------------------------------------------------ images

#: Bytes per pixel of the decoded image, by mode (what ``im.load()`` allocates).
MODE_BYTES = {"1": 1, "L": 1, "P": 1, "LA": 2, "PA": 2, "La": 2, "RGB": 3, "YCbCr": 3, "LAB": 3, "HSV": 3,
              "RGBA": 4, "RGBa": 4, "RGBX": 4, "CMYK": 4, "I": 4, "F": 4, "I;16": 2, "I;16B": 2, "I;16L": 2,
              "I;16N": 2}
#: EXIF orientation -> what ``PIL.ImageOps.exif_transpose`` does to show the image upright.
EXIF_ORIENTATIONS = {1: "none (upright)", 2: "mirrored left-right", 3: "rotated 180", 4: "mirrored top-bottom",
                     5: "transposed (mirrored left-right, then rotated 90 counter-clockwise)",
                     6: "rotated 270 (90 clockwise)",
                     7: "transversed (mirrored left-right, then rotated 90 clockwise)",
                     8: "rotated 90 (90 counter-clockwise)"}
EXIF_ORIENTATION_TAG = 0x0112


def exif_orientation(im) -> int:
    """The EXIF orientation tag of ``im`` (1, upright, when there is none or it is not 1-8)."""
    try:
        v = im.getexif().get(EXIF_ORIENTATION_TAG, 1)
    except Exception:  # a corrupt EXIF block: taken as none (the pixels are what they are)
        return 1
    return v if isinstance(v, int) and v in EXIF_ORIENTATIONS else 1


def check_image_header(im, path, error=InputError, max_pixels: int = MAX_IMAGE_PIXELS,
                       max_bytes: int = MAX_IMAGE_BYTES) -> tuple[int, int]:
    """Check an opened, not yet decoded image (``Image.open`` reads the header only) before
    anything decodes it: its size and what decoding and an RGB copy would allocate are
    within the limits, and its mode is 8-bit colour (``image_mode``). Returns (width,
    height) as the image is shown: after its EXIF orientation (swapped for 5-8).

    Call it on every image read from outside before ``im.load()``, ``convert`` or
    ``exif_transpose``: a 20 KB palette PNG can announce 16000 x 16000 pixels."""
    w, h = im.size
    side = LIMITS["image_side_px"]
    if not (side.lo <= w <= side.hi and side.lo <= h <= side.hi):
        raise error(f"{path}: the image header says {w}x{h} pixels; expected each side in [{side.lo:g}, "
                    f"{side.hi:g}] px")
    need = w * h * (MODE_BYTES.get(im.mode, 4) + 3)  # the decoded image and its RGB copy
    if w * h > max_pixels or need > max_bytes:
        raise error(f"{path}: the image header says {w}x{h} pixels ({w * h / 1e6:.1f} MP, mode {im.mode}); "
                    f"decoding it would take {need / 2 ** 20:.0f} MiB, more than bevgs reads "
                    f"({max_pixels / 1e6:.0f} MP, {max_bytes >> 20} MiB); scale the image down first")
    image_mode(im, path, error=error)
    return (h, w) if exif_orientation(im) in (5, 6, 7, 8) else (w, h)


def read_rgb_image(path, error=InputError):
    """(the image at ``path`` as 8-bit RGB, shown upright, {"exif_orientation": n, "applied": what
    was done}): the header checked before decoding (``check_image_header``), the EXIF
    orientation applied as image viewers do (a phone photo stored sideways is read upright).
    Any decoding failure is an ``error`` naming the file."""
    from pathlib import Path

    from PIL import Image, ImageOps

    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: image not found")
    try:
        try:
            opened = Image.open(path)
        except Image.DecompressionBombError as e:  # PIL's own refusal, from the header too (over 179 MP)
            import re

            n = re.search(r"\((\d+) pixels\)", str(e))
            raise error(f"{path}: the image header announces {n.group(1) if n else 'too many'} pixels, more than "
                        f"bevgs reads ({MAX_IMAGE_PIXELS / 1e6:.0f} MP); scale the image down first") from None
        with opened as im:
            check_image_header(im, path, error=error)
            orientation = exif_orientation(im)
            im.load()
            shown = ImageOps.exif_transpose(im) if orientation != 1 else im
            rgb = shown.convert("RGB")
    except InputError:
        raise
    except Exception as e:  # PIL's UnidentifiedImageError, a truncated file, a decoder's error
        raise error(f"{path}: unreadable image ({type(e).__name__}: {str(e)[:200]})") from None
    return rgb, {"exif_orientation": orientation, "applied": "none" if orientation == 1 else
                 EXIF_ORIENTATIONS[orientation]}


def image_mode(im, path, error=InputError) -> None:
    """Refuse images that ``convert("RGB")`` would clip or misread (16-bit, float, 1-bit)."""
    if im.mode not in EIGHT_BIT_MODES:
        depth = {"I;16": "16-bit", "I;16B": "16-bit", "I;16L": "16-bit", "I;16N": "16-bit", "I": "32-bit integer",
                 "F": "32-bit float", "1": "1-bit"}.get(im.mode, f"mode {im.mode!r}")
        raise error(f"{path}: a {depth} image (mode {im.mode!r}); expected an 8-bit colour image (RGB JPEG or PNG)"
                    "; convert it to 8 bits per channel first")

"""Point Cloud Data (PCD) files: ASCII and binary, read and written (x, y, z only).

``read_pcd`` checks the header (``pcd_header``: one SIZE, TYPE and COUNT per
field, POINTS agreeing with WIDTH x HEIGHT) and that the data holds exactly the
points the header announces, neither fewer nor more; points that are not finite
(LiDARs write NaN for no return) or absurdly far are dropped, and a cloud with none
left is refused (``point_cloud``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..validate import LIMITS, InputError

#: Largest point count a PCD header may announce (a LiDAR frame holds ~10^5-10^6).
MAX_PCD_POINTS = 50_000_000
#: Longest PCD header read (bytes); real headers are ~200.
MAX_HEADER = 64 << 10
#: Largest PCD file read (bytes): 50 M points of x, y, z, intensity as float32.
MAX_FILE = 1 << 30


class PCDError(InputError):
    """A point cloud whose header or data cannot be used."""


#: PCD (TYPE, SIZE) pairs and their NumPy types (the PCD spec: F is 4 or 8 bytes).
PCD_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("I", 1): np.int8, ("I", 2): np.int16,
             ("I", 4): np.int32, ("I", 8): np.int64, ("U", 1): np.uint8, ("U", 2): np.uint16,
             ("U", 4): np.uint32, ("U", 8): np.uint64}


@dataclass
class PCDHeader:
    fields: list[str]
    dtype: np.dtype  # one record
    names: dict[str, str]  # x/y/z -> their column in ``dtype``
    points: int
    data: str  # "ascii" or "binary"


def pcd_header(header: dict[str, list[str]], path) -> PCDHeader:
    """Check a parsed PCD header (KEY -> values) and build the record type it describes."""
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if not header.get(key):
            raise PCDError(f"{path}: PCD header has no {key} line; expected FIELDS, SIZE, TYPE, "
                           "POINTS (or WIDTH and HEIGHT) and DATA")
    fields, sizes, types = header["FIELDS"], header["SIZE"], header["TYPE"]
    counts = header.get("COUNT") or ["1"] * len(fields)
    for key, values in (("SIZE", sizes), ("TYPE", types), ("COUNT", counts)):
        if len(values) != len(fields):
            raise PCDError(f"{path}: PCD header {key} has {len(values)} entries for {len(fields)} FIELDS "
                           f"({' '.join(fields)[:80]}); expected one per field")
    if len(set(fields)) != len(fields):
        raise PCDError(f"{path}: PCD header FIELDS repeats a name ({' '.join(fields)[:80]})")
    missing = [f for f in "xyz" if f not in fields]
    if missing:
        raise PCDError(f"{path}: PCD has fields {fields[:12]}, missing {missing}")
    cols = []
    for f, s, t, c in zip(fields, sizes, types, counts):
        size = _header_int(s, "SIZE", path, 1, 8)
        count = _header_int(c, "COUNT", path, 1, 1 << 16)
        np_type = PCD_TYPES.get((t.upper(), size))
        if np_type is None:
            raise PCDError(f"{path}: PCD field '{f}' has TYPE {t} SIZE {size}; expected F with SIZE 4 or 8, "
                           "or I/U with SIZE 1, 2, 4 or 8")
        if f in "xyz" and count != 1:
            raise PCDError(f"{path}: PCD field '{f}' has COUNT {count}, expected 1")
        cols += [(f if count == 1 else f"{f}_{i}", np_type) for i in range(count)]
    dtype = np.dtype(cols)
    width = _header_int(header["WIDTH"][0], "WIDTH", path, 0, MAX_PCD_POINTS) if header.get("WIDTH") else None
    height = _header_int(header["HEIGHT"][0], "HEIGHT", path, 0, MAX_PCD_POINTS) if header.get("HEIGHT") else None
    points = _header_int(header["POINTS"][0], "POINTS", path, 0, MAX_PCD_POINTS) if header.get("POINTS") else None
    if points is None:
        if width is None or height is None:
            raise PCDError(f"{path}: PCD header has neither POINTS nor WIDTH and HEIGHT")
        points = width * height
    elif width is not None and height is not None and width * height != points:
        raise PCDError(f"{path}: PCD header says POINTS {points} but WIDTH x HEIGHT = {width} x {height} = "
                       f"{width * height}; expected them to agree")
    if points > MAX_PCD_POINTS:
        raise PCDError(f"{path}: PCD header announces {points} points, more than the {MAX_PCD_POINTS} bevgs reads")
    data = header["DATA"][0].lower()
    if data not in ("ascii", "binary"):
        raise PCDError(f"{path}: PCD DATA '{header['DATA'][0][:40]}' is not supported (use ascii or binary)")
    return PCDHeader(list(fields), dtype, {f: f for f in "xyz"}, points, data)


def _header_int(text: str, key: str, path, lo: int, hi: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise PCDError(f"{path}: PCD header {key} is {text[:40]!r}, expected a whole number") from None
    if not lo <= v <= hi:
        raise PCDError(f"{path}: PCD header {key} is {v}, expected a whole number in [{lo}, {hi}]")
    return v


def point_cloud(points: np.ndarray, path) -> np.ndarray:
    """Keep the points with finite coordinates within ``LIMITS['point_m']`` (LiDARs write
    NaN for no return); refuse a cloud with none left."""
    rng = LIMITS["point_m"]
    keep = np.all(np.isfinite(points), axis=1) & np.all(np.abs(points) <= rng.hi, axis=1)
    if not keep.any():
        what = "the point cloud has no points" if len(points) == 0 else \
            f"none of the cloud's {len(points)} points is finite and within +-{rng.hi:g} m"
        raise PCDError(f"{path}: {what}; expected LiDAR points (x, y, z in m)")
    return points[keep]


def read_pcd(path: str | Path) -> np.ndarray:
    """Read the x, y, z fields of a PCD file -> float64 [N, 3] of its finite points.
    ASCII and binary are supported (binary_compressed is not, and says so). Raises
    PCDError (an InputError) naming the file and what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: point cloud not found")
    size = path.stat().st_size
    if size > MAX_FILE:
        raise PCDError(f"{path}: the point cloud is {size} bytes, more than the {MAX_FILE >> 20} MiB bevgs reads")
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos, MAX_HEADER)
        if end < 0:
            raise PCDError(f"{path}: PCD header ended before its DATA line (or is longer than {MAX_HEADER} bytes)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    h = pcd_header(header, path)
    dtype = h.dtype
    if h.data == "ascii":
        text = raw[pos:].decode("ascii", errors="replace")
        lines = [ln for ln in text.splitlines() if ln.strip()]
        if len(lines) != h.points:
            raise PCDError(f"{path}: header says {h.points} points, the data has {len(lines)} lines")
        try:
            table = np.loadtxt(lines, dtype=np.float64, ndmin=2) if h.points else np.zeros((0, len(dtype)))
        except ValueError as e:
            raise PCDError(f"{path}: unreadable ASCII PCD data ({str(e)[:200]})") from None
        if table.shape[1] != len(dtype):
            raise PCDError(f"{path}: ASCII PCD rows have {table.shape[1]} values, the header describes "
                           f"{len(dtype)} per point")
        cols = [dtype.names.index(h.names[f]) for f in "xyz"]
        return point_cloud(table[:, cols], path)
    need = h.points * dtype.itemsize
    have = len(raw) - pos
    if have != need:
        what = "truncated" if have < need else "longer than its header says"
        raise PCDError(f"{path}: binary PCD {what}: header says {h.points} points of {dtype.itemsize} bytes "
                       f"({need} bytes of data), the file holds {have} bytes"
                       + (f" ({have / dtype.itemsize:.0f} points)" if have > need else ""))
    rec = np.frombuffer(raw, dtype=dtype, count=h.points, offset=pos)
    return point_cloud(np.stack([rec[h.names[f]].astype(np.float64) for f in "xyz"], axis=1), path)


def write_pcd(path: str | Path, points: np.ndarray, binary: bool = True) -> None:
    """Write points [N, 3] as a float32 x y z PCD (atomically)."""
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    n = len(pts)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\n"
        f"TYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    ).encode("ascii")
    if binary:
        body = pts.tobytes()
    else:
        body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts).encode("ascii")
    atomic_write_bytes(path, header + body)

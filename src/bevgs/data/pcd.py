"""Point Cloud Data (PCD) files: ASCII and binary, read and written (x, y, z only).

``read_pcd`` checks the header (``validate.pcd_header``: one SIZE, TYPE and COUNT per
field, POINTS agreeing with WIDTH x HEIGHT) and that the data holds exactly the
points the header announces, neither fewer nor more; points that are not finite
(LiDARs write NaN for no return) or absurdly far are dropped, and a cloud with none
left is refused (``validate.point_cloud``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes
from ..validate import PCDError, pcd_header, point_cloud

#: Longest PCD header read (bytes); real headers are ~200.
MAX_HEADER = 64 << 10
#: Largest PCD file read (bytes): 50 M points of x, y, z, intensity as float32.
MAX_FILE = 1 << 30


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

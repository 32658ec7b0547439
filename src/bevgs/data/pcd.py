"""Point Cloud Data (PCD) files: ASCII and binary, read and written (x, y, z only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fileio import atomic_write_bytes

_NUMPY_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("I", 1): np.int8, ("I", 2): np.int16,
                ("I", 4): np.int32, ("I", 8): np.int64, ("U", 1): np.uint8, ("U", 2): np.uint16,
                ("U", 4): np.uint32, ("U", 8): np.uint64}


def read_pcd(path: str | Path) -> np.ndarray:
    """Read the x, y, z fields of a PCD file -> float64 [N, 3]. ASCII and binary are
    supported (binary_compressed is not, and says so)."""
    path = Path(path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{path}: PCD header ended before its DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(s) for s in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(c) for c in header.get("COUNT", ["1"] * len(fields))]
        n_points = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header["HEIGHT"][0])
        data_kind = header["DATA"][0].lower()
    except (KeyError, ValueError, IndexError) as e:
        raise ValueError(f"{path}: malformed PCD header ({e!r}); need FIELDS, SIZE, TYPE, POINTS/WIDTH, DATA") from None
    missing = [f for f in "xyz" if f not in fields]
    if missing:
        raise ValueError(f"{path}: PCD has fields {fields}, missing {missing}")
    dtype = np.dtype([(f if c == 1 else f"{f}_{i}", _NUMPY_TYPES[(t.upper(), s)])
                      for f, s, t, c in zip(fields, sizes, types, counts) for i in range(c)])
    names = [f if c == 1 else f"{f}_0" for f, c in zip(fields, counts)]
    if data_kind == "ascii":
        text = raw[pos:].decode("ascii", errors="replace")
        try:
            table = np.loadtxt(text.splitlines(), dtype=np.float64, ndmin=2) if n_points else np.zeros((0, len(dtype)))
        except ValueError as e:
            raise ValueError(f"{path}: unreadable ASCII PCD data ({e})") from None
        if table.shape[0] != n_points:
            raise ValueError(f"{path}: header says {n_points} points, data has {table.shape[0]}")
        cols = [dtype.names.index(names[fields.index(f)]) for f in "xyz"]
        return table[:, cols]
    if data_kind == "binary":
        need = n_points * dtype.itemsize
        if len(raw) - pos < need:
            raise ValueError(f"{path}: binary PCD truncated: need {need} bytes of data, found {len(raw) - pos}")
        rec = np.frombuffer(raw, dtype=dtype, count=n_points, offset=pos)
        return np.stack([rec[names[fields.index(f)]].astype(np.float64) for f in "xyz"], axis=1)
    raise ValueError(f"{path}: PCD DATA '{data_kind}' is not supported (use ascii or binary)")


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

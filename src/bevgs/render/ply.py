"""PLY export/import in the standard 3DGS layout, so any 3DGS viewer opens bevgs output.

One ``vertex`` element, binary little-endian float32 properties in this order:
``x y z``, ``f_dc_0..2`` (SH degree 0, RGB), ``f_rest_*`` (the higher SH coefficients,
channel-major: all of R, then G, then B), ``opacity`` (logit), ``scale_0..2`` (log),
``rot_0..3`` (quaternion wxyz). This is the layout of the original 3DGS code and of
gsplat's exporter (without the unused normals).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from plyfile import PlyData, PlyElement

from ..fileio import atomic_open
from ..validate import InputError
from .gaussians import GridGaussians

#: Opacities are clamped to [eps, 1 - eps] before the logit, so 1.0 stays finite.
OPACITY_EPS = 1e-6
#: Most vertices a PLY header may announce (a bevgs map of 60M cells has one Gaussian per cell).
MAX_PLY_VERTICES = 100_000_000
#: Longest PLY header read (bytes).
MAX_PLY_HEADER = 1 << 16
#: Bytes of each PLY scalar type.
PLY_TYPE_BYTES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
                  "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}
#: The vertex properties of a 3DGS PLY (f_rest_* optional, a multiple of 3).
GS_PROPERTIES = ("x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1", "scale_2",
                 "rot_0", "rot_1", "rot_2", "rot_3")


class PLYError(InputError):
    """A PLY file that is not a readable 3DGS PLY; the message names the file and what is wrong."""


def save_ply(path: str | Path, gaussians: GridGaussians) -> None:
    """Write unbatched Gaussians (means [N, 3], ...) as a 3DGS PLY (atomically)."""
    g = gaussians.detach().to("cpu", torch.float64)
    if g.means.dim() != 2:
        raise ValueError(f"save_ply takes one scene (means [N, 3]); got {tuple(g.means.shape)}; "
                         "index the batch first")
    n, k = g.sh.shape[0], g.sh.shape[1]
    dc = g.sh[:, 0, :].numpy()
    rest = g.sh[:, 1:, :].transpose(1, 2).reshape(n, 3 * (k - 1)).numpy()  # channel-major
    op = g.opacities.numpy().clip(OPACITY_EPS, 1 - OPACITY_EPS)
    columns = ([("x", g.means[:, 0]), ("y", g.means[:, 1]), ("z", g.means[:, 2])]
               + [(f"f_dc_{i}", dc[:, i]) for i in range(3)]
               + [(f"f_rest_{i}", rest[:, i]) for i in range(rest.shape[1])]
               + [("opacity", np.log(op) - np.log1p(-op))]
               + [(f"scale_{i}", np.log(g.scales[:, i].numpy())) for i in range(3)]
               + [(f"rot_{i}", g.quats[:, i]) for i in range(4)])
    data = np.empty(n, dtype=[(name, "<f4") for name, _ in columns])
    for name, values in columns:
        data[name] = np.asarray(values, dtype=np.float64)
    ply = PlyData([PlyElement.describe(data, "vertex")], text=False, byte_order="<")
    with atomic_open(path, "wb") as f:
        ply.write(f)


def check_ply_header(path: Path) -> dict[str, int]:
    """Read and check a PLY header before anything is allocated: the magic, a known format,
    element counts within ``MAX_PLY_VERTICES`` and known property types, and a file large
    enough to hold what the header announces (a 1 KB file claiming 2e9 vertices is refused
    here). Returns {element: count}."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(MAX_PLY_HEADER)
    if not head.startswith(b"ply"):
        raise PLYError(f"{path}: not a PLY file (it does not start with 'ply'); expected a 3DGS .ply")
    end = head.find(b"end_header")
    if end < 0:
        raise PLYError(f"{path}: no 'end_header' in its first {MAX_PLY_HEADER} bytes; not a readable PLY header")
    nl = head.find(b"\n", end)
    body_start = (nl + 1) if nl >= 0 else len(head)
    try:
        lines = head[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise PLYError(f"{path}: its PLY header is not ASCII text") from None
    fmt, elements, current = None, [], None
    for no, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PLYError(f"{path}: PLY header line {no}: format {fmt[:40]!r}; expected ascii, "
                               "binary_little_endian or binary_big_endian")
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise PLYError(f"{path}: PLY header line {no}: {line[:60]!r}; expected 'element NAME COUNT'")
            count = int(words[2])
            if count > MAX_PLY_VERTICES:
                raise PLYError(f"{path}: the PLY header announces {count} {words[1][:40]} elements, more than the "
                               f"{MAX_PLY_VERTICES} bevgs reads")
            current = {"name": words[1], "count": count, "bytes": 0, "props": 0}
            elements.append(current)
        elif words[0] == "property":
            if current is None:
                raise PLYError(f"{path}: PLY header line {no}: a property before any element")
            if len(words) == 3 and words[1] in PLY_TYPE_BYTES:
                current["bytes"] += PLY_TYPE_BYTES[words[1]]
            elif len(words) == 5 and words[1] == "list" and words[2] in PLY_TYPE_BYTES and words[3] in PLY_TYPE_BYTES:
                current["bytes"] += PLY_TYPE_BYTES[words[2]]  # at least the length of an empty list
            else:
                raise PLYError(f"{path}: PLY header line {no}: {line[:60]!r}; expected 'property TYPE NAME' with "
                               f"TYPE one of {sorted(set(PLY_TYPE_BYTES))}")
            current["props"] += 1
        else:
            raise PLYError(f"{path}: PLY header line {no}: unknown keyword {words[0][:30]!r}")
    if fmt is None:
        raise PLYError(f"{path}: its PLY header has no 'format' line")
    data = size - body_start
    # binary: every element's fixed bytes; ascii: at least a digit and a separator per value
    need = sum(e["count"] * (e["bytes"] if fmt != "ascii" else 2 * e["props"]) for e in elements)
    if need > data:
        what = ", ".join(f"{e['count']} {e['name'][:20]}" for e in elements)
        raise PLYError(f"{path}: the PLY header announces {what} elements ({need} bytes of {fmt} data at least) but "
                       f"the file holds {data} bytes after its header: the file is truncated or its header is wrong")
    return {e["name"]: e["count"] for e in elements}


def load_ply(path: str | Path) -> GridGaussians:
    """Read a 3DGS PLY (from bevgs or any 3DGS trainer) -> float32 ``GridGaussians``.

    The header is checked before the data is read (``check_ply_header``); a file that is not
    a PLY, or a PLY without the 3DGS vertex properties, is a ``PLYError`` naming the file.
    The values are returned as they are: ``bevgs view`` drops non-finite ones, saying so."""
    path = Path(path)
    if not path.is_file():
        raise PLYError(f"{path}: PLY file not found")
    counts = check_ply_header(path)
    if "vertex" not in counts:
        raise PLYError(f"{path}: no 'vertex' element (elements {sorted(counts)[:8]}); not a 3DGS PLY")
    try:
        v = PlyData.read(str(path))["vertex"]
    except KeyError:
        raise PLYError(f"{path}: no 'vertex' element; not a 3DGS PLY") from None
    except Exception as e:  # plyfile's parse errors, a short or malformed body
        raise PLYError(f"{path}: unreadable PLY ({type(e).__name__}: {str(e)[:200]})") from None
    names = v.data.dtype.names or ()
    missing = [p for p in GS_PROPERTIES if p not in names]
    if missing:
        raise PLYError(f"{path}: missing 3DGS properties {missing}")
    n_rest = len([p for p in names if p.startswith("f_rest_")])
    if n_rest % 3 != 0:
        raise PLYError(f"{path}: {n_rest} f_rest_* properties is not a multiple of 3")
    if any(f"f_rest_{i}" not in names for i in range(n_rest)):
        raise PLYError(f"{path}: the f_rest_* properties are not numbered 0..{n_rest - 1}")
    if n_rest // 3 + 1 not in (1, 4, 9, 16):
        raise PLYError(f"{path}: {n_rest} f_rest_* properties is not the SH of degree 0 to 3 (0, 9, 24 or 45)")

    def col(name: str) -> np.ndarray:
        try:
            return np.asarray(v[name], dtype=np.float64)
        except (TypeError, ValueError):  # a list property where a number belongs
            raise PLYError(f"{path}: property '{name}' is not a number per vertex") from None

    n = len(v.data)
    dc = np.stack([col(f"f_dc_{i}") for i in range(3)], axis=-1)[:, None, :]
    rest = np.stack([col(f"f_rest_{i}") for i in range(n_rest)], axis=-1) if n_rest else \
        np.zeros((n, 0))
    rest = rest.reshape(n, 3, n_rest // 3).transpose(0, 2, 1)
    sh = np.concatenate([dc, rest], axis=1)
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).float()  # noqa: E731
    with np.errstate(over="ignore", invalid="ignore"):
        scales = np.exp(np.stack([col(f"scale_{i}") for i in range(3)], axis=-1))
        opacities = 1.0 / (1.0 + np.exp(-col("opacity")))
    return GridGaussians(
        means=t(np.stack([col("x"), col("y"), col("z")], axis=-1)),
        quats=t(np.stack([col(f"rot_{i}") for i in range(4)], axis=-1)),
        scales=t(scales),
        opacities=t(opacities),
        sh=t(sh),
    )

"""``bevgs view PATH``: a local web viewer (viser) of a reconstruction, a drive map or any 3DGS PLY.

What is shown, in one z-up display frame (m):

* the Gaussians (splats), subsampled to ``max_gaussians``;
* the elevation surface (a mesh on the map's cell centres) coloured by height or by
  uncertainty (or frame count, for maps);
* the camera poses: every frame of a drive (``poses.json``), or the one camera of a
  reconstruction;
* a click on the scene reads the surface there: position, elevation, uncertainty, count
  (and longitude/latitude for maps), in the side panel.

Display frames: a map is shown in its map frame (x right, y forward, z up; heights are ENU
up from the origin); a reconstruction in its vertical frame turned z-up, (x, z, h - y) with
h the camera height, so the road's reference plane is z = 0.

This module reads what is shown (``load_scene`` -> ``Scene``), refusing what it cannot show
with a ``ViewerError``; ``viewer_server`` serves a scene.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..validate import MAX_SMALL_FILE, InputError, load_json_text

#: Most splats sent to the browser (every k-th is kept beyond this).
MAX_GAUSSIANS = 1_500_000

#: vertical frame (x right, y down, z forward) -> display frame (x right, y forward, z up)
VERT_TO_DISPLAY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class ViewerError(InputError):
    """A path the viewer cannot show, or an address it cannot serve on; the message says what
    it expected."""


def _json(path: Path):
    """A JSON file of a result folder, refused (naming it) when it is not valid JSON."""
    if path.stat().st_size > 64 * MAX_SMALL_FILE:
        raise ViewerError(f"{path}: {path.stat().st_size} bytes, too large for a bevgs {path.name}")
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as e:
        raise ViewerError(f"{path}: not a readable text file ({type(e).__name__})") from None
    return load_json_text(text, path, error=ViewerError)


def _npy(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A 2-D numeric map of a result folder (``shape`` when given), refused naming the file."""
    try:
        a = np.load(path, allow_pickle=False, mmap_mode="r")
    except Exception as e:  # not an .npy file, truncated, an object array
        raise ViewerError(f"{path}: not a readable .npy map ({type(e).__name__}: {str(e)[:200]})") from None
    if a.ndim != 2 or a.dtype.kind not in "biuf" or (shape is not None and a.shape != tuple(shape)):
        want = f"[{shape[0]}, {shape[1]}]" if shape is not None else "a 2-D"
        raise ViewerError(f"{path}: array {a.dtype} {tuple(a.shape)}, expected {want} numeric map")
    return np.array(a)


def clean_gaussians(g, source):
    """(the Gaussians that can be shown, a note on what was dropped or None): refuses a PLY
    with no vertices, or none with a finite position and a rotation; drops (and counts)
    Gaussians with a NaN/inf position, a zero-norm quaternion (no rotation) or another
    non-finite value (scale, opacity, colour), as a 3DGS trainer that diverged leaves them."""
    import torch

    n = int(g.means.shape[0])
    if n == 0:
        raise ViewerError(f"{source}: the PLY has no vertices (0 Gaussians): nothing to show")
    finite_pos = torch.isfinite(g.means).all(-1)
    qn = torch.linalg.vector_norm(g.quats.double(), dim=-1)
    good_rot = torch.isfinite(qn) & (qn > 1e-12)
    rest_ok = (torch.isfinite(g.scales).all(-1) & (g.scales > 0).all(-1) & torch.isfinite(g.opacities)
               & torch.isfinite(g.sh).flatten(1).all(-1))
    keep = finite_pos & good_rot & rest_ok
    counts = {"non-finite positions (NaN/inf)": int((~finite_pos).sum()),
              "zero-norm or non-finite quaternions": int((finite_pos & ~good_rot).sum()),
              "non-finite scale, opacity or colour": int((finite_pos & good_rot & ~rest_ok).sum())}
    why = ", ".join(f"{v} with {k}" for k, v in counts.items() if v)
    kept = int(keep.sum())
    if kept == 0:
        raise ViewerError(f"{source}: none of its {n} Gaussians can be shown ({why}); refused")
    if kept == n:
        return g, None
    from dataclasses import replace

    g = replace(g, means=g.means[keep], quats=g.quats[keep], scales=g.scales[keep], opacities=g.opacities[keep],
                sh=g.sh[keep])
    return g, f"{source}: {n - kept} of {n} Gaussians dropped ({why}); {kept} shown"


def _ply_gaussians(path: Path, scene: "Scene"):
    """The Gaussians of ``path``, cleaned (``clean_gaussians``); the note goes to ``scene.warnings``."""
    from ..render import load_ply

    g, note = clean_gaussians(load_ply(path), path)
    if note:
        scene.warnings.append(note)
    return g


@dataclass
class Surface:
    """A height field on a regular grid of the display frame: row 0 at ``y0``, rows going -y."""

    z: np.ndarray  # [R, C] display z (m), NaN where empty
    x0: float  # x of column 0's centre
    y0: float  # y of row 0's centre
    cell: float
    layers: dict = field(default_factory=dict)  # name -> ([R, C] values, unit) to colour by and read out
    lonlat: object = None  # callable (x, y) -> (lon, lat), for maps

    def index(self, x, y):
        col = np.floor((np.asarray(x) - self.x0) / self.cell + 0.5).astype(np.int64)
        row = np.floor((self.y0 - np.asarray(y)) / self.cell + 0.5).astype(np.int64)
        R, C = self.z.shape
        inside = (row >= 0) & (row < R) & (col >= 0) & (col < C)
        return row, col, inside

    def height_at(self, x, y) -> np.ndarray:
        row, col, inside = self.index(x, y)
        out = np.full(np.shape(row), np.nan)
        out[inside] = self.z[row[inside], col[inside]]
        return out

    def pick(self, origin, direction) -> dict | None:
        """The first surface cell a ray hits (marching in steps of a third of a cell), read out."""
        o, d = np.asarray(origin, float), np.asarray(direction, float)
        d = d / max(np.linalg.norm(d), 1e-12)
        R, C = self.z.shape
        zmin, zmax = np.nanmin(self.z), np.nanmax(self.z)
        # the ray's stretch inside the surface's bounding box
        lo = np.array([self.x0 - self.cell, self.y0 - R * self.cell, zmin - 0.05])
        hi = np.array([self.x0 + C * self.cell, self.y0 + self.cell, zmax + 0.05])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tmin = np.nanmax(np.minimum(t1, t2))
        tmax = np.nanmin(np.maximum(t1, t2))
        tmin = max(tmin, 0.0)
        if not tmax > tmin:
            return None
        best = None
        step = self.cell / 3.0
        for start in np.arange(tmin, tmax, 200_000 * step):  # bounded chunks for long rays
            t = np.arange(start, min(tmax, start + 200_000 * step) + step, step)
            p = o + t[:, None] * d
            below = p[:, 2] <= self.height_at(p[:, 0], p[:, 1])
            if below.any():
                k = int(np.argmax(below))
                best = p[k]
                break
        if best is None:
            return None
        row, col, _ = self.index(best[0], best[1])
        r, c = int(row), int(col)
        out = {"x_m": float(best[0]), "y_m": float(best[1]), "z_m": float(self.z[r, c]), "row": r, "col": c}
        for name, (values, unit) in self.layers.items():
            v = values[r, c]
            out[f"{name}_{unit}"] = None if not np.isfinite(v) else float(v)
        if self.lonlat is not None:
            out["lon_deg"], out["lat_deg"] = self.lonlat(best[0], best[1])
        return out


@dataclass
class Scene:
    """What the viewer shows, in the display frame."""

    title: str
    kind: str  # "map", "reconstruction" or "ply"
    means: np.ndarray | None = None  # [N, 3]
    covariances: np.ndarray | None = None  # [N, 3, 3]
    rgb: np.ndarray | None = None  # [N, 3] in [0, 1]
    opacity: np.ndarray | None = None  # [N, 1]
    surface: Surface | None = None
    cameras: list = field(default_factory=list)  # (position [3], R_cam2display [3, 3] OpenCV axes)
    camera_fov: float = math.radians(60.0)
    camera_aspect: float = 960 / 528
    info: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)  # what was dropped from the input, for the user

    def centre(self) -> np.ndarray:
        if self.surface is not None and np.isfinite(self.surface.z).any():
            rows, cols = np.nonzero(np.isfinite(self.surface.z))
            k = len(rows) // 2
            order = np.argsort(rows)
            r, c = rows[order[k]], cols[order[k]]
            s = self.surface
            return np.array([s.x0 + c * s.cell, s.y0 - r * s.cell, s.z[r, c]])
        if self.means is not None and len(self.means):
            return np.median(self.means, axis=0)
        return np.zeros(3)


def gaussians_for_display(g, R: np.ndarray | None = None, t: np.ndarray | None = None, max_n: int = MAX_GAUSSIANS):
    """(means, covariances, rgb, opacity) of GridGaussians turned by R and moved by t, subsampled."""
    from ..render import SH_C0

    means = g.means.detach().double().cpu().numpy()
    quats = g.quats.detach().double().cpu().numpy()
    scales = g.scales.detach().double().cpu().numpy()
    step = max(1, int(math.ceil(len(means) / max_n)))
    sl = slice(None, None, step)
    means, quats, scales = means[sl], quats[sl], scales[sl]
    w, x, y, z = (quats / np.linalg.norm(quats, axis=1, keepdims=True)).T
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)
    M = rot * scales[:, None, :]
    cov = M @ M.transpose(0, 2, 1)
    R = np.eye(3) if R is None else R
    t = np.zeros(3) if t is None else t
    means = means @ R.T + t
    cov = R @ cov @ R.T
    rgb = np.clip(SH_C0 * g.sh[sl, 0, :].detach().double().cpu().numpy() + 0.5, 0, 1)
    op = g.opacities[sl].detach().double().cpu().numpy()[:, None]
    return means.astype(np.float32), cov.astype(np.float32), rgb.astype(np.float32), op.astype(np.float32)


def _load_map(d: Path, summary: dict, max_gaussians: int) -> Scene:
    from ..mapping.grid import MapGrid
    from ..mapping.outputs import map_to_lonlat

    try:
        gd = summary["grid"]
        o = gd["origin"]
        grid = MapGrid((float(o["lon_deg"]), float(o["lat_deg"]), float(o["alt_m"])),
                       math.radians(float(gd["heading_deg_from_east"])), float(gd["x_range_m"][0]),
                       float(gd["y_range_m"][1]), float(gd["cell_m"]), *(int(v) for v in gd["shape"]))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ViewerError(f"{d / 'summary.json'}: its 'grid' is not a bevgs map grid ({type(e).__name__}: "
                          f"{str(e)[:100]})") from None
    if not (np.isfinite([grid.x_min, grid.y_max, grid.cell]).all() and grid.cell > 0):
        raise ViewerError(f"{d / 'summary.json'}: its 'grid' has a non-finite origin or cell size")
    shape = grid.shape
    height = _npy(d / "height.npy", shape).astype(np.float64)
    layers = {"elevation": (_npy(d / "map.npy", shape), "cm"),
              "uncertainty": (_npy(d / "uncertainty.npy", shape), "cm"),
              "count": (_npy(d / "count.npy", shape).astype(np.float32), "frames")}
    if (d / "gt_map.npy").is_file():
        layers["gt_elevation"] = (_npy(d / "gt_map.npy", shape), "cm")
    surf = Surface(height, grid.x_min + grid.cell / 2, grid.y_max - grid.cell / 2, grid.cell, layers,
                   lambda x, y: tuple(float(v[0]) for v in map_to_lonlat(grid, np.array([x]), np.array([y]))))
    scene = Scene(f"drive map {summary.get('drive', d.name)}", "map", surface=surf, info=summary)
    if (d / "map.ply").is_file():
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(
            _ply_gaussians(d / "map.ply", scene), max_n=max_gaussians)
    if (d / "poses.json").is_file():
        poses = _json(d / "poses.json")
        try:
            for p in poses:
                pos, R = np.array(p["position"], dtype=np.float64), np.array(p["R_cam2map"], dtype=np.float64)
                if pos.shape != (3,) or R.shape != (3, 3) or not (np.isfinite(pos).all() and np.isfinite(R).all()):
                    raise ValueError("a position [3] and R_cam2map [3, 3] of finite numbers")
                scene.cameras.append((pos, R))
        except (KeyError, TypeError, ValueError) as e:
            raise ViewerError(f"{d / 'poses.json'}: not a list of camera poses ({type(e).__name__}: "
                              f"{str(e)[:100]})") from None
    return scene


def _load_reconstruction(d: Path, max_gaussians: int) -> Scene:
    from ..frames import GEOMETRY_GRID, REF_PLANE_Y

    summary = _json(d / "summary.json") if (d / "summary.json").is_file() else {}
    if not isinstance(summary, dict):
        raise ViewerError(f"{d / 'summary.json'}: {type(summary).__name__}, expected a bevgs summary (an object)")
    grid = summary.get("grid", {}) or {}
    try:
        s = float(grid.get("scale", 1.0))
    except (TypeError, ValueError, AttributeError):
        s = float("nan")
    if not (math.isfinite(s) and 0.1 <= s <= 10.0):
        raise ViewerError(f"{d / 'summary.json'}: grid 'scale' is not a number in [0.1, 10] (camera height / 1.1 m)")
    h = REF_PLANE_Y * s
    g = GEOMETRY_GRID
    elev = _npy(d / "elevation.npy", g.shape).astype(np.float64)
    layers = {"elevation": (elev.astype(np.float32), "cm")}
    if (d / "uncertainty.npy").is_file():
        layers["uncertainty"] = (_npy(d / "uncertainty.npy", g.shape), "cm")
    cell = g.cell * s
    surf = Surface(elev / 100.0, (g.x_min + g.cell / 2) * s, (g.z_max - g.cell / 2) * s, cell, layers)
    scene = Scene(f"reconstruction {d.name}", "reconstruction", surface=surf, info=summary)
    if (d / "gaussians.ply").is_file():
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(
            _ply_gaussians(d / "gaussians.ply", scene), VERT_TO_DISPLAY, np.array([0.0, 0.0, h]), max_gaussians)
    cam = summary.get("camera_input", {}) or {}
    try:
        R_vert2cam = np.array(cam.get("R_vert2cam", np.eye(3)), dtype=np.float64).reshape(3, 3)
        scene.cameras.append((np.array([0.0, 0.0, h]), VERT_TO_DISPLAY @ R_vert2cam.T))
        if "K" in cam:
            K = np.array(cam["K"], dtype=np.float64).reshape(3, 3)
            scene.camera_fov = 2 * math.atan(float(cam["height"]) / (2 * K[1, 1]))
            scene.camera_aspect = float(cam["width"]) / float(cam["height"])
    except (KeyError, TypeError, ValueError, ZeroDivisionError, AttributeError) as e:
        raise ViewerError(f"{d / 'summary.json'}: its 'camera_input' is not a camera ({type(e).__name__})") from None
    return scene


def load_scene(path, max_gaussians: int = MAX_GAUSSIANS) -> Scene:
    """A drive map folder (``bevgs map``), a reconstruction folder (``bevgs reconstruct``) or a 3DGS PLY.
    Gaussians that cannot be shown are dropped and counted in ``scene.warnings``
    (``clean_gaussians``); a PLY with none to show, or a file that is not what its name
    says, is a ``ViewerError`` naming the file."""
    path = Path(path)
    if not path.exists():
        raise ViewerError(f"{path}: not found")
    if max_gaussians < 1:
        raise ViewerError(f"max_gaussians = {max_gaussians}: expected at least 1")
    if path.is_file():
        if path.suffix.lower() != ".ply":
            raise ViewerError(f"{path}: expected a 3DGS .ply, a map folder or a reconstruction folder")
        scene = Scene(f"3DGS {path.name}", "ply")
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(_ply_gaussians(path, scene),
                                                                                         max_n=max_gaussians)
        return scene
    summary = _json(path / "summary.json") if (path / "summary.json").is_file() else {}
    if not isinstance(summary, dict):
        raise ViewerError(f"{path / 'summary.json'}: {type(summary).__name__}, expected a bevgs summary (an object)")
    if summary.get("kind") == "bevgs map" and (path / "height.npy").is_file():
        return _load_map(path, summary, max_gaussians)
    if (path / "elevation.npy").is_file():
        return _load_reconstruction(path, max_gaussians)
    plys = sorted(path.glob("*.ply"))
    if plys:
        return load_scene(plys[0], max_gaussians)
    raise ViewerError(f"{path}: no map (summary.json + height.npy), reconstruction (elevation.npy) or .ply inside")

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
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Most splats sent to the browser (every k-th is kept beyond this).
MAX_GAUSSIANS = 1_500_000
#: Most surface vertices (the map is strided beyond this).
MAX_SURFACE_VERTICES = 400_000

#: vertical frame (x right, y down, z forward) -> display frame (x right, y forward, z up)
VERT_TO_DISPLAY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


class ViewerError(ValueError):
    """A path the viewer cannot show; the message says what it expected."""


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
    from ..render import load_ply
    from .drive_map import MapGrid
    from .map_outputs import map_to_lonlat

    gd = summary["grid"]
    o = gd["origin"]
    grid = MapGrid((o["lon_deg"], o["lat_deg"], o["alt_m"]), math.radians(gd["heading_deg_from_east"]),
                   gd["x_range_m"][0], gd["y_range_m"][1], gd["cell_m"], *gd["shape"])
    height = np.load(d / "height.npy").astype(np.float64)
    layers = {"elevation": (np.load(d / "map.npy"), "cm"), "uncertainty": (np.load(d / "uncertainty.npy"), "cm"),
              "count": (np.load(d / "count.npy").astype(np.float32), "frames")}
    if (d / "gt_map.npy").is_file():
        layers["gt_elevation"] = (np.load(d / "gt_map.npy"), "cm")
    surf = Surface(height, grid.x_min + grid.cell / 2, grid.y_max - grid.cell / 2, grid.cell, layers,
                   lambda x, y: tuple(float(v[0]) for v in map_to_lonlat(grid, np.array([x]), np.array([y]))))
    scene = Scene(f"drive map {summary.get('drive', d.name)}", "map", surface=surf, info=summary)
    if (d / "map.ply").is_file():
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(load_ply(d / "map.ply"),
                                                                                         max_n=max_gaussians)
    if (d / "poses.json").is_file():
        for p in json.loads((d / "poses.json").read_text()):
            scene.cameras.append((np.array(p["position"]), np.array(p["R_cam2map"])))
    return scene


def _load_reconstruction(d: Path, max_gaussians: int) -> Scene:
    from ..frames import GEOMETRY_GRID, REF_PLANE_Y
    from ..render import load_ply

    summary = json.loads((d / "summary.json").read_text()) if (d / "summary.json").is_file() else {}
    grid = summary.get("grid", {})
    s = float(grid.get("scale", 1.0))
    h = REF_PLANE_Y * s
    elev = np.load(d / "elevation.npy").astype(np.float64)
    layers = {"elevation": (elev.astype(np.float32), "cm")}
    if (d / "uncertainty.npy").is_file():
        layers["uncertainty"] = (np.load(d / "uncertainty.npy"), "cm")
    g = GEOMETRY_GRID
    cell = g.cell * s
    surf = Surface(elev / 100.0, (g.x_min + g.cell / 2) * s, (g.z_max - g.cell / 2) * s, cell, layers)
    scene = Scene(f"reconstruction {d.name}", "reconstruction", surface=surf, info=summary)
    if (d / "gaussians.ply").is_file():
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(
            load_ply(d / "gaussians.ply"), VERT_TO_DISPLAY, np.array([0.0, 0.0, h]), max_gaussians)
    cam = summary.get("camera_input", {})
    R_vert2cam = np.array(cam.get("R_vert2cam", np.eye(3)))
    scene.cameras.append((np.array([0.0, 0.0, h]), VERT_TO_DISPLAY @ R_vert2cam.T))
    if "K" in cam:
        K = np.array(cam["K"])
        scene.camera_fov = 2 * math.atan(cam["height"] / (2 * K[1, 1]))
        scene.camera_aspect = cam["width"] / cam["height"]
    return scene


def load_scene(path, max_gaussians: int = MAX_GAUSSIANS) -> Scene:
    """A drive map folder (``bevgs map``), a reconstruction folder (``bevgs reconstruct``) or a 3DGS PLY."""
    from ..render import load_ply

    path = Path(path)
    if not path.exists():
        raise ViewerError(f"{path}: not found")
    if path.is_file():
        if path.suffix.lower() != ".ply":
            raise ViewerError(f"{path}: expected a 3DGS .ply, a map folder or a reconstruction folder")
        scene = Scene(f"3DGS {path.name}", "ply")
        scene.means, scene.covariances, scene.rgb, scene.opacity = gaussians_for_display(load_ply(path),
                                                                                         max_n=max_gaussians)
        return scene
    summary = json.loads((path / "summary.json").read_text()) if (path / "summary.json").is_file() else {}
    if summary.get("kind") == "bevgs map" and (path / "height.npy").is_file():
        return _load_map(path, summary, max_gaussians)
    if (path / "elevation.npy").is_file():
        return _load_reconstruction(path, max_gaussians)
    plys = sorted(path.glob("*.ply"))
    if plys:
        return load_scene(plys[0], max_gaussians)
    raise ViewerError(f"{path}: no map (summary.json + height.npy), reconstruction (elevation.npy) or .ply inside")


def surface_mesh(surface: Surface, layer: str | None, max_vertices: int = MAX_SURFACE_VERTICES):
    """(vertices [V, 3], faces [F, 3], vertex colours [V, 3] uint8) of the surface, strided to fit."""
    from matplotlib import colormaps

    R, C = surface.z.shape
    k = max(1, int(math.ceil(math.sqrt(R * C / max_vertices))))
    z = surface.z[::k, ::k]
    r, c = z.shape
    xs = surface.x0 + np.arange(0, C, k)[:c] * surface.cell
    ys = surface.y0 - np.arange(0, R, k)[:r] * surface.cell
    X, Y = np.meshgrid(xs, ys)
    ok = np.isfinite(z)
    ids = np.full(z.shape, -1, np.int64)
    ids[ok] = np.arange(ok.sum())
    verts = np.stack([X[ok], Y[ok], z[ok]], -1)
    a, b, cc, d = ids[:-1, :-1], ids[:-1, 1:], ids[1:, :-1], ids[1:, 1:]
    quad = (a >= 0) & (b >= 0) & (cc >= 0) & (d >= 0)
    # rows go -y, so (a, c, b) is counter-clockwise seen from above
    faces = np.concatenate([np.stack([a[quad], cc[quad], b[quad]], -1), np.stack([b[quad], cc[quad], d[quad]], -1)])
    values = z if layer in (None, "height") else surface.layers[layer][0][::k, ::k]
    v = values[ok].astype(np.float64)
    fin = np.isfinite(v)
    if fin.any():
        if layer == "elevation":
            lim = max(float(np.percentile(np.abs(v[fin]), 99)), 1e-6)
            lo, hi, cmap = -lim, lim, "RdBu_r"
        else:
            lo, hi = (float(np.percentile(v[fin], p)) for p in (1, 99))
            cmap = "magma" if layer == "uncertainty" else "viridis"
        t = np.clip((np.nan_to_num(v, nan=lo) - lo) / max(hi - lo, 1e-9), 0, 1)
    else:
        t, cmap = np.zeros_like(v), "viridis"
    colours = (colormaps[cmap](t)[:, :3] * 255).astype(np.uint8)
    return verts.astype(np.float32), faces.astype(np.int64), colours


def _wxyz(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (the largest-component branch, stable)."""
    R = np.asarray(R, float)
    q = np.array([1 + R[0, 0] + R[1, 1] + R[2, 2], 1 + R[0, 0] - R[1, 1] - R[2, 2],
                  1 - R[0, 0] + R[1, 1] - R[2, 2], 1 - R[0, 0] - R[1, 1] + R[2, 2]])
    k = int(np.argmax(q))
    s = 2.0 * math.sqrt(max(q[k], 1e-12))
    if k == 0:
        out = [s / 4, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        out = [(R[2, 1] - R[1, 2]) / s, s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        out = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s]
    else:
        out = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4]
    out = np.array(out)
    return out * (1 if out[0] >= 0 else -1)


def serve(scene: Scene, host: str = "127.0.0.1", port: int = 8080, max_cameras: int = 400):
    """Start the viser server showing ``scene``; returns it (``server.stop()`` ends it)."""
    import trimesh
    import viser

    server = viser.ViserServer(host=host, port=port, verbose=False)
    server.scene.set_up_direction("+z")
    centre = scene.centre()
    server.initial_camera.look_at = tuple(centre)
    server.initial_camera.position = tuple(centre + np.array([-2.5, -4.0, 3.5]))
    handles = {}
    if scene.means is not None:
        handles["gaussians"] = server.scene.add_gaussian_splats("/gaussians", centers=scene.means,
                                                                covariances=scene.covariances, rgbs=scene.rgb,
                                                                opacities=scene.opacity)

    def draw_surface(layer):
        verts, faces, colours = surface_mesh(scene.surface, layer)
        mesh = trimesh.Trimesh(vertices=verts, faces=faces, vertex_colors=colours, process=False)
        handles["surface"] = server.scene.add_mesh_trimesh("/surface", mesh,
                                                           visible=handles.get("surface_visible", True))

    if scene.surface is not None:
        draw_surface("height")
    step = max(1, int(math.ceil(len(scene.cameras) / max_cameras)))
    for k, (pos, R) in enumerate(scene.cameras[::step]):
        server.scene.add_camera_frustum(f"/cameras/{k:04d}", fov=scene.camera_fov, aspect=scene.camera_aspect,
                                        scale=0.25, color=(220, 60, 30), wxyz=_wxyz(R), position=tuple(pos))
    gui = server.gui
    gui.add_markdown(f"**{scene.title}**  \n" + _describe(scene))
    if scene.surface is not None:
        layers = ["height"] + list(scene.surface.layers)
        colour_by = gui.add_dropdown("surface colour", tuple(layers), initial_value="height")
        show_surface = gui.add_checkbox("show surface", True)

        @colour_by.on_update
        def _(_event):
            draw_surface(colour_by.value)

        @show_surface.on_update
        def _(_event):
            handles["surface_visible"] = show_surface.value
            handles["surface"].visible = show_surface.value

        readout = gui.add_markdown("click the road to read its elevation")

        @server.scene.on_click()
        def _(event):
            hit = scene.surface.pick(event.ray_origin, event.ray_direction)
            if hit is None:
                readout.content = "no surface under the click"
                return
            readout.content = "  \n".join(f"{k}: {_fmt(v)}" for k, v in hit.items() if k not in ("row", "col"))
            server.scene.add_icosphere("/picked", radius=0.03, color=(255, 220, 0),
                                       position=(hit["x_m"], hit["y_m"], hit["z_m"]))

    if "gaussians" in handles:
        show_g = gui.add_checkbox("show Gaussians", True)

        @show_g.on_update
        def _(_event):
            handles["gaussians"].visible = show_g.value

    return server


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.7f}" if abs(v) > 90 or "deg" in str(v) else f"{v:.3f}"
    return str(v)


def _describe(scene: Scene) -> str:
    parts = []
    if scene.means is not None:
        parts.append(f"{len(scene.means):,} Gaussians")
    if scene.surface is not None:
        parts.append(f"surface {scene.surface.z.shape[0]} x {scene.surface.z.shape[1]} cells of "
                     f"{100 * scene.surface.cell:.1f} cm")
    if scene.cameras:
        parts.append(f"{len(scene.cameras)} camera poses")
    acc = (scene.info.get("accuracy") or {}) if scene.kind == "map" else {}
    if acc.get("cells"):
        parts.append(f"fused AAE {acc['fused_aae_cm']:.2f} cm (single frames {acc['single_frame_aae_cm']:.2f} cm)")
    return ", ".join(parts)


def scene_ready_js(scene: Scene) -> str:
    """A JavaScript expression true in the page once the client is connected and shows what
    the server sent (the side panel's title and counts arrive with the scene's nodes)."""
    return (f"(document.body.innerText.includes('Connected') && "
            f"document.body.innerText.includes({json.dumps(scene.title)}))")

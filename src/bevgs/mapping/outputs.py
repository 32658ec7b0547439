"""What ``bevgs map`` writes: the arrays, the GeoTIFFs, the orthophoto, the fused Gaussians
(3DGS PLY), the overview figure and the camera poses.

Georeferencing: the map frame is the project's local ENU (``frames.lla_to_enu``) at the
origin, turned by the heading. Cell corners are taken to longitude/latitude by the exact
inverse (``frames.enu_to_lla``) and projected into the output CRS (a UTM zone, or a local
transverse Mercator centred on the origin); the GeoTIFF's affine transform is the
least-squares fit of those points, and ``summary.json`` records its worst residual. A
drive-aligned map has a rotated transform (GDAL, QGIS and rasterio place it correctly).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from ..fileio import atomic_open, atomic_save_figure, atomic_save_npy, atomic_write_json
from ..frames import enu_to_lla
from .fusion import FusedMap
from .grid import MapGrid

#: Gaussian size of the fused map's PLY relative to its cell (the cpu preset lays 8 mm
#: Gaussians 15 mm apart: about half the spacing covers the road without holes).
GAUSSIAN_SCALE_PER_CELL = 0.55


def output_crs(grid: MapGrid, kind: str = "utm"):
    """The GeoTIFF's CRS: ``utm`` (the WGS 84 UTM zone of the origin, an EPSG code) or
    ``local`` (transverse Mercator centred on the origin, scale 1)."""
    from rasterio.crs import CRS

    lon, lat, _ = grid.origin_lla
    if kind == "utm":
        zone = int((lon + 180.0) // 6.0) % 60 + 1
        return CRS.from_epsg((32600 if lat >= 0 else 32700) + zone)
    if kind == "local":
        return CRS.from_proj4(f"+proj=tmerc +lat_0={lat:.10f} +lon_0={lon:.10f} +k=1 +x_0=0 +y_0=0 "
                              "+ellps=WGS84 +units=m +no_defs")
    raise ValueError(f"unknown CRS kind {kind!r}; expected 'utm' or 'local'")


def map_to_lonlat(grid: MapGrid, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitude and latitude (deg) of map-frame points (m) at the origin's altitude."""
    R = grid.R_enu2map.T  # map -> ENU
    lon, lat = np.empty(x.size), np.empty(x.size)
    for k, (xi, yi) in enumerate(zip(np.ravel(x), np.ravel(y))):
        e, n, _ = R @ np.array([xi, yi, 0.0])
        lon[k], lat[k], _ = enu_to_lla((e, n, 0.0), *grid.origin_lla)
    return lon, lat


def geotransform(grid: MapGrid, crs, samples: int = 7):
    """(rasterio Affine pixel corner -> CRS, worst residual m) fitted over the map's extent."""
    from affine import Affine
    from rasterio.warp import transform as warp

    jj, ii = np.meshgrid(np.linspace(0, grid.cols, samples), np.linspace(0, grid.rows, samples))
    x = grid.x_min + jj.ravel() * grid.cell
    y = grid.y_max - ii.ravel() * grid.cell
    lon, lat = map_to_lonlat(grid, x, y)
    X, Y = (np.asarray(v) for v in warp("EPSG:4326", crs, lon.tolist(), lat.tolist()))
    A = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], -1)
    cx, *_ = np.linalg.lstsq(A, X, rcond=None)
    cy, *_ = np.linalg.lstsq(A, Y, rcond=None)
    resid = np.hypot(A @ cx - X, A @ cy - Y)
    return Affine(cx[0], cx[1], cx[2], cy[0], cy[1], cy[2]), float(resid.max())


def write_geotiff(path: Path, bands: list[tuple[str, np.ndarray]], transform, crs, nodata=None) -> None:
    """A tiled, compressed GeoTIFF of same-shaped bands (written atomically)."""
    import rasterio

    data = np.stack([b for _, b in bands])
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial.tif")
    profile = dict(driver="GTiff", height=data.shape[1], width=data.shape[2], count=data.shape[0],
                   dtype=data.dtype.name, crs=crs, transform=transform, compress="deflate",
                   tiled=data.shape[1] >= 256 and data.shape[2] >= 256)
    if nodata is not None:
        profile["nodata"] = nodata
    with rasterio.open(tmp, "w", **profile) as dst:
        dst.write(data)
        for k, (name, _) in enumerate(bands, start=1):
            dst.set_band_description(k, name)
    tmp.replace(path)


def fused_gaussians(fused: FusedMap):
    """One Gaussian per map cell with a height and a colour, in the map frame (x right,
    y forward, z up, m from the origin): ``GridGaussians`` for ``save_ply``."""
    from ..render import GridGaussians

    g = fused.grid
    xs, ys = g.centres()
    X, Y = np.meshgrid(xs, ys)
    keep = np.isfinite(fused.height_m) & np.all(np.isfinite(fused.sh[..., 0, :]), -1)
    means = np.stack([X[keep], Y[keep], fused.height_m[keep]], -1)
    n = means.shape[0]
    t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))  # noqa: E731
    return GridGaussians(means=t(means), quats=t(np.tile([1.0, 0, 0, 0], (n, 1))),
                         scales=t(np.full((n, 3), GAUSSIAN_SCALE_PER_CELL * g.cell)), opacities=t(np.ones(n)),
                         sh=t(fused.sh[keep]))


def _strips(a: np.ndarray, n: int, gap: int) -> np.ndarray:
    """A long [R, C, ...] map cut into ``n`` strips along its rows, laid side by side, the
    drive's start (the last rows) first."""
    R, C = a.shape[:2]
    h = int(math.ceil(R / n))
    pad = np.full((h * n - R,) + a.shape[1:], np.nan, a.dtype)
    a = np.concatenate([pad, a])  # pad at the far end, so strip 0 starts at the drive's start
    parts = [a[(n - 1 - k) * h:(n - k) * h] for k in range(n)]
    sep = np.full((h, gap) + a.shape[2:], np.nan, a.dtype)
    out = []
    for k, p in enumerate(parts):
        out += [p] + ([sep] if k < n - 1 else [])
    return np.concatenate(out, axis=1)


def overview_figure(path: Path, fused: FusedMap, rgb: np.ndarray, title: str = "") -> None:
    """Elevation, orthophoto and frame count of the map, long maps cut into strips, with a scale bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = fused.grid
    R, C = g.shape
    n = int(min(12, max(1, round(math.sqrt(R / max(C, 1) / 2.0)))))
    gap = max(2, C // 8)
    step = max(1, int(math.ceil(max(R / n, C * n) / 1400)))  # at most ~1400 cells a side

    def prep(a):
        return _strips(a, n, gap)[::step, ::step]

    elev = prep(fused.elevation_cm.astype(np.float32))
    finite = elev[np.isfinite(elev)]
    lim = float(np.percentile(np.abs(finite), 99)) if finite.size else 1.0
    alpha = np.isfinite(fused.height_m) & np.all(np.isfinite(rgb), -1)
    rgba = np.concatenate([np.nan_to_num(rgb), alpha[..., None].astype(float)], -1)
    photo = prep(rgba)
    photo[~np.isfinite(photo)] = 0.0
    count = prep(np.where(fused.count > 0, fused.count, np.nan).astype(np.float32))
    h, w = elev.shape
    aspect = h / w
    fig, axes = plt.subplots(1, 3, figsize=(15, max(4.0, min(12.0, 5.0 * aspect))), constrained_layout=True)
    extent = (0, w * step * g.cell, 0, h * step * g.cell)  # metres
    im0 = axes[0].imshow(elev, cmap="RdBu_r", vmin=-lim, vmax=lim, extent=extent, interpolation="nearest")
    fig.colorbar(im0, ax=axes[0], shrink=0.7, label="elevation (cm)")
    axes[1].imshow(photo, extent=extent, interpolation="nearest")
    im2 = axes[2].imshow(count, cmap="viridis", extent=extent, interpolation="nearest")
    fig.colorbar(im2, ax=axes[2], shrink=0.7, label="frames per cell")
    bar = _bar_length(extent[3])
    for ax, name in zip(axes, ("elevation", "orthophoto (fused Gaussians)", "frames per cell")):
        ax.set_title(name)
        ax.set_xticks([])
        ax.set_yticks([])
        x0, y0 = 0.03 * extent[1], 0.03 * extent[3]
        ax.plot([x0, x0], [y0, y0 + bar], "w-", lw=5)
        ax.plot([x0, x0], [y0, y0 + bar], "k-", lw=2.5)
        ax.text(x0 + 0.02 * extent[1], y0 + bar / 2, f"{bar:g} m", va="center", fontsize=8,
                bbox=dict(facecolor="white", alpha=0.7, lw=0))
    along = R * g.cell
    strips = f"; {n} strips of {along / n:.1f} m, the drive's start on the left, forward up" if n > 1 else "; forward up"
    fig.suptitle(f"{title}{along:.1f} m x {C * g.cell:.1f} m, {fused.frames} frames{strips}", fontsize=10)
    atomic_save_figure(path, fig)
    plt.close(fig)


def _bar_length(height_m: float) -> float:
    """A round scale-bar length about a fifth of the panel's height."""
    target = max(height_m / 5.0, 0.05)
    p = 10 ** math.floor(math.log10(target))
    return max(m * p for m in (1, 2, 5) if m * p <= target)


def orthophoto_rgba(fused: FusedMap, rgb: np.ndarray) -> np.ndarray:
    """[R, C, 4] uint8 orthophoto of the colour ``rgb`` [R, C, 3] (in [0, 1]), transparent
    where the map has no height or no colour."""
    seen = np.isfinite(fused.height_m) & np.all(np.isfinite(rgb), -1)
    rgba = np.zeros(fused.grid.shape + (4,), np.uint8)
    rgba[..., :3] = (np.nan_to_num(rgb) * 255 + 0.5).astype(np.uint8)
    rgba[..., 3] = np.where(seen, 255, 0)
    return rgba


def write_map_geotiffs(out: Path, fused: FusedMap, rgba: np.ndarray, transform, crs) -> None:
    """map.tif (elevation, height above the INS datum, uncertainty, count; NaN where unseen)
    and orthophoto.tif (``rgba``), both in ``crs`` by ``transform``."""
    write_geotiff(out / "map.tif", [("elevation_cm", fused.elevation_cm.astype(np.float32)),
                                    ("height_m", (fused.height_m + fused.grid.origin_lla[2]).astype(np.float32)),
                                    ("uncertainty_cm", fused.uncertainty_cm.astype(np.float32)),
                                    ("count", fused.count.astype(np.float32))], transform, crs, nodata=float("nan"))
    write_geotiff(out / "orthophoto.tif", [(c, rgba[..., k]) for k, c in enumerate(("red", "green", "blue", "alpha"))],
                  transform, crs)


def write_map_outputs(out: Path, fused: FusedMap, crs_kind: str = "utm", title: str = "") -> dict:
    """Write every file of a fused map into ``out``; returns {what: file name} and georeferencing facts."""
    from ..render import save_ply

    out.mkdir(parents=True, exist_ok=True)
    files = {}

    def npy(name, a):
        atomic_save_npy(out / name, a)
        files[name[:-4]] = name

    npy("map.npy", fused.elevation_cm.astype(np.float32))
    npy("height.npy", fused.height_m.astype(np.float32))
    npy("uncertainty.npy", fused.uncertainty_cm)
    npy("spread.npy", fused.spread_cm)
    npy("count.npy", fused.count)
    if fused.gt_height_m is not None:
        npy("gt_map.npy", fused.gt_elevation_cm)
        npy("gt_count.npy", fused.gt_count)
        npy("error.npy", (100.0 * np.abs(fused.height_m - fused.gt_height_m)).astype(np.float32))
    rgb = fused.colour()
    rgba = orthophoto_rgba(fused, rgb)
    from PIL import Image

    with atomic_open(out / "orthophoto.png", "wb") as f:
        Image.fromarray(rgba, "RGBA").save(f, format="PNG")
    files["orthophoto"] = "orthophoto.png"
    crs = output_crs(fused.grid, crs_kind)
    transform, residual = geotransform(fused.grid, crs)
    write_map_geotiffs(out, fused, rgba, transform, crs)
    files["geotiff"], files["orthophoto_geotiff"] = "map.tif", "orthophoto.tif"
    save_ply(out / "map.ply", fused_gaussians(fused))
    files["gaussians"] = "map.ply"
    overview_figure(out / "overview.png", fused, rgb, title)
    files["overview"] = "overview.png"
    geo = {"crs": crs.to_string(), "crs_kind": crs_kind, "transform": list(transform)[:6],
           "transform_fit_max_residual_m": residual,
           "height_band": "height_m = ENU up + the origin's altitude (the INS altitude's datum)"}
    return {"files": files, "georeference": geo}


def write_poses(path: Path, poses: list[dict]) -> None:
    """poses.json: the camera poses (``placement.camera_poses``), one line (written atomically)."""
    atomic_write_json(path, poses, indent=None)

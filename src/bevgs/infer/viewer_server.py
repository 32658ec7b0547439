"""``bevgs view PATH``'s server: a ``viewer.Scene`` shown in the browser by viser.

``serve`` starts the server (on an address ``check_address`` has checked first) and puts in
its scene the Gaussians as splats, the elevation surface as a mesh (``surface_mesh``: strided
to ``MAX_SURFACE_VERTICES``, coloured by the layer the side panel picks), the camera poses as
frustums, and the side panel: what is shown, the warnings, the surface's colour and the
read-out of a click on the road. ``scene_ready_js`` tells a headless browser when the page
shows the scene.
"""

from __future__ import annotations

import json
import math

import numpy as np

from .viewer import Scene, Surface, ViewerError

#: Most surface vertices (the map is strided beyond this).
MAX_SURFACE_VERTICES = 400_000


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


def check_address(host: str, port: int) -> None:
    """Refuse, before the server starts, a port outside 1-65535, a host that does not resolve
    and an address another program holds (the server would otherwise fail in its thread and
    leave the command waiting, or move to another port unasked)."""
    import errno
    import socket

    if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
        raise ViewerError(f"port {port!r}: expected a whole number in [1, 65535]")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as e:
        raise ViewerError(f"host {host!r}: cannot serve on it ({e}); give an address of this machine "
                          "(127.0.0.1, 0.0.0.0)") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds it
        try:
            sock.bind(address)
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ViewerError(f"port {port} on {host} is in use by another program; give another --port") from None
            raise ViewerError(f"cannot serve on {host}:{port} ({e.strerror or e}); give another --host or "
                              "--port") from None


def serve(scene: Scene, host: str = "127.0.0.1", port: int = 8080, max_cameras: int = 400):
    """Start the viser server showing ``scene``; returns it (``server.stop()`` ends it)."""
    import trimesh
    import viser

    check_address(host, port)
    server = viser.ViserServer(host=host, port=port, verbose=False)
    if server.get_port() != port:  # taken between the check and the start: viser moved on to another
        server.stop()
        raise ViewerError(f"port {port} on {host} is in use (another program took it as the viewer started); "
                          "give another --port")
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
    for note in scene.warnings:
        gui.add_markdown(f"warning: {note}")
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

"""``bevgs view``: the scene a path gives, click-to-read, and the page in a real headless browser."""

import io
import json
import socket

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID
from bevgs.infer import viewer, viewer_server


@pytest.fixture(scope="module")
def reconstruction(tmp_path_factory):
    """A reconstruction folder as ``bevgs reconstruct`` writes it: a bump on a flat road."""
    from bevgs.render import GridGaussians, save_ply

    d = tmp_path_factory.mktemp("rec")
    x, z = GEOMETRY_GRID.centres()
    elev = (4.0 * np.exp(-((x - 0.0) ** 2 + (z - 4.5) ** 2) / 0.1)).astype(np.float32)
    np.save(d / "elevation.npy", elev)
    np.save(d / "uncertainty.npy", np.full_like(elev, 0.5))
    grid = GEOMETRY_GRID.refined(2)
    sh = torch.zeros(grid.nz * grid.nx, 4, 3)
    sh[:, 0] = torch.tensor([0.3, -0.2, -0.6])  # a blue-ish grey, far from the white background
    save_ply(d / "gaussians.ply", GridGaussians.from_elevation(torch.from_numpy(elev), sh, grid=grid, scale=0.008))
    (d / "summary.json").write_text(json.dumps({"grid": {"scale": 1.0}, "camera_input": {
        "K": [[500.0, 0, 240], [0, 500.0, 132], [0, 0, 1]], "width": 480, "height": 264,
        "R_vert2cam": np.eye(3).tolist()}}))
    return d, elev


def test_a_reconstruction_folder_becomes_a_z_up_scene(reconstruction):
    d, elev = reconstruction
    scene = viewer.load_scene(d)
    assert scene.kind == "reconstruction" and len(scene.means) == 128 * 328 and len(scene.cameras) == 1
    # the Gaussians lie on the surface: display z = elevation / 100 at their (x, y = forward z)
    z_surface = scene.surface.height_at(scene.means[:, 0], scene.means[:, 1])
    ok = np.isfinite(z_surface)
    assert ok.mean() > 0.95
    assert np.abs(scene.means[ok, 2] - z_surface[ok]).max() < 0.01
    np.testing.assert_allclose(scene.cameras[0][0], [0, 0, 1.1])


def test_a_click_reads_the_elevation_where_the_ray_meets_the_road(reconstruction):
    d, elev = reconstruction
    scene = viewer.load_scene(d)
    r, c = np.unravel_index(np.argmax(elev), elev.shape)  # the bump's top
    x, z = GEOMETRY_GRID.centres()
    target = np.array([x[r, c], z[r, c], elev[r, c] / 100])
    origin = target + np.array([-1.0, -2.0, 1.5])
    hit = scene.surface.pick(origin, target - origin)
    assert (hit["row"], hit["col"]) == (r, c)
    assert hit["elevation_cm"] == pytest.approx(float(elev[r, c]), abs=1e-4)
    assert scene.surface.pick(origin, origin - target) is None  # looking away from the road


def test_a_plain_ply_and_bad_paths(reconstruction, tmp_path):
    d, _ = reconstruction
    scene = viewer.load_scene(d / "gaussians.ply", max_gaussians=1000)
    assert scene.kind == "ply" and scene.surface is None and len(scene.means) <= 1000
    with pytest.raises(viewer.ViewerError, match="not found"):
        viewer.load_scene(tmp_path / "nothing")
    with pytest.raises(viewer.ViewerError, match="no map"):
        viewer.load_scene(tmp_path)


def test_surface_mesh_faces_point_up(reconstruction):
    scene = viewer.load_scene(reconstruction[0])
    v, f, colours = viewer_server.surface_mesh(scene.surface, "uncertainty")
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert (n[:, 2] > 0).all() and colours.shape == (len(v), 3)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.browser
def test_the_viewer_page_loads_in_a_headless_browser(reconstruction, tmp_path):
    """End to end: serve the scene on localhost, open it in chromium (software WebGL), and
    check that the client connected, shows the scene's panel and draws the road."""
    from PIL import Image

    from bevgs.infer.browser_check import find_chromium, screenshot

    if find_chromium() is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium); CI installs it in .ci/run")
    scene = viewer.load_scene(reconstruction[0], max_gaussians=8000)  # software WebGL: keep it light
    server = viewer_server.serve(scene, "127.0.0.1", _free_port())
    connected = []
    server.on_client_connect(lambda client: connected.append(client.client_id))
    try:
        assert server.get_host() == "127.0.0.1"
        png, ready = screenshot(f"http://127.0.0.1:{server.get_port()}", tmp_path / "view.png",
                                ready_js=viewer_server.scene_ready_js(scene), wait_s=2.0, width=720, height=480)
    finally:
        server.stop()
    assert ready, "the page never showed the scene's panel"
    assert connected, "no client connected to the server"
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    canvas = img[img.shape[0] // 2:, 80:]  # below the notice and the side panel, right of the axes gizmo
    drawn = (np.abs(canvas - 255).sum(-1) > 60).mean()
    assert drawn > 0.02, f"only {drawn:.3%} of the canvas differs from the background"


@pytest.mark.browser
def test_stopping_the_browser_ends_its_whole_process_group():
    """chromium's helpers outlive a SIGTERM to the main process; they wrote into the profile
    while it was being removed. `_stop` must leave no process of the group behind."""
    import os
    import subprocess

    from bevgs.infer.browser_check import _stop

    proc = subprocess.Popen(["sh", "-c", "sleep 60 & sleep 60 & wait"], start_new_session=True)
    _stop(proc, timeout_s=5.0)
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)


@pytest.mark.browser
def test_the_profile_is_removed_while_a_late_writer_still_adds_files(tmp_path):
    import threading
    import time

    from bevgs.infer.browser_check import _remove_profile

    profile = tmp_path / "profile"
    (profile / "Default").mkdir(parents=True)
    t_end = time.monotonic() + 1.0

    def late_writer():
        i = 0
        while time.monotonic() < t_end:
            try:
                (profile / "Default").mkdir(parents=True, exist_ok=True)
                (profile / "Default" / f"f{i}").write_bytes(b"x")
            except OSError:
                pass
            i += 1

    writer = threading.Thread(target=late_writer)
    writer.start()
    _remove_profile(str(profile), tries=40)
    writer.join()
    _remove_profile(str(profile))
    assert not profile.exists()

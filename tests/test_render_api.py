"""GridGaussians, the OpenCV K helper, the camera convenience and PLY export/import."""

import numpy as np
import pytest
import torch
from plyfile import PlyData

from bevgs.config import get_preset
from bevgs.frames import GEOMETRY_GRID, elevation_to_y
from bevgs.render import (GridGaussians, available_backends, load_ply, opencv_to_pixel_centre_K,
                          rasterize, save_ply)
from bevgs.render.testing import road_scene, rsrd_camera


@pytest.mark.parametrize("preset", ["paper", "cpu"])
def test_from_elevation_layout(preset):
    cfg = get_preset(preset)
    nz, nx = cfg.model.gaussian_grid_shape
    h = torch.zeros(164, 64)
    sh = torch.zeros(nz * nx, 4, 3)
    g = GridGaussians.from_elevation(h, sh, scale=cfg.model.gaussian_scale)
    assert len(g) == nz * nx and g.grid.shape == (nz, nx) and g.sh_degree == 1
    assert g.means.shape == (nz * nx, 3) and g.quats.shape == (nz * nx, 4)
    x, z = g.grid.centres()
    # Row-major over the Gaussian grid, row 0 = far edge (largest z).
    m = g.means.reshape(nz, nx, 3)
    torch.testing.assert_close(m[..., 0], torch.as_tensor(x, dtype=torch.float32))
    torch.testing.assert_close(m[..., 2], torch.as_tensor(z, dtype=torch.float32))
    assert m[0, 0, 2] > m[-1, 0, 2] and m[0, 0, 0] < m[0, -1, 0]
    torch.testing.assert_close(m[..., 1], torch.full((nz, nx), 1.1))  # flat road: y = 1.1
    torch.testing.assert_close(g.scales, torch.full((nz * nx, 3), cfg.model.gaussian_scale))
    torch.testing.assert_close(g.quats, torch.tensor([1.0, 0, 0, 0]).expand(nz * nx, 4))
    torch.testing.assert_close(g.opacities, torch.ones(nz * nx))


def test_from_elevation_upsamples_bilinearly_and_differentiably():
    # A ramp along x: bilinear up-sampling at cell centres reproduces it exactly inside.
    xs = torch.as_tensor(GEOMETRY_GRID.x_centres(), dtype=torch.float64)
    h = (10.0 * xs).expand(164, 64).clone().requires_grad_()
    n = 164 * 64 * 4
    g = GridGaussians.from_elevation(h, torch.zeros(n, 1, 3, dtype=torch.float64))
    assert g.grid.shape == (328, 128)  # inferred from N: 2x the geometry grid
    y = g.means[:, 1].reshape(328, 128)
    x = g.means[:, 0].reshape(328, 128)
    inner = slice(1, -1)
    torch.testing.assert_close(y[:, inner], elevation_to_y(10.0 * x[:, inner]))
    y.sum().backward()
    # Each coarse cell gets the weight of the fine cells it feeds: 4 in total on average.
    torch.testing.assert_close(h.grad.sum(), torch.tensor(-n / 100.0, dtype=torch.float64))


def test_from_elevation_batched_and_on_gaussian_grid():
    h = torch.randn(2, 328, 128)  # already on the Gaussian grid of the cpu preset
    sh = torch.randn(2, 328 * 128, 4, 3)
    g = GridGaussians.from_elevation(h, sh)
    assert g.means.shape == (2, 328 * 128, 3) and g.opacities.shape == (2, 328 * 128)
    torch.testing.assert_close(g.means[1, :, 1], elevation_to_y(h[1]).flatten())
    with pytest.raises(ValueError, match="refinement"):
        GridGaussians.from_elevation(h, torch.zeros(1000, 4, 3))


def test_to_detach_len():
    g, _ = road_scene("cpu")
    sh = g.sh.clone().requires_grad_()
    g2 = GridGaussians(g.means, g.quats, g.scales, g.opacities, sh, g.grid).to(torch.float64)
    assert g2.means.dtype == torch.float64 and g2.sh.requires_grad
    assert not g2.detach().sh.requires_grad and len(g2) == len(g)


def test_opencv_helper():
    K = np.array([[100.0, 0, 40.0], [0, 90.0, 30.0], [0, 0, 1]])
    out = opencv_to_pixel_centre_K(K)
    assert out[0, 2] == 40.5 and out[1, 2] == 30.5 and out[0, 0] == 100.0
    assert K[0, 2] == 40.0  # not modified in place
    Kt = opencv_to_pixel_centre_K(torch.tensor(np.stack([K, K])))
    assert torch.all(Kt[:, 0, 2] == 40.5)


def test_render_road_with_rsrd_camera():
    """The ROI road covers roughly rows 80-400 of the 960x528 RSRD image (here at 1/8)."""
    g, cam = road_scene("cpu", image_scale=0.125)
    with torch.no_grad():
        rgb, alpha = g.render(cam, backend="cpu")
        both, alpha2 = g.render(cam, view="stereo", backend="cpu")
    assert rgb.shape == (cam.height, cam.width, 3) and both.shape == (2, cam.height, cam.width, 3)
    torch.testing.assert_close(both[0], rgb)
    rows = torch.nonzero((alpha > 0.5).any(dim=1))[:, 0] / 0.125
    assert 60 < rows.min() < 110 and 370 < rows.max() < 430, (rows.min(), rows.max())
    # The right camera sees the road shifted left by the disparity f B / z.
    cols_l = torch.nonzero(alpha[int(250 * 0.125)] > 0.5)[:, 0].float().mean()
    cols_r = torch.nonzero(alpha2[1, int(250 * 0.125)] > 0.5)[:, 0].float().mean()
    assert cols_r < cols_l


def test_backends_listed():
    b = available_backends()
    assert b[:2] == ["torch", "cpu"] and (("gsplat" in b) == torch.cuda.is_available())


# -------------------------------------------------------------------------------- PLY


def _scene(n=50, degree=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    return GridGaussians(
        means=torch.randn(n, 3, generator=g), quats=torch.randn(n, 4, generator=g),
        scales=torch.rand(n, 3, generator=g) * 0.1 + 1e-3,
        opacities=torch.rand(n, generator=g) * 0.98 + 0.01,
        sh=torch.randn(n, (degree + 1) ** 2, 3, generator=g))


@pytest.mark.parametrize("degree", [0, 1, 3])
def test_ply_round_trip(tmp_path, degree):
    g = _scene(degree=degree)
    save_ply(tmp_path / "out.ply", g)
    back = load_ply(tmp_path / "out.ply")
    for name in ("means", "quats", "scales", "opacities", "sh"):
        torch.testing.assert_close(getattr(back, name), getattr(g, name), rtol=1e-5, atol=1e-6,
                                   msg=name)
    assert not list(tmp_path.glob(".*.tmp"))  # written atomically


def test_ply_layout_is_standard_3dgs(tmp_path):
    g = _scene(n=3, degree=1)
    g.sh = torch.arange(3 * 4 * 3, dtype=torch.float32).reshape(3, 4, 3)  # sh[n, k, c]
    save_ply(tmp_path / "a.ply", g)
    v = PlyData.read(str(tmp_path / "a.ply"))["vertex"]
    names = [p.name for p in v.properties]
    assert names == (["x", "y", "z", "f_dc_0", "f_dc_1", "f_dc_2"]
                     + [f"f_rest_{i}" for i in range(9)]
                     + ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2",
                        "rot_3"])
    assert all(p.val_dtype in ("f4", "float32", "float") for p in v.properties)
    # f_rest is channel-major: all R coefficients (k = 1..3), then G, then B.
    rest = np.stack([v[f"f_rest_{i}"] for i in range(9)], axis=-1)
    np.testing.assert_array_equal(rest[0], [3, 6, 9, 4, 7, 10, 5, 8, 11])
    op = g.opacities.numpy()
    np.testing.assert_allclose(v["opacity"], np.log(op / (1 - op)), rtol=1e-4)
    np.testing.assert_allclose(v["scale_1"], np.log(g.scales[:, 1].numpy()), rtol=1e-5)
    np.testing.assert_allclose(v["rot_0"], g.quats[:, 0].numpy())


def test_ply_opaque_and_render_equivalence(tmp_path):
    """Opacity 1.0 (the grid Gaussians') survives as a finite logit, and the re-loaded
    Gaussians render the same image."""
    g, cam = road_scene("cpu", image_scale=0.0625)
    save_ply(tmp_path / "road.ply", g)
    back = load_ply(tmp_path / "road.ply")
    assert torch.isfinite(back.opacities).all() and back.opacities.min() > 0.9999
    with torch.no_grad():
        a, _ = g.render(cam, backend="cpu")
        b, _ = back.render(cam, backend="cpu")
    torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-3)


def test_ply_errors(tmp_path):
    with pytest.raises(ValueError, match="one scene"):
        save_ply(tmp_path / "b.ply", GridGaussians(*(t[None] for t in (
            torch.zeros(2, 3), torch.zeros(2, 4), torch.ones(2, 3), torch.ones(2),
            torch.zeros(2, 1, 3)))))
    bad = tmp_path / "bad.ply"
    from plyfile import PlyElement
    PlyData([PlyElement.describe(np.zeros(2, dtype=[("x", "f4")]), "vertex")]).write(str(bad))
    with pytest.raises(ValueError, match="missing"):
        load_ply(bad)

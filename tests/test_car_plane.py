"""The car plane (elevation baseline) and the plane warp (novel-view baseline).

Expected planes are built from the road in ENU and the INS/calibration chain, not from
``R_l2c e_z``; warps are scored against the independent ray-casting renderer.
"""

import numpy as np
import pytest
import torch

from bevgs.data.synth.raycast import render
from bevgs.data.synth.scene import Appearance, RoadScene
from bevgs.frames import (GEOMETRY_GRID, HALF_PI, REF_PLANE_Y, RSRD_DEG2RAD, StereoCamera, backproject,
                          decompose_zxy, ins_pose, ins_rotation, project, rot_x, rot_y, rot_z, transform,
                          vert2cam)
from bevgs.model.warp import warp_through_plane, warp_views
from bevgs.plane.car import CarPlane, car_plane_elevation, plane_elevation

W, H = 480, 264
K = np.array([[500.0, 0.0, 249.0], [0.0, 500.0, 130.0], [0.0, 0.0, 1.0]])
BASELINE = 0.12
PITCH, ROLL = np.deg2rad(19.0), np.deg2rad(1.0)


def calibration_R(mount_pitch, mount_roll=0.0, mount_yaw=0.0):
    """LiDAR -> left camera rotation built like the synthetic generator's calibration."""
    return rot_x(mount_pitch + HALF_PI) @ rot_y(mount_roll) @ rot_z(mount_yaw)


def record_for(R_cur2enu):
    """An INS record (degrees, RSRD's factor; yaw modulo a turn) of a body attitude."""
    z, x, y = decompose_zxy(R_cur2enu)
    return {"yaw": (z / RSRD_DEG2RAD) % (2 * np.pi / RSRD_DEG2RAD), "pitch": x / RSRD_DEG2RAD,
            "roll": y / RSRD_DEG2RAD}


# ------------------------------------------------------------- the car plane


def test_level_car_is_the_reference_plane():
    assert np.array_equal(CarPlane(np.array([0.0, -1.0, 0.0])).elevation_map(), np.zeros((164, 64), np.float32))
    R_vert2cam = vert2cam(0.3, 0.02)
    R_l2c = R_vert2cam @ rot_x(np.pi / 2)  # car up (LiDAR z) exactly vertical
    plane = CarPlane.from_calibration(R_l2c, R_vert2cam)
    ele = plane.elevation_map()
    assert ele.shape == GEOMETRY_GRID.shape and ele.dtype == np.float32
    np.testing.assert_allclose(ele, 0.0, atol=1e-9)


def expected_y(grade, heading, R_l2c, R_cur2enu, R_vert2cam, height, x, z):
    """Vertical-frame y of the road under (x, z): the road in ENU rises by ``grade`` along
    the heading; the camera sits ``height`` above the contact point (ENU origin) along the
    body's up axis. Each vertical line (x, ., z) is mapped to ENU and cut with the road."""
    forward = rot_z(heading) @ np.array([0.0, 1.0, 0.0])
    centre = height * (R_cur2enu @ np.array([0.0, 0.0, 1.0]))
    enu_from_vert = (R_l2c @ R_cur2enu.T).T @ R_vert2cam

    def road(y):  # up minus road height, at vertical-frame (x, y, z)
        P = centre + np.stack([x, np.full_like(x, y), z], -1) @ enu_from_vert.T
        return P[..., 2] - grade * (P @ forward)

    f0, f1 = road(0.0), road(1.0)
    return -f0 / (f1 - f0)  # road() is linear in y


@pytest.mark.parametrize("grade", [0.0, 0.06, -0.04])
@pytest.mark.parametrize("mount", [(0.0, 0.0), (0.4, -0.8)])
def test_graded_road_gives_the_exact_ramp(grade, mount):
    R_l2c = calibration_R(np.deg2rad(19.3), *np.deg2rad(mount))
    heading = np.deg2rad(200.0)  # RSRD yaw in [pi, 2pi]: shifted by -2pi on reading
    R_cur2enu = rot_z(heading) @ rot_x(np.arctan(grade))  # the car pitched by the grade
    record = record_for(R_cur2enu)
    _, _, R_vert2cam, R_read = ins_pose(record, R_l2c)
    np.testing.assert_allclose(R_read, R_cur2enu, atol=1e-12)

    height = 1.13
    plane = CarPlane.from_calibration(R_l2c, R_vert2cam, height)
    x, z = GEOMETRY_GRID.centres()
    y_exp = expected_y(grade, heading, R_l2c, R_cur2enu, R_vert2cam, height, x, z)
    np.testing.assert_allclose(100 * plane.y_at(x, z), 100 * y_exp, atol=1e-6)  # cm
    np.testing.assert_allclose(plane.elevation_map(), 100 * (REF_PLANE_Y - y_exp), atol=1e-5)
    if mount == (0.0, 0.0):
        # the ramp itself, up to RSRD's 1.5708 for pi/2 (vertical frame 3.7 urad off gravity)
        ramp = 100 * (REF_PLANE_Y - height * np.hypot(1.0, grade)) + 100 * grade * z
        np.testing.assert_allclose(plane.elevation_map(), ramp, atol=5e-3)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_torch_batch_equals_numpy(dtype):
    rng = np.random.default_rng(3)
    R_l2c = np.stack([calibration_R(*np.deg2rad(rng.uniform([17, -1, -2], [21, 1, 2]))) for _ in range(4)])
    R_v2c = np.stack([vert2cam(*np.deg2rad(rng.uniform([15, -2], [22, 2]))) for _ in range(4)])
    heights = rng.uniform(1.05, 1.15, 4)
    ref = np.stack([CarPlane.from_calibration(a, b, h).elevation_map() for a, b, h in zip(R_l2c, R_v2c, heights)])
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    got = car_plane_elevation(t(R_l2c), t(R_v2c), t(heights))
    assert got.shape == (4, 164, 64) and got.dtype == dtype
    tol = 1e-6 if dtype == torch.float64 else 2e-3
    np.testing.assert_allclose(got.double().numpy(), ref, atol=tol)
    ref11 = np.stack([CarPlane.from_calibration(a, b).elevation_map() for a, b in zip(R_l2c, R_v2c)])
    np.testing.assert_allclose(car_plane_elevation(t(R_l2c), t(R_v2c)).double().numpy(), ref11, atol=tol)


@pytest.mark.parametrize("n, message", [([0.0, -1.0, np.nan], "not finite"), ([0.0, -2.0, 0.0], "unit vector"),
                                        ([0.0, 1.0, 0.0], "point up"), ([0.0, -1.0], "shape")])
def test_bad_normal_is_refused(n, message):
    with pytest.raises(ValueError, match=message):
        CarPlane(np.array(n))


def test_bad_inputs_are_refused():
    with pytest.raises(ValueError, match="height"):
        CarPlane(np.array([0.0, -1.0, 0.0]), height=0.0)
    with pytest.raises(ValueError, match="not finite"):
        CarPlane.from_calibration(np.full((3, 3), np.nan), np.eye(3))
    with pytest.raises(ValueError, match="rotations"):
        CarPlane.from_calibration(2 * np.eye(3), np.eye(3))
    with pytest.raises(ValueError, match="unit"):
        plane_elevation(torch.tensor([[0.0, -1.1, 0.0]]), 1.1)
    img = torch.zeros(3, 8, 8)
    with pytest.raises(ValueError, match="finite"):
        warp_through_plane(img, torch.tensor(K), torch.eye(3), torch.eye(4),
                           (torch.tensor([[0.0, -1.0, float("inf")]]), 1.1))
    with pytest.raises(ValueError, match="unit"):
        warp_through_plane(img, torch.tensor(K), torch.eye(3), torch.eye(4), (torch.tensor([[0.0, -0.9, 0.0]]), 1.1))


# ------------------------------------------------------------------ the warp


def flat_road_renders():
    """Noise-free renders of a flat road: left, right (baseline 0.12 m) and the left
    camera 1 m further along the road; road frame X right, Y forward, Z up."""
    gen = torch.Generator().manual_seed(0)
    look = Appearance(albedo=(0.35, 0.34, 0.33), aggregate=0.3, grain=0.004, tone_var=0.1,
                      sun_dir=np.array([0.3, 0.2, 0.93]), sun=1.0, ambient=0.4, sky=(0.6, 0.7, 0.85),
                      shadow_amount=0.0, shadow_period=1.0, gain=1.0, white_balance=(1.0, 1.0, 1.0),
                      noise_std=0.0, blur_sigma=0.0, markings=[])
    scene = RoadScene(-3.0, 0.0, 8, 8, (0.0, 0.0, 0.0), look, gen)
    scene.finalise()
    R = calibration_R(PITCH, ROLL)  # cam_from_road; a level body whose LiDAR axes are the road's
    centre = np.array([0.0, 0.0, REF_PLANE_Y])
    shot = lambda c: torch.tensor(render(scene, K, R, c, W, H, 2, 1.0, gen)).permute(2, 0, 1).float() / 255  # noqa: E731
    images = {"left": shot(centre), "right": shot(centre + R.T @ np.array([BASELINE, 0.0, 0.0])),
              "next": shot(centre + np.array([0.0, 1.0, 0.0]))}
    return R, images


@pytest.fixture(scope="module")
def flat_road():
    return flat_road_renders()


def psnr(a, b, valid):
    mse = float(((a - b) ** 2).mean(0)[valid].mean())
    return -10 * np.log10(mse)


def warp(images, viewmat, plane):
    return warp_through_plane(images["left"], torch.tensor(K), torch.tensor(vert2cam(PITCH, ROLL)),
                              torch.tensor(viewmat), plane)


def test_right_view_warp_matches_the_renderer(flat_road):
    R, images = flat_road
    R_vert2cam = vert2cam(PITCH, ROLL)
    plane = CarPlane.from_calibration(R, R_vert2cam)  # level body: the car plane is the road
    cam = StereoCamera(K, R_vert2cam, BASELINE, W, H)
    img, valid = warp(images, cam.viewmat_right(), plane)
    assert img.shape == (3, H, W) and valid.shape == (H, W) and valid.dtype == torch.bool
    assert valid.float().mean() > 0.10
    assert (img[:, ~valid] == 0).all()
    score = psnr(img, images["right"], valid)
    print(f"right-view warp PSNR {score:.2f} dB over {float(valid.float().mean()):.1%} of the image")
    assert score >= 35.0
    assert psnr(images["left"], images["right"], valid) < score - 10  # the warp is what scores


def test_next_frame_warp_matches_the_renderer(flat_road):
    R, images = flat_road
    R_vert2cam = vert2cam(PITCH, ROLL)
    cam = StereoCamera(K, R_vert2cam, BASELINE, W, H)
    T_rel = -(R @ np.array([0.0, 1.0, 0.0]))  # p_next = p_cur + T_rel: 1 m along road Y
    img, valid = warp(images, cam.viewmat_other(np.eye(3), T_rel), CarPlane.from_calibration(R, R_vert2cam))
    assert valid.float().mean() > 0.10
    score = psnr(img, images["next"], valid)
    print(f"next-frame warp PSNR {score:.2f} dB over {float(valid.float().mean()):.1%} of the image")
    assert score >= 30.0


def test_warp_samples_where_numpy_projects():
    """A coordinate image (u, v ramps; bilinear is exact on them) warped through a graded
    plane returns each valid pixel's source coordinates, checked against frames' NumPy
    back-projection and projection; the valid mask against the same conditions."""
    Hs, Ws = 60, 100
    Ks = np.array([[80.0, 0.0, 49.0], [0.0, 80.0, 20.0], [0.0, 0.0, 1.0]])
    R_v2c = vert2cam(np.deg2rad(18.0), np.deg2rad(-1.5))
    plane = CarPlane.from_calibration(calibration_R(np.deg2rad(19.0), 0.01, -0.02) @ rot_x(0.03), R_v2c, 1.08)
    cam = StereoCamera(Ks, R_v2c, 0.3, Ws, Hs)
    V = cam.viewmat_right()
    v, u = np.meshgrid(np.arange(Hs, dtype=float), np.arange(Ws, dtype=float), indexing="ij")
    coords = torch.tensor(np.stack([u / (Ws - 1), v / (Hs - 1), np.zeros_like(u)]), dtype=torch.float32)
    img, valid = warp_through_plane(coords, torch.tensor(Ks), torch.tensor(R_v2c), torch.tensor(V), plane)

    # NumPy reference
    d = backproject(Ks, np.stack([u, v], -1)) @ V[:3, :3]  # vertical-frame directions
    c = -V[:3, :3].T @ V[:3, 3]
    s = (-plane.height - plane.n @ c) / (d @ plane.n)
    P = c + s[..., None] * d
    uv, depth = project(Ks, transform(cam.viewmat_left(), P))
    g = GEOMETRY_GRID
    ref_valid = ((s > 0) & (P[..., 0] >= g.x_min) & (P[..., 0] <= g.x_max) & (P[..., 2] >= g.z_min)
                 & (P[..., 2] <= g.z_max) & (depth > 0) & (uv[..., 0] >= 0) & (uv[..., 0] <= Ws - 1)
                 & (uv[..., 1] >= 0) & (uv[..., 1] <= Hs - 1))
    assert ref_valid.mean() > 0.1
    np.testing.assert_array_equal(valid.numpy(), ref_valid)
    got = np.stack([img[0].double().numpy() * (Ws - 1), img[1].double().numpy() * (Hs - 1)], -1)
    np.testing.assert_allclose(got[ref_valid], uv[ref_valid], atol=1e-3)


@pytest.mark.slow
def test_warp_views_batches_the_single_warp(flat_road):
    R, images = flat_road
    R_v2c = vert2cam(PITCH, ROLL)
    T_rel = -(R @ np.array([0.0, 1.0, 0.0]))
    f32 = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    batch = {"image": torch.stack([images["left"], images["left"].flip(-1)]), "K": f32([K, K]),
             "R_vert2cam": f32([R_v2c, R_v2c]), "R_l2c": f32([R, R]), "baseline": f32([BASELINE, 0.2]),
             "next_R": f32([np.eye(3), np.eye(3)]), "next_T": f32([T_rel, T_rel])}
    rgb, valid = warp_views(batch, views=("right", "next"))
    assert rgb.shape == (2, 2, 3, H, W) and valid.shape == (2, 2, H, W)
    plane = CarPlane.from_calibration(R, R_v2c)
    for i, b in enumerate([BASELINE, 0.2]):
        cam = StereoCamera(K, R_v2c, b, W, H)
        for j, V in enumerate([cam.viewmat_right(), cam.viewmat_other(np.eye(3), T_rel)]):
            one, ok = warp_through_plane(batch["image"][i], torch.tensor(K), torch.tensor(R_v2c),
                                         torch.tensor(V), plane)
            assert (ok == valid[i, j]).float().mean() > 0.999  # float32 batch inputs: rare edge flips
            both = ok & valid[i, j]
            torch.testing.assert_close(rgb[i, j][:, both], one[:, both], atol=2e-3, rtol=0)
    with pytest.raises(KeyError, match="R_l2c"):
        warp_views({k: v for k, v in batch.items() if k != "R_l2c"})
    with pytest.raises(ValueError, match="unknown view"):
        warp_views(batch, views=("up",))

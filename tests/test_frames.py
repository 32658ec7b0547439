"""The one definition of grids, cameras and poses."""

import numpy as np
import pytest

from bevgs import frames as F


def test_geometry_grid_matches_spec():
    g = F.GEOMETRY_GRID
    assert g.shape == (164, 64)
    assert g.z_centres()[0] == pytest.approx(7.065) and g.z_centres()[1] == pytest.approx(7.035)
    assert g.x_centres()[0] == pytest.approx(-0.985) and g.x_centres()[63] == pytest.approx(0.905)
    assert g.refined(4).shape == (656, 256) and g.refined(8).shape == (1312, 512)


def test_cell_index_inverts_centres_and_rejects_outside():
    g = F.GEOMETRY_GRID
    x, z = g.centres()
    row, col, inside = g.cell_index(x, z)
    assert inside.all()
    assert (row == np.arange(164)[:, None]).all() and (col == np.arange(64)[None]).all()
    _, _, inside = g.cell_index(np.array([-1.01, 0.93, 0.0, 0.0]), np.array([3.0, 3.0, 2.15, 7.09]))
    assert not inside.any()


def test_elevation_y_conversion():
    assert F.y_to_elevation(1.1) == pytest.approx(0.0)
    assert F.y_to_elevation(1.0) == pytest.approx(10.0)
    assert F.elevation_to_y(F.y_to_elevation(1.234)) == pytest.approx(1.234)


@pytest.mark.parametrize("seed", range(5))
def test_ins_angles_round_trip_through_the_pose_formula(seed):
    rng = np.random.default_rng(seed)
    R_l2c = F.rot_x(np.deg2rad(19) + F.HALF_PI) @ F.rot_y(0.004) @ F.rot_z(-0.01)
    pitch, roll = np.deg2rad(rng.uniform(16, 22)), np.deg2rad(rng.uniform(-2, 2))
    yaw, p_deg, r_deg = F.ins_angles_for_camera(pitch, roll, rng.uniform(-np.pi, np.pi), R_l2c)
    assert 0 <= yaw < 360
    p, r, R_vert2cam, _ = F.ins_pose({"yaw": yaw, "pitch": p_deg, "roll": r_deg}, R_l2c)
    assert abs(p - pitch) < 1e-9 and abs(r - roll) < 1e-9
    assert np.allclose(R_vert2cam @ F.cam2vert(p, r), np.eye(3))


def test_vert2cam_looks_down_at_the_road():
    """Positive pitch tilts the camera down: the ROI lands in the lower-middle of the image."""
    K = np.array([[1000.0, 0, 498], [0, 1000.0, 260], [0, 0, 1]])
    cam = F.StereoCamera(K, F.vert2cam(np.deg2rad(19), 0.0), 0.12, 960, 528)
    uv, d = cam.project_vertical(np.array([[0.0, 1.1, 2.16], [0.0, 1.1, 7.08]]))
    assert (d > 0).all()
    assert 260 < uv[0, 1] < 528 and 0 < uv[1, 1] < uv[0, 1]
    uv_r, _ = cam.project_vertical(np.array([[0.0, 1.1, 4.0]]), right=True)
    uv_l, _ = cam.project_vertical(np.array([[0.0, 1.1, 4.0]]))
    assert uv_r[0, 0] < uv_l[0, 0]  # the right camera sees points further left (positive disparity)


def test_lla_enu_round_trip():
    ref = (121.2, 31.05, 12.0)
    for enu in ([3.0, 40.0, 0.2], [-250.0, 17.5, -1.0], [0.0, 0.0, 0.0]):
        lla = F.enu_to_lla(np.array(enu), *ref)
        assert np.allclose(F.lla_to_enu(*lla, *ref), enu, atol=1e-7)


def test_relative_pose_composes_two_known_poses():
    rng = np.random.default_rng(0)
    R_l2c = F.rot_x(1.9) @ F.rot_z(0.02)
    T_l2c = np.array([0.05, -0.3, -0.1])
    R_ref, R_cur = F.rot_z(0.3) @ F.rot_x(0.01), F.rot_z(0.32) @ F.rot_y(-0.02)
    pos_ref, pos_cur = np.zeros(3), np.array([0.4, 2.1, 0.03])  # INS origins in ENU
    p_cur = rng.normal(size=3)
    world = R_cur @ np.linalg.solve(R_l2c, p_cur - T_l2c) + pos_cur  # current camera -> ENU
    p_ref = R_l2c @ (R_ref.T @ (world - pos_ref)) + T_l2c
    R, T = F.relative_pose(R_l2c, T_l2c, R_ref, R_cur, pos_cur - pos_ref)
    assert np.allclose(R @ p_cur + T, p_ref)


def test_scale_intrinsics_matches_resized_pixels():
    K = np.array([[1000.0, 0, 498.2], [0, 1000.0, 259.5], [0, 0, 1]])
    p = np.array([[0.3, 0.9, 4.0]])
    uv, _ = F.project(K, p)
    uv_half, _ = F.project(F.scale_intrinsics(K, 0.5), p)
    assert np.allclose(uv_half, (uv + 0.5) * 0.5 - 0.5)

"""The road's pitch from lane markings (bevgs.model.lane_pitch), on images rendered here of a
planar road with straight stripes whose tilt against the car plane is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID, REF_PLANE_Y
from bevgs.model.lane_pitch import LanePitch, lane_pitch

H, W = 528, 960
K = torch.tensor([[1000.0, 0.0, 480.0], [0.0, 1000.0, 200.0], [0.0, 0.0, 1.0]])
PITCH = math.radians(18.0)  # the camera looks down at the road


def camera():
    """(R_vert2cam, R_l2c) of a level car: the car's up axis is the vertical frame's."""
    c, s = math.cos(PITCH), math.sin(PITCH)
    R_vert2cam = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    up_cam = R_vert2cam @ torch.tensor([0.0, -1.0, 0.0])
    # any mount whose third column is the car's up axis in the camera frame
    a = torch.tensor([1.0, 0.0, 0.0])
    b = torch.linalg.cross(up_cam, a)
    return R_vert2cam, torch.stack([a, b / b.norm(), up_cam], 1)


def render(tilt_cm_per_m: float, stripes=(-0.8, 0.7), width=0.15, yaw=0.02, seed=0) -> torch.Tensor:
    """[3, H, W]: the road y = h - tilt z / 100 (elevation tilt z cm above the car plane y = h)
    seen by ``camera()``; grey asphalt with noise, bright stripes x = x_i + yaw z."""
    R_vert2cam, _ = camera()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.linalg.inv(K.double().numpy()) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    d = R_vert2cam.double().numpy().T @ rays  # vertical frame
    dy, dz = d[1], d[2]
    denom = dy + tilt_cm_per_m / 100.0 * dz
    s = np.where(denom > 1e-6, REF_PLANE_Y / np.maximum(denom, 1e-6), np.inf)
    x, z = s * d[0], s * dz
    paint = np.zeros(u.size, dtype=bool)
    for xc in stripes:
        paint |= np.abs(x - (xc + yaw * z)) < width / 2
    rng = np.random.default_rng(seed)
    grey = np.where(np.isfinite(s), np.where(paint, 0.8, 0.3), 0.6) + rng.normal(0, 0.02, u.size)
    return torch.from_numpy(np.clip(grey, 0, 1).reshape(1, H, W).repeat(3, 0).astype(np.float32))


@pytest.mark.parametrize("tilt", [-0.6, 0.0, 0.5])
def test_two_markings_give_the_roads_tilt_against_the_car_plane(tilt):
    R_vert2cam, R_l2c = camera()
    lp = lane_pitch(render(tilt), K, R_vert2cam, R_l2c)
    assert lp.found and len(lp.lines) == 2
    assert lp.tilt_cm_per_m == pytest.approx(tilt, abs=0.1)
    assert 0 < lp.se_cm_per_m < 0.1
    # the lines' slopes: the yaw, splayed by the tilt (x tilt / 100 h)
    for line in lp.lines:
        assert line.b == pytest.approx(0.02 + line.x_ref * tilt / (100 * REF_PLANE_Y), abs=0.004)


def test_the_correction_is_the_shrunk_tilt_times_distance():
    R_vert2cam, R_l2c = camera()
    lp = lane_pitch(render(0.5, stripes=(-0.9, 0.1, 0.9)), K, R_vert2cam, R_l2c)
    assert len(lp.lines) == 3
    z = np.asarray(GEOMETRY_GRID.centres()[1])
    shrunk = lp.shrunk(0.3)
    assert shrunk == pytest.approx(lp.tilt_cm_per_m * 0.09 / (0.09 + lp.se_cm_per_m ** 2))
    assert 0 < shrunk < lp.tilt_cm_per_m
    np.testing.assert_allclose(lp.correction(prior_cm_per_m=0.3), shrunk * z)
    # a tight prior keeps the car plane
    assert abs(lp.shrunk(1e-4)) < 1e-3


@pytest.mark.parametrize("stripes", [(), (0.3,)])
def test_fewer_than_two_markings_say_nothing(stripes):
    R_vert2cam, R_l2c = camera()
    lp = lane_pitch(render(0.5, stripes=stripes), K, R_vert2cam, R_l2c)
    assert not lp.found and lp.se_cm_per_m is None
    assert len(lp.lines) == len(stripes)
    assert lp.shrunk() == 0.0 and not lp.correction().any()


def test_nothing_found_is_an_empty_result():
    lp = LanePitch(None, None, ())
    assert not lp.found and lp.correction().shape == GEOMETRY_GRID.shape

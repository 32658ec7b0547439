"""The ``rest`` pose model: a car whose wheels rest on the road carries the rig."""

import json

import numpy as np
import pytest
import torch

from bevgs import frames as F
from bevgs.data.synth import (SynthConfig, calibration_for, ins_record, make_sequence, random_appearance,
                              write_dataset)
from bevgs.data.synth.features import add_speed_hump
from bevgs.data.synth.poses import FOOTPRINT, SUSPENSION_SIGMAS, DrivePath, footprint_plane, rest_poses
from bevgs.data.synth.scene import DETAIL_RES, RoadScene
from bevgs.data.synth.truth import frame_ground_truth
from bevgs.plane.car import CarPlane


def _road(base=(0.0, 0.0, 0.0), hump_at=None):
    """A road of the given (cross-fall, grade, curvature), optionally with one speed hump."""
    rng = np.random.default_rng(0)
    scene = RoadScene(-3.0, -4.0, 600, 2500, base, random_appearance(rng, "rsrd"), torch.Generator().manual_seed(0))
    if hump_at is not None:
        add_speed_hump(scene, np.random.default_rng(1), hump_at)
    scene.finalise()
    return scene


def _poses(scene, cfg, n=6, speed=5.0, seed=0, path=DrivePath(0.1, 0.0, 20.0)):
    calib = calibration_for(0, cfg.seed, cfg)
    return rest_poses(scene, np.random.default_rng(seed), cfg, calib, path, speed, n, "20230317"), calib


def _angle(a, b):
    return float(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1)))


@pytest.mark.parametrize("base", [(0.0, 0.0, 0.0), (0.02, -0.015, 3e-4), (-0.025, 0.02, -3e-4)])
def test_without_suspension_the_body_rests_on_the_footprint_plane(base):
    scene = _road(base)
    poses, _ = _poses(scene, SynthConfig(suspension=False))
    for p in poses:
        up = p.body_from_road[2]  # the body's z axis in the road frame
        gx, gy = scene.base_gradient(p.centre[0], p.centre[1])  # planar road: the plane is the road
        assert _angle(up, np.array([-gx, -float(gy), 1.0])) < 2e-5


def test_without_suspension_the_body_up_is_the_plane_normal_over_a_speed_hump():
    scene = _road((0.01, 0.01, 0.0), hump_at=1.5)
    cfg = SynthConfig(suspension=False)
    path = DrivePath(0.1, 0.2, 20.0)
    poses, _ = _poses(scene, cfg, n=4, speed=1.0, path=path)
    for p in poses:
        up = p.body_from_road[2]
        ground = p.centre - cfg.camera_height * up
        g, frame = footprint_plane(scene, float(ground[0]), float(ground[1]), float(np.arctan(path.dx_dy(ground[1]))))
        np.testing.assert_allclose(frame[:, 2], up, atol=1e-9)
        np.testing.assert_allclose(g, ground, atol=1e-9)


def test_with_suspension_the_body_tilts_and_bounces_within_the_noise():
    scene = _road((0.01, 0.01, 0.0))
    cfg = SynthConfig()
    poses, _ = _poses(scene, cfg, n=40)
    sig = np.hypot(SUSPENSION_SIGMAS["pitch_deg"], SUSPENSION_SIGMAS["roll_deg"])
    tilts = np.array([np.rad2deg(_angle(p.body_from_road[2], np.array([-0.01, -0.01, 1.0]))) for p in poses])
    assert tilts.max() < 4.5 * sig and tilts.mean() > 0.3 * sig  # moves, by tenths of a degree
    bounce = np.array([p.height_offset for p in poses])
    assert np.abs(bounce).max() < 4.5 * SUSPENSION_SIGMAS["bounce_m"] and bounce.std() > 1e-3


@pytest.mark.parametrize("height", [1.1, 1.45])
def test_the_camera_is_the_nominal_height_above_the_road_under_it(height):
    scene = _road((0.02, -0.012, 0.0))
    cfg = SynthConfig(suspension=False, camera_height=height)
    poses, _ = _poses(scene, cfg)
    n = np.array([-0.02, 0.012, 1.0]) / np.sqrt(1 + 0.02 ** 2 + 0.012 ** 2)
    for p in poses:
        plane_z = float(scene.base_height(torch.tensor(p.centre[0]), torch.tensor(p.centre[1])))
        distance = (p.centre[2] - plane_z) * n[2]  # perpendicular distance to the plane
        assert distance == pytest.approx(height, abs=2e-6)
    # with suspension the offset from the nominal height is the (recorded) bounce
    poses, _ = _poses(scene, SynthConfig(camera_height=height), seed=3)
    for p in poses:
        plane_z = float(scene.base_height(torch.tensor(p.centre[0]), torch.tensor(p.centre[1])))
        d = (p.centre[2] - plane_z) * n[2]
        tilt = _angle(p.body_from_road[2], n)  # the camera is (height + bounce) along the tilted up axis
        assert d == pytest.approx((height + p.height_offset) * np.cos(tilt), abs=1e-6)


def test_a_speed_hump_under_the_front_of_the_car_pitches_it():
    cfg = SynthConfig(suspension=False)
    level, _ = _poses(_road(), cfg, n=1, speed=0.0)
    humped, _ = _poses(_road(hump_at=0.9), cfg, n=1, speed=0.0)  # under the front half of the 3 m footprint
    nose_up = np.rad2deg(np.arcsin(humped[0].body_from_road[1] @ np.array([0.0, 0.0, 1.0])))
    assert np.rad2deg(np.arcsin(level[0].body_from_road[1][2])) == pytest.approx(0.0, abs=1e-4)
    assert nose_up > 0.2  # a 2-8 cm hump a metre ahead lifts the nose by tenths of a degree
    assert humped[0].pitch < level[0].pitch  # and the camera looks less far down


@pytest.mark.parametrize("grade", [0.015, -0.02])
def test_gt_of_a_graded_road_is_a_ramp_of_that_grade(grade):
    scene = _road((0.0, grade, 0.0))
    poses, _ = _poses(scene, SynthConfig(suspension=False), n=2)
    gt, mask, _ = frame_ground_truth(scene, poses[1], np.random.default_rng(0))
    x, z = F.GEOMETRY_GRID.centres()
    A = np.stack([np.ones(mask.sum()), x[mask], z[mask]], 1)
    (_, _, slope), *_ = np.linalg.lstsq(A, gt[mask].astype(np.float64), rcond=None)
    assert slope / 100.0 == pytest.approx(grade, rel=1e-3)  # cm per m -> grade


def test_car_plane_has_no_error_on_a_planar_graded_road_without_suspension():
    scene = _road((0.018, -0.016, 0.0))
    cfg = SynthConfig(suspension=False)
    poses, calib = _poses(scene, cfg, n=3)
    seq = make_sequence(0, SynthConfig(sequences=1, frames=1, seed=0))
    seq.scene, seq.poses = scene, poses
    for p in poses:
        rec = ins_record(seq, p, calib)
        _, _, R_vert2cam, _ = F.ins_pose(rec, calib["R"])
        gt, mask, _ = frame_ground_truth(scene, p, np.random.default_rng(0))
        plane = CarPlane.from_calibration(calib["R"], R_vert2cam, cfg.camera_height).elevation_map()
        assert np.abs(plane[mask] - gt[mask]).max() < 2e-3  # cm


def test_ins_record_is_the_body_attitude_and_recovers_the_camera_attitude():
    cfg = SynthConfig(sequences=2, frames=4, seed=21)
    for i in range(2):
        seq = make_sequence(i, cfg)
        calib = calibration_for(seq.date_index, cfg.seed, cfg)
        for p in seq.poses:
            rec = ins_record(seq, p, calib)
            pitch, roll, _, R_cur2enu = F.ins_pose(rec, calib["R"])
            np.testing.assert_allclose(R_cur2enu, F.rot_z(seq.heading) @ p.body_from_road.T, atol=1e-9)
            assert abs(pitch - p.pitch) < 1e-4 and abs(roll - p.roll) < 1e-4
            # the camera is mounted on the body by the calibration
            np.testing.assert_allclose(p.cam_from_road(), calib["R"] @ p.body_from_road, atol=1e-9)


def test_mounts_are_spread_over_the_pitch_range_across_dates():
    cfg = SynthConfig(seed=3)
    pitches = []
    for d in range(len(cfg.dates)):
        R = calibration_for(d, cfg.seed, cfg)["R"]
        a, _, _ = F.decompose_xyz(R)  # a level body: the camera's pitch is the mount's
        pitches.append(np.rad2deg(a - F.HALF_PI))
    lo, hi = cfg.pitch_range
    assert lo <= min(pitches) and max(pitches) <= hi
    assert max(pitches) - min(pitches) > 0.6 * (hi - lo)


def test_road_macro_geometry_and_camera_pitch_of_generated_sequences():
    cfg = SynthConfig(sequences=12, frames=2, seed=8)
    grades, falls, pitches = [], [], []
    for i in range(cfg.sequences):
        seq = make_sequence(i, cfg)
        grades.append(seq.scene.slope)
        falls.append(seq.scene.crossfall)
        pitches += [np.rad2deg(p.pitch) for p in seq.poses]
        assert seq.scene.y0 <= -FOOTPRINT[1] / 2  # the road under the car exists from the first frame
        assert seq.scene.y0 + seq.scene.H * DETAIL_RES > seq.poses[-1].centre[1] + 7.5
    assert 0.005 < np.abs(grades).max() <= 0.02 and 0.005 <= np.abs(falls).min() and np.abs(falls).max() <= 0.025
    assert 14.0 < min(pitches) and max(pitches) < 24.0


@pytest.mark.slow
def test_resume_with_another_pose_model_is_refused_and_old_manifests_mean_free(tmp_path):
    small = dict(sequences=1, frames=1, chunk=1, seed=5, pcd=False)
    write_dataset(tmp_path / "a", SynthConfig(pose="free", **small))
    with pytest.raises(ValueError, match=r"other settings \(pose: 'free' there, 'rest' now\)"):
        write_dataset(tmp_path / "a", SynthConfig(**small))
    # a manifest written before the pose models existed stands for the free model
    manifest = tmp_path / "a" / "synth.json"
    old = json.loads(manifest.read_text())
    for key in ("pose", "camera_height", "suspension"):
        del old[key]
    manifest.write_text(json.dumps(old))
    assert write_dataset(tmp_path / "a", SynthConfig(pose="free", **small))["rendered"] == 0
    with pytest.raises(ValueError, match="pose"):
        write_dataset(tmp_path / "a", SynthConfig(**small))
    with pytest.raises(ValueError, match="unknown pose model"):
        SynthConfig(pose="floating")


def test_another_focal_length_moves_only_the_focal_length_and_is_recorded():
    from bevgs.data.synth.writer import config_from_manifest, manifest_settings

    base, tele = SynthConfig(seed=3), SynthConfig(seed=3, focal_length=1150.0)
    for d in range(len(base.dates)):
        a, b = calibration_for(d, base.seed, base), calibration_for(d, tele.seed, tele)
        assert b["K"][0, 0] - a["K"][0, 0] == pytest.approx(150.0) and b["K"][1, 1] == b["K"][0, 0]
        assert abs(b["K"][0, 0] - 1150.0) <= 5.0
        np.testing.assert_array_equal(a["K"][:, 2], b["K"][:, 2])  # principal point, mount: the same draws
        np.testing.assert_array_equal(a["R"], b["R"])
    settings = manifest_settings(tele)
    assert settings["focal_length"] == 1150.0 and config_from_manifest(settings, 1).focal_length == 1150.0
    del settings["focal_length"]  # a manifest written before the option: the default camera
    assert config_from_manifest(settings, 1).focal_length == 1000.0
    with pytest.raises(ValueError, match="focal_length"):
        SynthConfig(focal_length=0.0)


def test_synth_takes_the_focal_length_on_the_command_line():
    import argparse

    from bevgs.commands import synth

    sub = argparse.ArgumentParser().add_subparsers()
    synth.register(sub)
    parser = sub.choices["synth"]
    assert parser.parse_args(["out", "--focal-length", "1150"]).focal_length == 1150.0
    assert parser.parse_args(["out"]).focal_length is None  # SynthConfig's default
    with pytest.raises(SystemExit):
        parser.parse_args(["out", "--focal-length", "-1"])

"""The road's tilt against the car plane from the drive's other poses (bevgs.plane.track),
on INS records written here for a car on a graded planar road, and through the commands."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from bevgs.frames import (GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y, enu_to_lla, ins_angles, ins_pose, rot_x, rot_z,
                          vert2cam)
from bevgs.config import PlaneConfig
from bevgs.plane.car import CarPlane
from bevgs.plane.track import TRACK_AHEAD_M, TrackPlane, drive_order, elevation_sd, track_plane, track_planes

#: The default priors the fits below are made with.
P = PlaneConfig()

LLA_REF = (116.3, 39.9, 50.0)
#: The calibration: a camera pitched 18 deg down on a level car, LiDAR at the camera.
R_L2C = vert2cam(math.radians(18.0), 0.0) @ LEVEL_CAR_FROM_VERTICAL
T_L2C = np.zeros(3)


def drive(grade: float, heading: float, suspension: list[float], step: float = 1.2, path: str = "dense/a",
          start: int = 0) -> list[dict]:
    """INS records of a car resting on the plane rising ``grade`` (rad) along ``heading`` (rad
    from north towards east), a frame every ``step`` m; frame k's body is pitched
    ``suspension[k]`` (rad) about its ground point on top of the road's grade."""
    along = rot_z(-heading) @ np.array([0.0, math.cos(grade), math.sin(grade)])
    out = []
    for k, d in enumerate(suspension):
        body = rot_z(-heading) @ rot_x(grade + d)  # LiDAR (x right, y forward, z up) -> ENU
        camera = (start + k) * step * along + REF_PLANE_Y * body[:, 2]
        lon, lat, alt = enu_to_lla(camera, *LLA_REF)
        yaw, pitch, roll = ins_angles(body)
        out.append({"time": f"20230317{start + k:06d}.000", "lon": lon, "lat": lat, "alt": alt * 1000.0,
                    "yaw": yaw, "pitch": pitch, "roll": roll, "path": path})
    return out


def road_elevation(record: dict, delta: float) -> np.ndarray:
    """[164, 64] cm: the road under a frame whose body is pitched ``delta`` against it (the
    car plane of the un-pitched body, in the frame's own vertical frame)."""
    _, _, R_v2c, _ = ins_pose(record, R_L2C)
    return CarPlane.from_calibration(R_L2C @ rot_x(-delta), R_v2c).elevation_map()


@pytest.mark.parametrize("delta_deg, grade, heading", [(0.3, 0.03, 0.4), (-0.2, -0.05, 2.0), (0.0, 0.0, 0.0)])
def test_the_later_poses_give_the_tilt_the_suspension_put_on_the_car_plane(delta_deg, grade, heading):
    delta = math.radians(delta_deg)
    records = drive(grade, heading, [delta] + [0.0] * 6)
    tp = track_plane(records[0], records[1:], R_L2C, T_L2C)
    assert tp.usable and tp.points == tp.ahead == 6
    # to the fit's priors (they shrink a tilt by about 2 % with six points)
    assert tp.tilt_cm_per_m == pytest.approx(-100 * math.tan(delta), abs=0.015)
    assert tp.offset_cm == pytest.approx(0.0, abs=0.05)
    # the turned mount's car plane is the road, over the whole grid
    _, _, R_v2c, _ = ins_pose(records[0], R_L2C)
    turned = CarPlane.from_calibration(tp.mount(torch.as_tensor(R_L2C)).numpy(), R_v2c).elevation_map()
    truth = road_elevation(records[0], delta)
    assert np.abs(turned - truth).max() < 0.12
    if delta_deg:
        plain = CarPlane.from_calibration(R_L2C, R_v2c).elevation_map()
        assert np.abs(plain - truth).max() > 2.0  # what it corrected


def test_a_frame_with_no_other_in_reach_keeps_its_car_plane():
    records = drive(0.02, 0.0, [0.001, 0.0, 0.0], step=6.0)
    for others in ([], records[:2]):  # none; two frames 6 and 12 m behind, beyond reach
        tp = track_plane(records[-1], others, R_L2C, T_L2C)
        assert not tp.usable and tp.tilt_cm_per_m == 0.0 and tp.offset_cm == 0.0
    R = torch.as_tensor(R_L2C)
    torch.testing.assert_close(tp.mount(R), R)


def test_frames_are_read_within_reach_ahead_and_behind():
    records = drive(0.0, 0.0, [0.0] * 25)  # a frame every 1.2 m
    ahead = track_plane(records[0], records[1:], R_L2C, T_L2C)
    assert ahead.points == ahead.ahead == int(TRACK_AHEAD_M // 1.2)
    behind = track_plane(records[10], records[:10], R_L2C, T_L2C)
    assert behind.points == int(P.track_behind_m // 1.2) and behind.ahead == 0
    # the road behind a frame pitched by its suspension shows the pitch too
    records = drive(0.03, 0.4, [0.0] * 4 + [math.radians(0.3)])
    tp = track_plane(records[-1], records[:-1], R_L2C, T_L2C)
    assert tp.points == 4 and tp.tilt_cm_per_m == pytest.approx(-100 * math.tan(math.radians(0.3)), abs=0.03)


def test_each_frame_reads_the_later_frames_of_its_own_drive():
    a = drive(0.0, 0.0, [math.radians(0.3), 0.0, 0.0], path="dense/a")
    b = drive(0.04, 1.0, [0.0, math.radians(-0.3), 0.0], path="dense/b", start=10)
    records = [a[2], b[0], a[0], b[2], a[1], b[1]]  # interleaved, out of order
    order = drive_order(records)
    assert order == {"dense/a": [2, 4, 0], "dense/b": [1, 5, 3]}

    class Cal:
        R, T = R_L2C, T_L2C

    planes = track_planes(records, lambda time: Cal)
    assert [p.points for p in planes] == [2] * 6 and [p.ahead for p in planes] == [0, 2, 2, 0, 1, 1]
    assert planes[2] == track_plane(a[0], a[1:], R_L2C, T_L2C) and planes[2].tilt_cm_per_m < -0.3
    assert planes[5] == track_plane(b[1], [b[0], b[2]], R_L2C, T_L2C) and planes[5].tilt_cm_per_m > 0.1
    past = track_planes(records, lambda time: Cal, causal=True)  # the earlier frames alone
    assert [p.points for p in past] == [2, 0, 0, 2, 1, 1] and all(p.ahead == 0 for p in past)
    assert past[5] == replace(track_plane(b[1], [b[0]], R_L2C, T_L2C), causal=True)


# ------------------------------------------------------------------ the fit's own uncertainty


def test_the_fits_sd_follows_its_covariance_over_the_grid():
    tp = TrackPlane(0.0, 0.0, 0.1, 20, 20, cov=(0.04, -0.005, 0.01), noise_cm=0.4)
    x, z = GEOMETRY_GRID.centres()
    want = np.sqrt(P.track_sd_scale ** 2 * (0.04 - 0.01 * z + 0.01 * z * z) + (P.roll_prior_cm_per_m * x) ** 2)
    np.testing.assert_allclose(tp.sd_map(), want, rtol=1e-6)
    np.testing.assert_allclose(tp.sd_map(scale=1.0), np.sqrt(0.04 - 0.01 * z + 0.01 * z * z
                                                             + (P.roll_prior_cm_per_m * x) ** 2), rtol=1e-6)
    assert replace(tp, causal=True).sd_map()[80, 32] < tp.sd_map()[80, 32]  # the past's scale is the smaller
    # with nothing in reach, the priors' spread itself
    none = track_plane(drive(0.0, 0.0, [0.0])[0], [], R_L2C, T_L2C)
    np.testing.assert_allclose(none.sd_map(), np.sqrt(P.offset_prior_cm ** 2 + (P.pitch_prior_cm_per_m * z) ** 2
                                                      + (P.roll_prior_cm_per_m * x) ** 2), rtol=1e-6)
    # a fit on one point behind, scaled up, would be less sure than no fit: it is held at the priors'
    few = drive(0.0, 0.0, [0.0, 0.0])
    one = replace(track_plane(few[1], few[:1], R_L2C, T_L2C), causal=True)
    assert one.usable and (one.sd_map() <= none.sd_map() + 1e-6).all()
    assert (one.sd_map(scale=1.0) < none.sd_map()).all()


def test_a_road_that_bends_along_the_path_makes_the_fit_less_sure():
    straight = drive(0.02, 0.3, [0.0] * 21)
    tp = track_plane(straight[0], straight[1:], R_L2C, T_L2C)
    # the same drive over a crest: each frame's camera lowered by the road's bend (cm)
    bent = [dict(r) for r in straight]
    for k, r in enumerate(bent):
        r["alt"] -= 1000.0 * 0.5 * 2e-4 * (k * 1.2) ** 2  # alt in mm; curvature 2e-4 / m
    bend = track_plane(bent[0], bent[1:], R_L2C, T_L2C)
    assert tp.noise_cm < P.track_point_noise_cm < bend.noise_cm
    sd, sd_bend = tp.sd_map(), bend.sd_map()
    assert (sd_bend > sd).all()
    # the road behind alone: the farther ahead of the points, the less sure (row 0 is the far edge)
    behind = track_plane(straight[-1], straight[-5:-1], R_L2C, T_L2C).sd_map()
    assert (np.diff(behind[:, 32]) < 0).all() and behind.mean() > sd.mean()
    assert tp.to_dict()["sd_cm"] == pytest.approx(float(np.sqrt(np.mean(sd ** 2))))


def test_the_elevation_sd_adds_the_plane_to_the_spread():
    assert elevation_sd(np.array([0.3]), np.array([0.4]))[0] == pytest.approx(0.5)
    torch.testing.assert_close(elevation_sd(torch.tensor([0.0, 1.0]), torch.tensor([2.0, 0.0])), torch.tensor([2.0, 1.0]))


# ------------------------------------------------------------------ bevgs eval --plane track


@pytest.mark.slow
def test_eval_samples_carry_the_track_tilt(synth_root):
    from bevgs.config import get_preset
    from bevgs.data.samples import open_samples
    from bevgs.plane.track_samples import TrackPlaneSamples

    cfg = get_preset("cpu")
    plain = open_samples(synth_root, cfg, "train", "geometry")
    samples = TrackPlaneSamples(plain, synth_root, "train", cfg)
    assert len(samples) == len(plain)
    used = 0
    for i in range(len(plain)):
        got, tp = samples[i], samples.planes[i]
        if tp.usable:
            used += 1
            torch.testing.assert_close(got["R_l2c"], tp.mount(plain[i]["R_l2c"].double()).float())
        else:
            torch.testing.assert_close(got["R_l2c"], plain[i]["R_l2c"])
        assert float(got["prior_offset_cm"]) == pytest.approx(tp.offset_cm)  # every frame has one (0: none)
        np.testing.assert_allclose(got["plane_sd_cm"].numpy(), tp.sd_map())
        torch.testing.assert_close(got["image"], plain[i]["image"])
    assert used == len(plain)  # every frame of the fixture's drives has another in reach
    assert samples.summary()["used"] == used and samples.summary()["mode"] == "drive"
    causal = TrackPlaneSamples(plain, synth_root, "train", cfg, causal=True)
    first = {idx[0] for idx in drive_order(causal.records).values()}
    assert {i for i, tp in enumerate(causal.planes) if not tp.usable} == first
    assert all(tp.ahead == 0 for tp in causal.planes) and causal.summary()["mode"] == "past"


@pytest.mark.slow
def test_eval_with_track_plane_reports_it_and_turns_the_car_plane_baseline(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    out = tmp_path / "ev"
    assert main(["eval", "--data", str(synth_root), "--split", "train", "--limit", "3", "--out", str(out),
                 "--plane", "track", "--no-examples"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["track_plane"]["frames"] == 3 and len(metrics["track_plane"]["per_frame"]) == 3
    assert "track plane (drive): other frames in reach on" in capsys.readouterr().out
    # the uncertainty it calibrates is the spread and the plane's sd; the spread alone beside it
    assert "track plane's sd" in metrics["uncertainty_calibration"]["uncertainty"]
    assert metrics["offset_bin_calibration"]["n_cells"] == metrics["uncertainty_calibration"]["n_cells"]
    aae = {}
    for k, flag in enumerate(([], ["--plane", "track"])):
        d = tmp_path / f"cp{k}"
        assert main(["eval", "--data", str(synth_root), "--split", "train", "--baseline", "car-plane",
                     "--out", str(d), "--no-examples", *flag]) == 0
        aae[k] = json.loads((d / "metrics.json").read_text())
    assert "moved by the drive's other poses" in aae[1]["label"]
    # the moved car plane has no spread of its own, and now the track's sd
    assert aae[0]["uncertainty_calibration"]["spearman_rho"] is None
    assert aae[1]["uncertainty_calibration"]["spearman_rho"] is not None
    assert aae[1]["aae_cm"] != aae[0]["aae_cm"]
    code = main(["eval", "--data", str(synth_root), "--baseline", "flat", "--out", str(tmp_path / "f"),
                 "--plane", "track"])
    assert code != 0 and "the 'flat' baseline reads none" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one plane at a time, whatever the spelling
        main(["eval", "--data", str(synth_root), "--plane", "lanes", "--track-plane", "--out", str(tmp_path / "g")])
    assert "not allowed with argument" in capsys.readouterr().err


def test_the_evaluation_adds_the_plane_sd_to_the_spread_and_keeps_the_spread_alone():
    from bevgs.eval.loop import evaluate

    rng = np.random.default_rng(0)
    spread = torch.rand(2, 164, 64) + 0.1
    plane_sd = torch.rand(2, 164, 64)

    class Model(torch.nn.Module):
        def forward(self, image, K, R_vert2cam):
            return {"elevation": torch.zeros(len(image), 164, 64), "uncertainty": spread[:len(image)]}

    gt = torch.as_tensor(rng.normal(size=(2, 164, 64)), dtype=torch.float32)
    batch = {"image": torch.zeros(2, 3, 8, 8), "K": torch.eye(3).expand(2, 3, 3), "R_vert2cam": torch.eye(3).expand(2, 3, 3),
             "ele_gt": gt, "valid": torch.ones(2, 164, 64, dtype=torch.bool)}
    plain = evaluate(Model(), [batch])
    assert plain.bin_calibration is None
    np.testing.assert_allclose(plain.uncertainty, spread.numpy())
    pred = evaluate(Model(), [{**batch, "plane_sd_cm": plane_sd}])
    np.testing.assert_allclose(pred.uncertainty, np.sqrt(spread.numpy() ** 2 + plane_sd.numpy() ** 2), rtol=1e-6)
    assert pred.bin_calibration.summary()["spearman_rho"] == pytest.approx(plain.calibration.summary()["spearman_rho"])
    assert pred.calibration.summary()["spearman_rho"] != pytest.approx(plain.calibration.summary()["spearman_rho"])


def test_eval_with_track_plane_refuses_a_model_without_the_car_plane_prior(synth_root, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.config import get_preset
    from bevgs.model import export_model
    from bevgs.model.bevgs import BEVGS

    cfg = get_preset("cpu")
    cfg.model.pretrained, cfg.model.geometry_prior = False, "none"
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "none.safetensors", {"name": "t"})
    code = main(["eval", "--data", str(synth_root), "--ckpt", str(path), "--out", str(tmp_path / "e"),
                 "--plane", "track", "--limit", "1"])
    assert code != 0 and "--plane track turns the car plane's mount, and this model reads none" \
        in capsys.readouterr().err


@pytest.mark.slow
def test_training_with_track_plane_gives_the_frames_the_turned_mount(synth_root, tmp_path, monkeypatch):
    import bevgs.train.geometry as geo
    from bevgs.cli import build_parser
    from bevgs.commands._args import overrides_from_args
    from bevgs.config import apply_overrides, get_preset, load_config
    from bevgs.plane.track_samples import TrackPlaneSamples

    args = build_parser().parse_args(["train", "geometry", "--data", "d", "--out", "o", "--plane", "track"])
    cfg = apply_overrides(get_preset("cpu"), overrides_from_args(args, "geometry"))
    assert cfg.train.track_plane and not get_preset("cpu").train.track_plane
    cfg.data.image_scale, cfg.model.pretrained, cfg.model.channels, cfg.model.n_anchors = 0.125, False, 8, 3
    cfg.train.epochs, cfg.train.batch_size = 1, 2
    seen = []
    real = geo.plane_samples
    monkeypatch.setattr(geo, "plane_samples", lambda *a, **k: seen.append(real(*a, **k)) or seen[-1])
    geo.train_geometry(synth_root, cfg, tmp_path / "r", val_split=None, progress=False, max_steps_per_epoch=1)
    assert len(seen) == 1 and isinstance(seen[0], TrackPlaneSamples) and seen[0].summary()["used"] > 0
    assert load_config(tmp_path / "r").train.track_plane
    # bevgs compare --plane track: an extra row for the run and for the car plane, none for the flat road
    from bevgs.cli import main

    cmp_dir = tmp_path / "cmp"
    assert main(["compare", "--data", str(synth_root), "--split", "train", "--out", str(cmp_dir), "--run",
                 f"bevgs={tmp_path / 'r'}", "--baselines", "flat,car-plane", "--plane", "track", "--no-examples"]) == 0
    rows = json.loads((cmp_dir / "comparison.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["bevgs", "bevgs+track", "flat", "car-plane", "car-plane+track"]
    assert rows[1]["label"].endswith("moved by the drive's other poses")
    assert rows[4]["aae_cm"] != rows[3]["aae_cm"]
    with pytest.raises(ValueError, match="the roadbev model reads none"):
        geo.train_geometry(synth_root, cfg, tmp_path / "rb", arch="roadbev", val_split=None, progress=False)


@pytest.mark.slow
def test_reconstruct_with_track_plane_reads_the_later_frames_in_the_index(synth_root, tmp_path, capsys):
    import pickle

    from bevgs.cli import main
    from bevgs.data.rsrd import load_calibration

    index = sorted((synth_root / "filenames" / "train").glob("*.pkl"))[0]
    records = pickle.loads(index.read_bytes())
    first = min(records, key=lambda r: r["time"])
    later = sorted((r for r in records if r["path"] == first["path"] and r["time"] > first["time"]),
                   key=lambda r: r["time"])
    seq = first["path"].split("/", 1)[1]
    image = synth_root / "train" / seq / "left_half" / f"{first['time']}.jpg"
    calib = synth_root / "calib" / f"calib_{first['time'][:8]}_half.pkl"
    out = tmp_path / "r"
    assert main(["reconstruct", str(image), "--calib", str(calib), "--index", str(index), "--out", str(out),
                 "--track-plane", "--video-frames", "2"]) == 0
    said = json.loads((out / "summary.json").read_text())["track_plane"]
    cal = load_calibration(calib)
    want = track_plane(first, later, cal.R, cal.T)
    assert said["points"] == want.points == want.ahead > 0 and said["offset_given"]
    assert said["tilt_cm_per_m"] == pytest.approx(want.tilt_cm_per_m)
    assert "track plane: " in capsys.readouterr().out
    # its uncertainty is the elevation's sd: at least the plane's own everywhere seen
    summary = json.loads((out / "summary.json").read_text())
    unc, seen = np.load(out / "uncertainty.npy"), np.isfinite(np.load(out / "elevation.npy"))
    sd = want.sd_map(GEOMETRY_GRID.scaled(summary["grid"]["scale"]))
    assert summary["uncertainty"] == "bin spread + track plane sd" and seen.any()
    assert (unc[seen] >= sd[seen] * (1 - 1e-5)).all() and (unc[seen] > sd[seen] + 1e-3).mean() > 0.5
    ins = tmp_path / "ins.json"
    ins.write_text(json.dumps({k: first[k] for k in ("yaw", "pitch", "roll")}))
    code = main(["reconstruct", str(image), "--calib", str(calib), "--ins", str(ins), "--out", str(tmp_path / "n"),
                 "--plane", "track"])
    assert code != 0 and "--plane track reads the other frames of the drive" in capsys.readouterr().err
    code = main(["reconstruct", str(image), "--calib", str(calib), "--index", str(index), "--out",
                 str(tmp_path / "p"), "--plane", "track-past", "--video-frames", "2"])
    assert code == 0  # the drive's first frame: nothing before it
    assert json.loads((tmp_path / "p" / "summary.json").read_text())["track_plane"]["points"] == 0

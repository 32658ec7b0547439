"""The road's pitch from lane markings (bevgs.plane.lanes), on images rendered here of a
planar road with straight stripes whose tilt against the car plane is known."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID, LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y, vert2cam
from bevgs.config import PlaneConfig
from bevgs.plane.car import car_plane_elevation
from bevgs.plane.lanes import LanePitch, lane_pitch

SE_FLOOR_CM_PER_M = PlaneConfig().se_floor_cm_per_m
#: Priors with a pitch spread of 0.3 cm/m.
PRIOR_03 = PlaneConfig(pitch_prior_cm_per_m=0.3)

H, W = 528, 960
K = torch.tensor([[1000.0, 0.0, 480.0], [0.0, 1000.0, 200.0], [0.0, 0.0, 1.0]])
PITCH = math.radians(18.0)  # the camera looks down at the road


def camera(pitch: float = PITCH):
    """(R_vert2cam, R_l2c) of a level car, with the product's own conventions."""
    R_vert2cam = torch.as_tensor(vert2cam(pitch, 0.0), dtype=torch.float32)
    return R_vert2cam, R_vert2cam @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32)


def render(tilt_cm_per_m: float, stripes=(-0.8, 0.7), width=0.15, yaw=0.02, seed=0, K=K, size=(H, W),
           pitch: float = PITCH) -> torch.Tensor:
    """[3, H, W]: the road y = h - tilt z / 100 (elevation tilt z cm above the car plane y = h)
    seen by ``camera(pitch)``; grey asphalt with noise, bright stripes x = x_i + yaw z."""
    R_vert2cam, _ = camera(pitch)
    h, w = size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.linalg.inv(K.double().numpy()) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    d = R_vert2cam.double().numpy().T @ rays  # vertical frame
    denom = d[1] + tilt_cm_per_m / 100.0 * d[2]
    s = np.where(denom > 1e-6, REF_PLANE_Y / np.maximum(denom, 1e-6), np.inf)
    x, z = s * d[0], s * d[2]
    paint = np.zeros(u.size, dtype=bool)
    for xc in stripes:
        paint |= np.abs(x - (xc + yaw * z)) < width / 2
    rng = np.random.default_rng(seed)
    grey = np.where(np.isfinite(s), np.where(paint, 0.8, 0.3), 0.6) + rng.normal(0, 0.02, u.size)
    return torch.from_numpy(np.clip(grey, 0, 1).reshape(1, h, w).repeat(3, 0).astype(np.float32))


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
    shrunk = lp.shrunk(PRIOR_03)
    assert shrunk == pytest.approx(lp.tilt_cm_per_m * 0.09 / (0.09 + lp.se_cm_per_m ** 2 + SE_FLOOR_CM_PER_M ** 2))
    assert 0 < shrunk < lp.tilt_cm_per_m
    np.testing.assert_allclose(lp.correction(plane=PRIOR_03), shrunk * z)
    # a tight prior keeps the car plane
    assert abs(lp.shrunk(PlaneConfig(pitch_prior_cm_per_m=1e-4))) < 1e-3
    # the turned mount gives a car plane raised by the same map
    turned = car_plane_elevation(lp.mount(R_l2c, PRIOR_03)[None].double(), R_vert2cam[None].double())[0].numpy()
    plain = car_plane_elevation(R_l2c[None].double(), R_vert2cam[None].double())[0].numpy()
    np.testing.assert_allclose(turned - plain, shrunk * z, atol=3e-3)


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


# ------------------------------------------------------------------ bevgs reconstruct --plane lanes

CAMERA_K = [[1001.46162, 0.0, 499.22937], [0.0, 1001.46162, 260.07991], [0.0, 0.0, 1.0]]


@pytest.fixture(scope="module")
def marked_road(tmp_path_factory):
    """An RSRD-sized (960 x 540) image of a road 0.5 cm/m steeper than the car plane, with
    two markings, and its camera file (the example camera's K, looking down 19 deg)."""
    from PIL import Image

    d = tmp_path_factory.mktemp("marked")
    img = render(0.5, K=torch.tensor(CAMERA_K), size=(540, 960), pitch=math.radians(19.0))
    Image.fromarray((img.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(d / "road.png")
    (d / "camera.json").write_text(json.dumps({"width": 960, "height": 540, "K": CAMERA_K, "camera_height": 1.1,
                                               "pitch_deg": 19.0, "roll_deg": 0.0}))
    return d / "road.png", d / "camera.json"


def test_lane_pitch_mount_carries_the_markings_tilt_into_the_car_plane(marked_road):
    from PIL import Image

    from bevgs.config import get_preset
    from bevgs.infer.camera_file import load_camera_file
    from bevgs.infer.reconstruct import lane_pitch_mount

    spec = load_camera_file(marked_road[1])
    R_l2c, lanes = lane_pitch_mount(Image.open(marked_road[0]).convert("RGB"), spec, get_preset("cpu"))
    assert lanes.usable and lanes.tilt_cm_per_m == pytest.approx(0.5, abs=0.1)
    R_vert2cam = torch.as_tensor(vert2cam(spec.pitch, spec.roll), dtype=torch.float64)
    level = R_vert2cam @ torch.as_tensor(LEVEL_CAR_FROM_VERTICAL, dtype=torch.float64)
    rise = (car_plane_elevation(torch.as_tensor(R_l2c)[None], R_vert2cam[None])
            - car_plane_elevation(level[None], R_vert2cam[None]))[0].numpy()
    z = np.asarray(GEOMETRY_GRID.centres()[1])
    np.testing.assert_allclose(rise, lanes.shrunk() * z, atol=3e-3)


@pytest.mark.slow
def test_reconstruct_with_lane_pitch_records_what_it_gave_the_model(marked_road, tmp_path, capsys):
    from bevgs.cli import main

    image, cam = marked_road
    out = {}
    for name, extra in (("plain", []), ("lanes", ["--plane", "lanes"])):
        assert main(["reconstruct", str(image), "--camera", str(cam), "--out", str(tmp_path / name),
                     "--video-frames", "2"] + extra) == 0
        out[name] = json.loads((tmp_path / name / "summary.json").read_text())
    assert "lane_pitch" not in out["plain"]
    lp = out["lanes"]["lane_pitch"]
    assert lp["usable"] and lp["lines"] == 2 and lp["tilt_cm_per_m"] == pytest.approx(0.5, abs=0.1)
    p2 = lp["prior_cm_per_m"] ** 2
    weight = p2 / (p2 + lp["se_cm_per_m"] ** 2 + SE_FLOOR_CM_PER_M ** 2)
    assert lp["applied_cm_per_m"] == pytest.approx(weight * lp["tilt_cm_per_m"]) and lp["applied_cm_per_m"] > 0.2
    assert "cm/m given to the car plane" in capsys.readouterr().out
    # the shipped model follows its prior: the map rises with distance by about the applied tilt
    rise = np.load(tmp_path / "lanes" / "elevation.npy") - np.load(tmp_path / "plain" / "elevation.npy")
    z = np.broadcast_to(np.asarray(GEOMETRY_GRID.centres()[1]), rise.shape)
    seen = np.isfinite(rise)
    slope = np.polyfit(z[seen], rise[seen], 1)[0]
    assert slope == pytest.approx(lp["applied_cm_per_m"], rel=0.3)


@pytest.mark.slow
def test_lane_pitch_is_refused_for_a_model_without_the_car_plane_prior(marked_road, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.config import get_preset
    from bevgs.model import export_model
    from bevgs.model.bevgs import BEVGS

    cfg = get_preset("cpu")
    cfg.model.pretrained, cfg.model.geometry_prior = False, "none"
    torch.manual_seed(0)
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "none.safetensors", {"name": "t"})
    image, cam = marked_road
    code = main(["reconstruct", str(image), "--camera", str(cam), "--ckpt", str(path), "--out", str(tmp_path / "r"),
                 "--plane", "lanes"])
    assert code != 0
    assert "--plane lanes turns the car plane's mount, and this model reads none" in capsys.readouterr().err


# ------------------------------------------------------------------ bevgs eval --plane lanes


def test_eval_samples_carry_a_usable_tilt_and_leave_the_other_frames(synth_root, monkeypatch):
    """``LanePitchSamples`` turns the mount of the frames whose markings gave a usable tilt,
    read on the same frame at full resolution, and leaves the others as they were."""
    import bevgs.plane.lane_samples as lane_mod
    from bevgs.config import get_preset
    from bevgs.data.samples import open_samples
    from bevgs.plane.lanes import Line

    cfg = get_preset("cpu")
    plain = open_samples(synth_root, cfg, "train", "geometry")
    two = (Line(-0.8, 0.0, 1e-3), Line(0.7, 0.0, 1e-3))
    answers = [LanePitch(0.5, 0.05, two), LanePitch(2.5, 0.05, two), LanePitch(None, None, two[:1])]
    seen_sizes = []

    def fake(image, K, R_vert2cam, R_l2c):
        seen_sizes.append(tuple(image.shape[-2:]))
        return answers[min(len(seen_sizes) - 1, 2)]

    monkeypatch.setattr(lane_mod, "lane_pitch", fake)
    samples = lane_mod.LanePitchSamples(plain, synth_root, "train", cfg)
    got = [samples[i] for i in range(3)]
    assert seen_sizes[0] == (528, 960)  # read at the full crop, whatever the model's input size
    expected = answers[0].mount(plain[0]["R_l2c"].double()).float()
    torch.testing.assert_close(got[0]["R_l2c"], expected)
    assert not torch.equal(got[0]["R_l2c"], plain[0]["R_l2c"])
    for i in (1, 2):  # too steep to be pitch; fewer than two lines
        torch.testing.assert_close(got[i]["R_l2c"], plain[i]["R_l2c"])
    torch.testing.assert_close(got[0]["image"], plain[0]["image"])
    summary = samples.summary()
    assert (summary["frames"], summary["with_two_lines"], summary["used"]) == (3, 2, 1)
    assert summary["mean_abs_applied_cm_per_m"] == pytest.approx(answers[0].shrunk())


@pytest.mark.slow
def test_eval_with_lane_pitch_reports_it_and_refuses_a_model_without_a_mount(synth_root, tmp_path, capsys):
    from bevgs.cli import main

    out = tmp_path / "ev"
    assert main(["eval", "--data", str(synth_root), "--split", "train", "--limit", "2", "--out", str(out),
                 "--plane", "lanes", "--no-examples"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["lane_pitch"]["frames"] == 2 and len(metrics["lane_pitch"]["per_frame"]) == 2
    assert "lane pitch: usable on" in capsys.readouterr().out
    code = main(["eval", "--data", str(synth_root), "--baseline", "flat", "--out", str(tmp_path / "b"),
                 "--lane-pitch"])
    assert code != 0 and "the 'flat' baseline reads none" in capsys.readouterr().err

"""``bevgs map``: frames placed by their INS poses and fused into one georeferenced map."""

import json
import pickle
import shutil

import numpy as np
import pytest

from bevgs.cli import main
from bevgs.frames import GEOMETRY_GRID, REF_PLANE_Y
from bevgs.data.drive import DriveError, DriveFrame, check_timing
from bevgs.infer.drive import drive_from_dataset
from bevgs.mapping.build import track_mounts
from bevgs.mapping.fusion import FrameMaps, MapAccumulator
from bevgs.mapping.grid import plan_grid
from bevgs.mapping.placement import FramePlacement
from bevgs.render.sh import rotate_sh_degree1


def _sequence(root) -> str:
    """The sequence whose chunks the fixture splits between train and test."""
    test = sorted((root / "filenames" / "test").glob("*.pkl"))[0]
    return pickle.loads(test.read_bytes())[0]["path"].split("/", 1)[1]


def test_a_sequence_is_gathered_from_both_splits_in_time_order(synth_root):
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    assert len(drive.frames) == 4 and set(drive.source["splits"]) == {"train", "test"}
    assert [f.seconds for f in drive.frames] == sorted(f.seconds for f in drive.frames)
    assert all(f.gt is not None and f.image.is_file() for f in drive.frames)


def test_placed_gt_maps_of_different_frames_agree(synth_root):
    """The pose chain is exact: the GT of two frames, each placed by its own INS record,
    gives the same heights where they overlap (synthetic GT is the one true surface)."""
    from bevgs.data.rsrd import load_gt
    from bevgs.frames import valid_elevation_mask

    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    heights = []
    for f in drive.frames[:2]:
        gt, mask = load_gt(f.gt)
        valid = valid_elevation_mask(gt, mask)
        acc = MapAccumulator(grid)
        acc.add(FrameMaps(np.where(valid, gt, np.nan), np.ones_like(gt), 1.0, 1.1),
                FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, grid.origin_lla))
        heights.append(acc.result().height_m)
    d = 100 * (heights[0] - heights[1])
    d = d[np.isfinite(d)]
    assert d.size > 1000
    assert np.abs(d).mean() < 0.05 and abs(d.mean()) < 0.02  # cm


def test_fusion_is_the_inverse_variance_weighted_mean(synth_root):
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    pl = FramePlacement.of(drive.frames[0].record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
    acc = MapAccumulator(grid, sigma_floor=0.0)
    shape = (164, 64)
    for h, sigma in ((1.0, 1.0), (4.0, 2.0)):
        acc.add(FrameMaps(np.full(shape, h, np.float32), np.full(shape, sigma, np.float32), 1.0, 1.1), pl)
    fused = acc.result()
    both = fused.count == 2
    assert both.sum() > 5000 and fused.count.max() == 2
    w1, w2 = 1.0, 0.25
    expected_cm = (w1 * 1.0 + w2 * 4.0) / (w1 + w2)
    np.testing.assert_allclose(fused.elevation_cm[both], expected_cm, atol=1e-3)
    np.testing.assert_allclose(fused.uncertainty_cm[both], 1 / np.sqrt(w1 + w2), rtol=1e-5)
    np.testing.assert_allclose(fused.height_equal_m[both] - fused.height_m[both], (2.5 - expected_cm) / 100, atol=1e-5)


def test_degree_one_sh_turns_with_the_gaussians():
    """Colour seen along d in the old frame = colour seen along R d in the new one (the
    project's SH evaluation, not the rotation's own formula)."""
    import torch

    from bevgs.frames import rot_x, rot_z
    from bevgs.render._project import eval_sh

    rng = np.random.default_rng(0)
    sh = rng.normal(size=(5, 4, 3))
    R = rot_z(0.7) @ rot_x(-0.4)
    d = rng.normal(size=(5, 3))
    old = eval_sh(1, torch.from_numpy(d), torch.from_numpy(sh))
    new = eval_sh(1, torch.from_numpy(d @ R.T), torch.from_numpy(rotate_sh_degree1(sh, R)))
    torch.testing.assert_close(new, old)


def test_gaps_and_repeated_times_are_refused():
    frames = [DriveFrame(str(t), t, None, {}) for t in (0.0, 0.2, 0.4, 0.6, 1.6, 1.8)]
    with pytest.raises(DriveError, match=r"1 gap\(s\) in time: 1.00 s between frames 0.6 and 1.6.*--max-gap 1.0"):
        check_timing(frames)
    assert check_timing(frames, max_gap=1.0)["max_dt_s"] == pytest.approx(1.0)
    with pytest.raises(DriveError, match="same time"):
        check_timing(frames[:2] + [DriveFrame("0.2b", 0.2, None, {})])


@pytest.fixture(scope="module")
def own_drive(synth_root, tmp_path_factory):
    """A user's drive: the fixture sequence's images in one folder, its INS records as JSON."""
    seq = _sequence(synth_root)
    drive = drive_from_dataset(synth_root, seq)
    d = tmp_path_factory.mktemp("own")
    (d / "images").mkdir()
    for f in drive.frames:
        shutil.copy(f.image, d / "images" / f.image.name)
    records = [{k: f.record[k] for k in ("time", "lon", "lat", "alt", "yaw", "pitch", "roll")} for f in drive.frames]
    (d / "ins.json").write_text(json.dumps(records))
    calib = synth_root / "calib" / f"calib_{drive.frames[0].time[:8]}_half.pkl"
    return d, records, calib


def test_own_drive_bad_input_gets_clear_errors(own_drive, tmp_path, capsys):
    d, records, calib = own_drive
    (tmp_path / "ins.json").write_text(json.dumps(records[:1] + records[2:]))
    code = main(["map", "--images", str(d / "images"), "--ins", str(tmp_path / "ins.json"), "--calib", str(calib),
                 "--out", str(tmp_path / "m")])
    assert code == 2 and "1 image(s) have no INS record" in capsys.readouterr().err
    # dropping that frame leaves a gap in time
    code = main(["map", "--images", str(d / "images"), "--ins", str(tmp_path / "ins.json"), "--calib", str(calib),
                 "--out", str(tmp_path / "m"), "--skip-unposed", "--max-gap", "0.3"])
    assert code == 2 and "gap(s) in time: 0.40 s" in capsys.readouterr().err
    cam = tmp_path / "camera.yaml"
    cam.write_text("width: 1280\nheight: 720\nfx: 1300\ncx: 640\ncy: 360\ncamera_height: 1.1\npitch_deg: 18\n")
    code = main(["map", "--images", str(d / "images"), "--ins", str(d / "ins.json"), "--camera", str(cam),
                 "--out", str(tmp_path / "m")])
    err = capsys.readouterr().err
    assert code == 2 and "the image is 960x540 but the camera is for 1280x720 images" in err
    code = main(["map", "--data", str(d), "--out", str(tmp_path / "m")])
    assert code == 2 and "no index chunks" in capsys.readouterr().err


@pytest.fixture(scope="module")
def drive_map(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("map") / "m"
    assert main(["map", "--data", str(synth_root), "--sequence", _sequence(synth_root), "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_bevgs_map_writes_a_georeferenced_map(drive_map):
    import rasterio
    from rasterio.warp import transform as warp

    from bevgs.frames import enu_to_lla
    from bevgs.render import load_ply

    s = json.loads((drive_map / "summary.json").read_text())
    for name in ("map.npy", "height.npy", "uncertainty.npy", "spread.npy", "count.npy", "gt_map.npy", "map.tif",
                 "orthophoto.png", "orthophoto.tif", "map.ply", "overview.png", "poses.json", "frames.csv"):
        assert (drive_map / name).is_file(), name
    count = np.load(drive_map / "count.npy")
    elev = np.load(drive_map / "map.npy")
    assert count.max() >= 3 and s["frames"] == 4 and np.isfinite(elev[count > 0]).all()
    acc = s["accuracy"]
    assert acc["cells"] > 5000 and 0 < acc["fused_aae_cm"] < 10 and 0 < acc["single_frame_aae_cm"] < 10
    assert s["memory"]["accumulator_mb"] < 50 and s["timings_s"]["per_frame_s"] > 0
    # the GeoTIFF puts a cell where the LLA of its map-frame centre says it is
    g = s["grid"]
    with rasterio.open(drive_map / "map.tif") as src:
        assert src.crs.to_epsg() // 100 in (326, 327) and src.count == 4 and src.shape == tuple(g["shape"])
        r, c = np.argwhere(count > 0)[len(np.argwhere(count > 0)) // 2]
        X, Y = src.transform @ (c + 0.5, r + 0.5)
        np.testing.assert_allclose(src.read(1)[r, c], elev[r, c], atol=1e-4)
    lon, lat = (v[0] for v in warp(src.crs, "EPSG:4326", [X], [Y]))
    heading = np.radians(g["heading_deg_from_east"])
    x = g["x_range_m"][0] + (c + 0.5) * g["cell_m"]
    y = g["y_range_m"][1] - (r + 0.5) * g["cell_m"]
    e = x * np.sin(heading) + y * np.cos(heading)
    n = -x * np.cos(heading) + y * np.sin(heading)
    o = g["origin"]
    lon2, lat2, _ = enu_to_lla((e, n, 0.0), o["lon_deg"], o["lat_deg"], o["alt_m"])
    assert abs(lon - lon2) * 111e3 * np.cos(np.radians(lat)) < 0.01 and abs(lat - lat2) * 111e3 < 0.01  # < 1 cm
    ply = load_ply(drive_map / "map.ply")
    with_height = int(np.isfinite(np.load(drive_map / "height.npy")).sum())
    assert 0.98 * with_height <= len(ply) <= with_height  # one Gaussian per cell with a height and a colour


@pytest.mark.parametrize("power", [0.0, 40.0])
def test_the_distance_factor_weighs_the_shape_of_the_frame_that_saw_a_cell_nearer(synth_root, power):
    """Two frames, the second further along, so that it sees the cells both see nearer: the
    first flat at 1 cm, the second at 3 cm with waves across the road's length. The planes are
    averaged with the uncertainty weights alike (2 cm); the second frame's waves come back at
    half their height with no distance factor, and whole with a steep one."""
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    z = np.asarray(GEOMETRY_GRID.centres()[1])
    waves = (0.5 * np.sin(2 * np.pi * z / 0.6)).astype(np.float32)
    frames = [(0, np.full((164, 64), 1.0, np.float32)), (1, 3.0 + waves)]

    def fused(frames, p):
        acc = MapAccumulator(grid, sigma_floor=0.0, distance_power=p)
        for k, elevation in frames:
            pl = FramePlacement.of(drive.frames[k].record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
            acc.add(FrameMaps(elevation, np.full((164, 64), 0.5, np.float32), 1.0, 1.1), pl)
        return acc.result()

    both, second = fused(frames, power), fused(frames[1:], power)
    overlap = both.count == 2
    assert overlap.sum() > 2000
    shape = second.elevation_cm[overlap] - 3.0  # the second frame's waves in the map's cells
    slope = np.polyfit(shape, both.elevation_cm[overlap] - 2.0, 1)[0]
    assert slope == pytest.approx(0.5 if power == 0 else 1.0, abs=0.02)
    assert np.median(both.elevation_cm[overlap] - 2.0 - slope * shape) == pytest.approx(0.0, abs=0.02)
    # the uncertainty is the shapes' weighted mean's: sigma / sqrt(2) for equal weights, sigma for one frame
    np.testing.assert_allclose(np.median(both.uncertainty_cm[overlap]), 0.5 / np.sqrt(2) if power == 0 else 0.5,
                               rtol=0.01)


def test_the_map_s_relief_is_read_on_each_frame_s_grid(synth_root):
    """``accuracy``'s map relief: a map of the frames' GT has gain and correlation 1, one of
    their GT with half its relief gain 0.5; the frames' own regression beside it is alike."""
    from bevgs.data.rsrd import load_gt
    from bevgs.frames import valid_elevation_mask
    from bevgs.metrics.geometry import relief

    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    frames = []
    for f in drive.frames[:3]:
        gt, mask = load_gt(f.gt)
        frames.append((gt, valid_elevation_mask(gt, mask),
                       FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)))
    for share in (1.0, 0.5):
        acc = MapAccumulator(grid, with_gt=True)
        for gt, valid, pl in frames:
            pred = np.where(valid, gt - (1.0 - share) * np.nan_to_num(relief(gt, valid)), np.nan)
            acc.add(FrameMaps(pred.astype(np.float32), np.ones_like(gt), 1.0, 1.1, gt=gt, gt_valid=valid), pl)
        a = acc.result().accuracy()
        assert a["map_relief_cells"] > 100 and a["frame_relief_cells"] > 100
        assert a["frame_relief_gain"] == pytest.approx(share, abs=1e-6)
        assert a["frame_relief_corr"] == pytest.approx(1.0, abs=1e-6)
        # the frames' own planes differ a little where they overlap: the map's relief is theirs, nearly
        assert a["map_relief_gain"] == pytest.approx(share, abs=0.05)
        assert a["map_relief_corr"] > 0.95


def test_memory_is_the_maps_not_the_drives(synth_root):
    """The sums are allocated once, for the map; adding frames does not grow them."""
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    acc = MapAccumulator(grid, with_gt=True)
    before = acc.nbytes()
    pl = FramePlacement.of(drive.frames[0].record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
    for _ in range(3):
        acc.add(FrameMaps(np.zeros((164, 64), np.float32), np.ones((164, 64), np.float32), 1.0, 1.1), pl)
    assert acc.nbytes() == before and acc.frames == 3
    assert before < 200 * grid.rows * grid.cols


@pytest.mark.slow
def test_own_drive_maps_like_the_dataset(own_drive, drive_map, tmp_path):
    """The same frames as a user's drive (images + INS JSON + calibration) give the same map."""
    d, _, calib = own_drive
    out = tmp_path / "own"
    assert main(["map", "--images", str(d / "images"), "--ins", str(d / "ins.json"), "--calib", str(calib),
                 "--out", str(out)]) == 0
    a, b = np.load(out / "height.npy"), np.load(drive_map / "height.npy")
    assert a.shape == b.shape and np.array_equal(np.isfinite(a), np.isfinite(b))
    np.testing.assert_allclose(a[np.isfinite(a)], b[np.isfinite(b)], atol=1e-4)
    assert json.loads((out / "summary.json").read_text())["accuracy"] is None  # no GT for a user's drive


@pytest.mark.slow
def test_map_with_track_plane_moves_each_frames_prior(synth_root, drive_map, tmp_path):
    import csv

    out = tmp_path / "t"
    assert main(["map", "--data", str(synth_root), "--sequence", _sequence(synth_root), "--out", str(out),
                 "--track-plane"]) == 0
    s = json.loads((out / "summary.json").read_text())
    rows = list(csv.DictReader((out / "frames.csv").open()))
    tilts = [r["track_tilt_cm_per_m"] for r in rows]
    assert [r["track_offset_cm"] == "" for r in rows] == [t == "" for t in tilts]
    assert s["track_plane"]["frames"] == 4 and s["track_plane"]["mode"] == "drive" and all(t != "" for t in tilts)
    plain = json.loads((drive_map / "summary.json").read_text())
    assert plain["track_plane"] is None
    assert s["accuracy"]["single_frame_aae_cm"] != plain["accuracy"]["single_frame_aae_cm"]
    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    mounts = track_mounts(drive, causal=True)  # the earlier frames alone: nothing before the first
    np.testing.assert_array_equal(mounts[0][0], drive.R_l2c)
    assert mounts[0][1] is None and all(m[1] is not None for m in mounts[1:])
    assert all(abs(np.linalg.det(R) - 1) < 1e-9 for R, *_ in mounts)
    # each frame's plane sd (rms over its cells) is in frames.csv, that of the fit the map used
    grid = GEOMETRY_GRID.scaled(drive.camera.camera_height / REF_PLANE_Y)
    want = [float(np.sqrt(np.mean(m.plane.sd_map(grid).astype(np.float64) ** 2))) for m in track_mounts(drive)]
    assert [float(r["track_sd_cm"]) for r in rows] == pytest.approx(want, abs=1e-4) and min(want) > 0


def test_map_with_track_plane_refuses_a_model_without_the_car_plane_prior(synth_root, tmp_path, capsys):
    from bevgs.config import get_preset
    from bevgs.model import export_model
    from bevgs.model.bevgs import BEVGS

    cfg = get_preset("cpu")
    cfg.model.pretrained, cfg.model.geometry_prior = False, "none"
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "none.safetensors", {"name": "t"})
    code = main(["map", "--data", str(synth_root), "--sequence", _sequence(synth_root), "--out", str(tmp_path / "m"),
                 "--ckpt", str(path), "--plane", "track"])
    assert code != 0 and "--plane track turns the car plane's mount, and this model reads none" \
        in capsys.readouterr().err
    code = main(["map", "--data", str(synth_root), "--sequence", _sequence(synth_root), "--out", str(tmp_path / "m"),
                 "--ckpt", str(path), "--track-plane", "past"])  # the old spelling, for one release
    err = capsys.readouterr().err
    assert code != 0 and "use --plane track-past" in err and "--plane track-past turns the car plane's mount" in err


@pytest.mark.slow
def test_own_drive_maps_each_frame_on_the_plane_of_its_previous_frame(own_drive, tmp_path, capsys):
    """``--sources prev`` on a drive of images and INS records (one camera): each frame after
    the first is placed on the plane aligned on the one before it; ``right`` needs --data."""
    import csv

    d, records, calib = own_drive
    common = ["map", "--images", str(d / "images"), "--ins", str(d / "ins.json"), "--calib", str(calib),
              "--threads", "1"]
    assert main([*common, "--sources", "right", "--out", str(tmp_path / "r")]) == 2
    assert "give the drive as --data ROOT" in capsys.readouterr().err
    assert main([*common, "--sources", "prev", "--out", str(tmp_path / "p")]) == 0
    first, *later = list(csv.DictReader((tmp_path / "p" / "frames.csv").open()))
    assert first["stereo_measured"] == "False" and "no previous frame" in first["stereo_fallback"]
    assert later and all(r["stereo_measured"] == "True" and r["stereo_sources_used"] == "prev" for r in later)
    assert any(abs(float(r["stereo_shift_cm"])) > 1e-3 for r in later)


def test_the_demo_report_says_the_map_s_relief(tmp_path):
    """The demo report's map section reads the map's relief from its summary, and leaves the
    line out when the map has no GT relief to score."""
    from bevgs.commands.map import map_report_lines

    (tmp_path / "map").mkdir()
    summary = {"frames": 10, "drive": "seq", "grid": {"shape": [800, 110], "cell_m": 0.03},
               "timings_s": {"per_frame_s": 1.5}, "mean_frames_per_cell": 1.6, "memory": {"peak_rss_mb": 900},
               "georeference": {"crs": "EPSG:32651"},
               "accuracy": {"cells": 40000, "fused_aae_cm": 0.25, "fused_equal_weights_aae_cm": 0.26,
                            "single_frame_aae_cm": 0.3, "map_relief_gain": 0.54, "map_relief_corr": 0.77,
                            "map_relief_cells": 3000, "frame_relief_gain": 0.47, "frame_relief_corr": None}}
    (tmp_path / "map" / "summary.json").write_text(json.dumps(summary))
    text = "\n".join(map_report_lines(tmp_path))
    assert "relief gain 0.54 and correlation 0.77 in the map, 0.47 and - in the frames themselves" in text
    summary["accuracy"]["map_relief_corr"] = None
    (tmp_path / "map" / "summary.json").write_text(json.dumps(summary))
    assert "relief gain" not in "\n".join(map_report_lines(tmp_path))


@pytest.mark.parametrize("level", [False, True])
def test_levelled_shapes_add_up_to_the_frames_heights_on_a_curved_road(synth_root, level):
    """Every frame sees one surface, the synthetic GT on a bowl 6 cm deep over 3 m; their planes,
    fitted over different footprints, differ, and so do their shapes. With the distance factor
    the planes and the shapes are weighted apart, so unlevelled shapes do not add up to the
    heights all frames agree on; levelled on the shapes fused before them, they do."""
    from bevgs.data.rsrd import load_gt
    from bevgs.frames import elevation_to_y, valid_elevation_mask

    drive = drive_from_dataset(synth_root, _sequence(synth_root))
    grid = plan_grid(drive)
    acc = MapAccumulator(grid, distance_power=4.0, level_shapes=level)
    x, z = GEOMETRY_GRID.centres()
    first = FramePlacement.of(drive.frames[0].record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
    forward = first.A[:, 2] / np.linalg.norm(first.A[:2, 2])  # the drive's direction (ENU)
    for f in drive.frames:
        gt, mask = load_gt(f.gt)
        valid = valid_elevation_mask(gt, mask)
        pl = FramePlacement.of(f.record, drive.R_l2c, drive.T_l2c, grid.origin_lla)
        enu = pl.to_enu(np.stack([x, elevation_to_y(np.where(valid, gt, 0.0)), z], -1))
        along = (enu[..., :2] - first.t[:2]) @ forward[:2]
        bowl = 6.0 * ((along - 5.0) / 3.0) ** 2
        acc.add(FrameMaps(np.where(valid, gt + bowl, np.nan).astype(np.float32), np.full(gt.shape, 0.5, np.float32),
                          1.0, 1.1), pl)
    fused = acc.result()
    both = fused.count >= 2
    assert both.sum() > 3000
    err = 100 * np.abs(fused.height_m - fused.height_equal_m)[both]  # cm from the heights the frames agree on
    if level:
        assert err.mean() < 0.05
    else:
        assert err.mean() > 0.15

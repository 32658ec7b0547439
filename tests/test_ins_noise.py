"""Realistic INS in the synthetic data: RTK-grade errors in the written records only."""

import json

import numpy as np
import pytest

from bevgs import frames as F
from bevgs.data.manifest import MANIFEST
from bevgs.data.rsrd import load_index
from bevgs.data.synth import (FRAME_DT, SynthConfig, calibration_for, config_from_manifest, ins_errors, make_sequence,
                              parse_ins_noise, sequence_records, write_dataset)
from bevgs.data.synth.truth import (INS_NOISE_CHANNELS, INS_NOISE_SIGMAS, INS_NOISE_STREAM, INS_NOISE_TAU_S,
                                    ins_noise_model)

PHI = np.exp(-FRAME_DT / INS_NOISE_TAU_S)
POSE_KEYS = ("lon", "lat", "alt", "yaw", "pitch", "roll")


def _rotation_deg(R) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _record_errors(noisy: dict, true: dict) -> np.ndarray:
    """(east, north, up m, yaw, pitch, roll deg) of a record less the true one."""
    dyaw = (noisy["yaw"] - true["yaw"] + 180.0) % 360.0 - 180.0
    return np.array([*F.record_enu_offset(noisy, true), dyaw, noisy["pitch"] - true["pitch"],
                     noisy["roll"] - true["roll"]])


def pose_errors(noisy: list[dict], true: list[dict], calib: dict) -> dict:
    """Absolute (per frame) and relative (between consecutive frames) pose errors of one drive's
    records against the truth: rotation (deg) and translation (mm) of the camera."""
    R_l2c, T_l2c = np.asarray(calib["R"]), np.asarray(calib["T"])
    abs_rot, abs_pos, rel_rot, rel_pos = [], [], [], []
    for k, (n, t) in enumerate(zip(noisy, true)):
        abs_rot.append(_rotation_deg(F.ins_rotation(n["yaw"], n["pitch"], n["roll"]).T
                                     @ F.ins_rotation(t["yaw"], t["pitch"], t["roll"])))
        abs_pos.append(1000 * np.linalg.norm(F.record_enu_offset(n, t)))
        if k:
            Rn, Tn = F.frame_relative_pose(n, noisy[k - 1], R_l2c, T_l2c)
            Rt, Tt = F.frame_relative_pose(t, true[k - 1], R_l2c, T_l2c)
            rel_rot.append(_rotation_deg(Rn @ Rt.T))
            rel_pos.append(1000 * np.linalg.norm(Tn - Tt))
    return {k: np.array(v) for k, v in
            (("abs_rot", abs_rot), ("abs_pos", abs_pos), ("rel_rot", rel_rot), ("rel_pos", rel_pos))}


# ------------------------------------------------------------------ the error model


def test_levels_parse_and_bad_levels_are_refused():
    assert parse_ins_noise("rtk") == 1.0 and parse_ins_noise("OFF") == 0.0 and parse_ins_noise("0.5") == 0.5
    assert parse_ins_noise(2) == 2.0 and SynthConfig().ins_noise == 1.0 and SynthConfig(ins_noise="off").ins_noise == 0
    for bad in ("loud", "-1", "nan", "inf", "1000", True, None):
        with pytest.raises(ValueError, match="INS noise"):
            parse_ins_noise(bad)


def test_cli_takes_the_levels_and_documents_the_model(capsys):
    from bevgs.cli import main

    with pytest.raises(SystemExit):
        main(["synth", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for words in ("--ins-noise", "rtk (default)", "off: exact records", "0.03 deg", "heading 0.1 deg",
                  "1 cm horizontal", "2 cm vertical", "time constant 10 s"):
        assert words in text
    assert INS_NOISE_SIGMAS == {"east_m": 0.01, "north_m": 0.01, "up_m": 0.02, "yaw_deg": 0.1,
                                "pitch_deg": 0.03, "roll_deg": 0.03} and INS_NOISE_TAU_S == 10.0  # as the help says
    with pytest.raises(SystemExit):
        main(["synth", "unused", "--ins-noise", "loud"])
    assert "unknown INS noise level" in capsys.readouterr().err


@pytest.mark.slow
def test_drawn_errors_have_the_sigmas_and_drift_slowly():
    cfg = SynthConfig(frames=1000, seed=17)
    e = np.stack([ins_errors(cfg, i) for i in range(100)])  # [seq, frame, channel]
    sigma = np.array([INS_NOISE_SIGMAS[c] for c in INS_NOISE_CHANNELS])
    np.testing.assert_allclose(e.std(axis=(0, 1)), sigma, rtol=0.15)
    lag1 = (e[:, 1:] * e[:, :-1]).sum(axis=(0, 1)) / (e[:, :-1] ** 2).sum(axis=(0, 1))
    np.testing.assert_allclose(lag1, PHI, atol=0.005)
    # the error between consecutive frames: sigma sqrt(2 (1 - phi)), a fifth of the absolute one
    step = np.diff(e, axis=1).std(axis=(0, 1))
    np.testing.assert_allclose(step, sigma * np.sqrt(2 * (1 - PHI)), rtol=0.05)
    assert np.all(step < 0.25 * sigma)
    # the first frame's error is already at the stationary spread
    first = np.stack([ins_errors(cfg, i, 1)[0] for i in range(2000)])
    np.testing.assert_allclose(first.std(axis=0), sigma, rtol=0.15)


def test_errors_are_per_sequence_seeded_scaled_and_off_draws_nothing():
    cfg = SynthConfig(frames=50, seed=3)
    a = ins_errors(cfg, 0)
    assert a.shape == (50, 6)
    np.testing.assert_array_equal(a, ins_errors(cfg, 0))  # deterministic
    np.testing.assert_array_equal(a[:20], ins_errors(cfg, 0, 20))  # a longer drive extends a shorter one
    assert not np.allclose(a, ins_errors(cfg, 1)) and not np.allclose(a, ins_errors(SynthConfig(frames=50, seed=4), 0))
    np.testing.assert_allclose(ins_errors(SynthConfig(frames=50, seed=3, ins_noise=2.5), 0), 2.5 * a, rtol=1e-12)
    assert ins_errors(SynthConfig(frames=50, seed=3, ins_noise="off"), 0) is None
    rng = np.random.default_rng([3, 0, INS_NOISE_STREAM])  # the stream the manifest names
    assert a[0, 0] == pytest.approx(rng.standard_normal(6)[0] * INS_NOISE_SIGMAS["east_m"], rel=1e-12)


def test_records_carry_the_drawn_errors_and_off_is_the_truth():
    cfg = SynthConfig(sequences=1, frames=6, seed=12)
    seq = make_sequence(0, cfg)
    true = sequence_records(seq, 0, cfg, noise=False)
    noisy = sequence_records(seq, 0, cfg)
    assert sequence_records(seq, 0, SynthConfig(sequences=1, frames=6, seed=12, ins_noise="off")) == true
    drawn = ins_errors(cfg, 0)
    for k, (n, t) in enumerate(zip(noisy, true)):
        assert {key: n[key] for key in n if key not in POSE_KEYS} == {key: t[key] for key in t if key not in POSE_KEYS}
        assert all(n[key] != t[key] for key in POSE_KEYS)
        got = _record_errors(n, t)
        np.testing.assert_allclose(got[:3], drawn[k, :3], atol=1e-6)  # m: the metres became degrees properly
        np.testing.assert_allclose(got[3:], drawn[k, 3:], atol=1e-9)


def test_yaw_stays_in_the_written_range_across_north():
    from bevgs.data.synth import ins_record

    cfg = SynthConfig(sequences=1, frames=1, seed=12)
    seq = make_sequence(0, cfg)
    calib = calibration_for(seq.date_index, cfg.seed, cfg)
    seq.heading = -seq.poses[0].yaw + 1e-6  # the body heads (almost exactly) north
    true = ins_record(seq, seq.poses[0], calib)
    turn = 2 * np.pi / F.RSRD_DEG2RAD
    for dyaw in (-0.3, 0.3):
        rec = ins_record(seq, seq.poses[0], calib, dict(zip(INS_NOISE_CHANNELS, [0, 0, 0, dyaw, 0, 0])))
        assert 0 <= rec["yaw"] < turn
        assert (rec["yaw"] - true["yaw"] + turn / 2) % turn - turn / 2 == pytest.approx(dyaw, abs=1e-9)


@pytest.mark.slow
def test_consecutive_frames_err_by_a_fraction_of_the_absolute_error():
    cfg = SynthConfig(sequences=4, frames=25, seed=31)
    stats = {"abs_rot": [], "abs_pos": [], "rel_rot": [], "rel_pos": []}
    for i in range(cfg.sequences):
        seq = make_sequence(i, cfg)
        calib = calibration_for(seq.date_index, cfg.seed, cfg)
        errs = pose_errors(sequence_records(seq, i, cfg, calib), sequence_records(seq, i, cfg, calib, noise=False), calib)
        for k in stats:
            stats[k].append(errs[k])
    rms = {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2))) for k, v in stats.items()}
    # absolute: about the RTK grade (deg; mm)
    assert 0.05 < rms["abs_rot"] < 0.2 and 10 < rms["abs_pos"] < 40
    # relative: still hundredths of a degree and millimetres, but a fraction of the absolute error
    assert rms["rel_rot"] < 0.4 * rms["abs_rot"] and rms["rel_pos"] < 0.4 * rms["abs_pos"]  # 0.27, 0.18 here
    assert 0.005 < rms["rel_rot"] < 0.05 and 1 < rms["rel_pos"] < 10


# ------------------------------------------------------------ the written datasets


@pytest.fixture(scope="module")
def on_and_off(tmp_path_factory):
    small = dict(sequences=1, frames=2, chunk=1, seed=5, test_fraction=0.5)
    root = tmp_path_factory.mktemp("ins")
    write_dataset(root / "on", SynthConfig(**small))
    write_dataset(root / "off", SynthConfig(**small, ins_noise="off"))
    return root, small


def _files(root):
    return sorted(p.relative_to(root) for p in root.rglob("*") if p.is_file())


@pytest.mark.slow
def test_noise_leaves_the_images_and_moves_the_gt_into_the_records_frame(on_and_off):
    root, small = on_and_off
    files = _files(root / "on")
    assert files == _files(root / "off")
    index = [f for f in files if f.parts[0] == "filenames"]
    assert len(index) == 2 and any(f.suffix == ".pcd" for f in files)
    for rel in files:
        if rel in index or rel.name == MANIFEST or rel.suffix == ".pcd" or rel.parts[0] == "preprocessed":
            continue
        assert (root / "on" / rel).read_bytes() == (root / "off" / rel).read_bytes(), rel  # images, calib
    for rel in index:
        on, off = load_index(root / "on" / rel), load_index(root / "off" / rel)
        assert len(on) == len(off) == 1
        differ = {k for k in on[0] if on[0][k] != off[0][k]}
        assert differ == set(POSE_KEYS)


def _gt(root, time):
    from bevgs.data.rsrd import load_gt

    (path,) = (root / "preprocessed").rglob(f"{time}.pkl")
    return load_gt(path)


@pytest.mark.slow
def test_the_gt_is_the_true_surface_in_the_vertical_frame_its_record_gives(on_and_off):
    """RSRD bins each cloud in the frame's R_cam2vert from its INS record: a record's attitude
    error tilts the GT's frame, as it tilts the frame a reader predicts in."""
    root, small = on_and_off
    cfg = SynthConfig(**small)
    calib = calibration_for(make_sequence(0, cfg).date_index, cfg.seed, cfg)
    rel = sorted((root / "on" / "filenames").rglob("*.pkl"))
    for path in rel:
        (on,), (off,) = load_index(path), load_index(root / "off" / path.relative_to(root / "on"))
        gt_on, mask_on = _gt(root / "on", on["time"])
        gt_off, mask_off = _gt(root / "off", off["time"])
        assert (mask_on == mask_off).all()
        # the off frame's surface points carried into the record's vertical frame
        C_on = np.linalg.inv(F.ins_pose(on, calib["R"])[2])
        C_off = np.linalg.inv(F.ins_pose(off, calib["R"])[2])
        x, z = F.GEOMETRY_GRID.centres()
        p = np.stack([x, F.elevation_to_y(gt_off), z], -1)[mask_off]
        q = p @ (C_on @ C_off.T).T
        moved = gt_on[mask_on] - gt_off[mask_off]
        expected = F.y_to_elevation(q[:, 1]) - gt_off[mask_off]
        assert np.abs(moved).mean() > 0.02  # the records' attitude error shows in the GT
        off_by = np.abs(moved - expected)  # the points move by millimetres along the road, too
        assert np.median(off_by) < 0.02 * np.median(np.abs(moved)) and np.mean(off_by) < 0.1 * np.mean(np.abs(moved))


@pytest.mark.slow
def test_preprocess_rebuilds_the_gt_of_noisy_records(on_and_off, tmp_path):
    import shutil

    from bevgs.data.preprocess import preprocess_dataset
    from bevgs.data.rsrd import load_gt

    root = tmp_path / "on"
    shutil.copytree(on_and_off[0] / "on", root)
    before = {p.name: load_gt(p) for p in (root / "preprocessed").rglob("*.pkl")}
    shutil.rmtree(root / "preprocessed")
    assert preprocess_dataset(root)["written"] == len(before) == 2
    for p in (root / "preprocessed").rglob("*.pkl"):
        gt, mask = load_gt(p)
        gt0, mask0 = before[p.name]
        assert (mask == mask0).all()
        np.testing.assert_allclose(gt[mask], gt0[mask], atol=2e-3)


@pytest.mark.slow
def test_off_writes_the_generators_exact_records(on_and_off):
    root, small = on_and_off
    cfg = SynthConfig(**small)
    seq = make_sequence(0, cfg)
    def written(name):  # the drive's records in chunk order, over both splits
        chunks = sorted((root / name / "filenames").rglob("*.pkl"), key=lambda p: p.name)
        return [r for p in chunks for r in load_index(p)]

    assert written("off") == sequence_records(seq, 0, cfg, noise=False)  # every number exact
    assert written("on") == sequence_records(seq, 0, cfg)


@pytest.mark.slow
def test_manifest_records_the_level_and_refuses_a_mixed_resume(on_and_off):
    root, small = on_and_off
    on = json.loads((root / "on" / MANIFEST).read_text())
    off = json.loads((root / "off" / MANIFEST).read_text())
    assert on["ins_noise"] == 1.0 and off["ins_noise"] == 0.0 and off["ins_noise_model"] is None
    model = on["ins_noise_model"]
    assert model["sigma"] == INS_NOISE_SIGMAS and model["tau_s"] == INS_NOISE_TAU_S and model["dt_s"] == FRAME_DT
    assert model["grade"] == "rtk" and str(INS_NOISE_STREAM) in model["stream"]
    assert config_from_manifest(on, 1) == SynthConfig(**small)
    assert config_from_manifest(off, 1) == SynthConfig(**small, ins_noise=0)
    assert write_dataset(root / "on", SynthConfig(**small))["rendered"] == 0  # the same settings resume
    assert write_dataset(root / "off", SynthConfig(**small, ins_noise=0.0))["rendered"] == 0
    with pytest.raises(ValueError, match=r"other settings \(ins_noise: 1.0 there, 0.0 now\)"):
        write_dataset(root / "on", SynthConfig(**small, ins_noise="off"))
    with pytest.raises(ValueError, match=r"other settings \(ins_noise: 0.0 there, 1.0 now\)"):
        write_dataset(root / "off", SynthConfig(**small))
    with pytest.raises(ValueError, match=r"ins_noise: 1.0 there, 0.5 now"):
        write_dataset(root / "on", SynthConfig(**small, ins_noise=0.5))


@pytest.mark.slow
def test_a_manifest_from_before_the_option_means_exact_records(tmp_path):
    small = dict(sequences=1, frames=1, chunk=1, seed=5, pcd=False)
    write_dataset(tmp_path / "a", SynthConfig(**small, ins_noise="off"))
    manifest = tmp_path / "a" / MANIFEST
    old = json.loads(manifest.read_text())
    del old["ins_noise"], old["ins_noise_model"]
    manifest.write_text(json.dumps(old))
    assert write_dataset(tmp_path / "a", SynthConfig(**small, ins_noise="off"))["rendered"] == 0
    with pytest.raises(ValueError, match="ins_noise"):
        write_dataset(tmp_path / "a", SynthConfig(**small))
    assert config_from_manifest(old, 1).ins_noise == 0.0


def test_the_reference_set_keeps_exact_records():
    from bevgs.eval.reference import REFERENCE_SET

    assert SynthConfig(**REFERENCE_SET).ins_noise == 0.0


def test_a_noisy_set_written_before_the_gt_followed_the_records_warns_and_is_not_resumed(synth_root, tmp_path):
    import shutil

    from bevgs.data import RSRDDataset
    from bevgs.data.manifest import GT_FRAME, stale_gt_warning

    assert stale_gt_warning(synth_root) is None
    assert json.loads((synth_root / MANIFEST).read_text())[GT_FRAME] == "exact"
    root = tmp_path / "old"
    shutil.copytree(synth_root, root)
    settings = json.loads((root / MANIFEST).read_text())
    del settings[GT_FRAME]
    assert stale_gt_warning(root) is None  # exact records: the true frame is the records'
    settings["ins_noise"] = 1.0
    settings["ins_noise_model"] = ins_noise_model(SynthConfig())
    (root / MANIFEST).write_text(json.dumps(settings))
    with pytest.warns(UserWarning, match=r"synth.json: this synthetic dataset's GT is in the cameras' true vertical"):
        RSRDDataset(root, "train")
    cfg = config_from_manifest(settings, 2)
    with pytest.raises(ValueError, match="written before the GT followed the vertical frame of its INS records"):
        write_dataset(root, cfg)

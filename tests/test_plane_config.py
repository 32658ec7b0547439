"""The planes' priors as a model's config (``bevgs.config.PlaneConfig``): today's values by
default, saved with a model and read back, refitted by ``bevgs calibrate`` on a dataset's own
frames (``bevgs.plane.fit``) and used by the calibrated model; and the one ``--plane`` option
with the old spellings kept for a release."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from bevgs.config import ConfigError, PlaneConfig, config_from_dict, get_preset
from bevgs.frames import GEOMETRY_GRID

#: The values the priors had as constants of the plane modules, fitted to the synthetic generator.
FITTED = {"pitch_prior_cm_per_m": 0.39, "se_floor_cm_per_m": 0.34, "offset_prior_cm": 0.3,
          "track_point_noise_cm": 0.4, "track_behind_m": 5.0, "noise_pseudo_points": 3, "track_sd_scale": 1.84,
          "track_sd_scale_past": 1.38, "roll_prior_cm_per_m": 0.37}


def test_the_defaults_are_the_fitted_constants_and_the_planes_use_them():
    from bevgs.plane.track import TrackPlane

    assert dataclasses.asdict(PlaneConfig()) == FITTED
    assert get_preset("cpu").plane == get_preset("paper").plane == PlaneConfig()
    tp = TrackPlane(0.0, 0.0, 0.39, 0)  # nothing in reach: the priors' own
    assert tp.cov == (0.3 ** 2, 0.0, 0.39 ** 2) and tp.noise_cm == 0.4
    x, z = (np.asarray(c) for c in GEOMETRY_GRID.centres())
    np.testing.assert_allclose(tp.sd_map(), np.sqrt(0.3 ** 2 + (0.39 * z) ** 2 + (0.37 * x) ** 2), rtol=1e-6)


def test_a_config_without_the_section_loads_the_defaults_and_bad_values_are_refused():
    d = get_preset("cpu").to_dict()
    d.pop("plane")
    assert config_from_dict(d).plane == PlaneConfig()
    d["plane"] = {"track_sd_scale": 2.5}
    assert config_from_dict(d).plane == PlaneConfig(track_sd_scale=2.5)
    for bad in ({"track_sd_scale": -1.0}, {"pitch_prior_cm_per_m": 0.0}, {"track_sd_scal": 1.0}):
        with pytest.raises(ConfigError, match="plane"):
            config_from_dict({**d, "plane": bad})


def test_the_plane_config_round_trips_through_a_model_file(tmp_path):
    from bevgs.model import export_model, load_model
    from bevgs.model.bevgs import BEVGS

    cfg = get_preset("cpu")
    cfg.model.pretrained, cfg.model.channels, cfg.model.n_anchors = False, 8, 3
    cfg.plane = PlaneConfig(pitch_prior_cm_per_m=0.5, track_sd_scale=2.0, noise_pseudo_points=5)
    torch.manual_seed(0)
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "m.safetensors", {"name": "t"})
    assert json.loads(path.with_suffix(".json").read_text())["config"]["plane"]["track_sd_scale"] == 2.0
    assert load_model(path).config.plane == cfg.plane


def test_the_shipped_model_has_no_plane_section_and_loads_the_defaults(shipped):
    from bevgs.model import shipped_model_path

    meta = json.loads(shipped_model_path().with_suffix(".json").read_text())
    assert "plane" not in meta["config"]
    assert shipped.config.plane == PlaneConfig()


def test_the_lane_floor_is_where_the_gt_tilt_follows_the_shrunk_one():
    from bevgs.plane.fit import MAX_SE_FLOOR_CM_PER_M, se_floor
    from bevgs.plane.lanes import LanePitch

    rng = np.random.default_rng(0)
    tilts = rng.normal(0.0, 0.5, 40)
    found = [(LanePitch(float(t), 0.1, ()), float(0.6 * t)) for t in tilts]  # the GT follows 0.6 of each
    plane = PlaneConfig()
    floor = se_floor(found, plane)
    shrunk = np.array([lp.shrunk(dataclasses.replace(plane, se_floor_cm_per_m=floor)) for lp, _ in found])
    gt = np.array([g for _, g in found])
    assert 0 < floor < MAX_SE_FLOOR_CM_PER_M and shrunk @ gt / (shrunk @ shrunk) == pytest.approx(1.0, abs=1e-6)
    assert se_floor([(lp, 5.0 * lp.tilt_cm_per_m) for lp, _ in found], plane) == 0.0  # no shrinking is enough
    assert se_floor([(lp, -lp.tilt_cm_per_m) for lp, _ in found], plane) == MAX_SE_FLOOR_CM_PER_M


def test_the_refit_measures_the_datasets_own_planes(synth_root):
    from bevgs.plane.fit import fit_plane_config

    fit = fit_plane_config(synth_root, "train", get_preset("cpu"), range(6))
    got, default = dataclasses.asdict(fit.config), dataclasses.asdict(PlaneConfig())
    assert all(math.isfinite(v) for v in got.values())
    refitted = {"pitch_prior_cm_per_m", "track_sd_scale", "track_sd_scale_past", "roll_prior_cm_per_m"}
    assert fit.frames == 6 and fit.track_frames == 6 and 0 < fit.track_past_frames < 6
    assert all(got[k] != default[k] for k in refitted)
    assert all(got[k] == default[k] for k in got if k not in refitted | set(fit.kept) | {"se_floor_cm_per_m"})
    assert set(fit.kept) <= {"se_floor_cm_per_m"}  # the fixture's frames show no usable lane tilt
    keep = fit_plane_config(synth_root, "train", get_preset("cpu"), [0, 1])  # too few frames: all kept
    assert keep.config == PlaneConfig() and set(keep.kept) == refitted | {"se_floor_cm_per_m"}


@pytest.mark.slow
def test_calibrate_writes_the_refitted_planes_and_the_calibrated_model_uses_them(synth_root, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.data.samples import open_samples
    from bevgs.model import export_model, load_model
    from bevgs.model.bevgs import BEVGS
    from bevgs.plane.track_samples import TrackPlaneSamples

    cfg = get_preset("cpu")
    cfg.data.image_scale = 0.25
    cfg.model.pretrained, cfg.model.channels, cfg.model.n_anchors = False, 8, 3
    torch.manual_seed(0)
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "m.safetensors", {"name": "t"})
    out = tmp_path / "m_cal.safetensors"
    assert main(["calibrate", str(path), "--data", str(synth_root), "--split", "train", "--plane", "track",
                 "--out", str(out)]) == 0
    assert "plane priors from 6 frames" in capsys.readouterr().out
    meta = json.loads(out.with_suffix(".json").read_text())
    plane = meta["config"]["plane"]
    assert meta["plane_calibration"]["config"] == plane and meta["spread_calibration"]["plane"] == "track"
    assert all(math.isfinite(v) for v in plane.values())
    assert plane["track_sd_scale"] != FITTED["track_sd_scale"] and plane["pitch_prior_cm_per_m"] != FITTED[
        "pitch_prior_cm_per_m"]
    after = load_model(out)
    assert dataclasses.asdict(after.config.plane) == plane
    # the calibrated model's plane is built with them: the track's fit and its sd
    samples = open_samples(synth_root, after.config, "train", "geometry")
    mine = TrackPlaneSamples(samples, synth_root, "train", after.config)
    theirs = TrackPlaneSamples(samples, synth_root, "train", get_preset("cpu"))
    assert mine.planes[0].config == after.config.plane
    assert not np.allclose(mine.plane_sd(0), theirs.plane_sd(0))
    # --keep-plane leaves the model's config as it was
    kept = tmp_path / "m_kept.safetensors"
    assert main(["calibrate", str(path), "--data", str(synth_root), "--split", "train", "--frames", "3",
                 "--keep-plane", "--out", str(kept)]) == 0
    kept_meta = json.loads(kept.with_suffix(".json").read_text())
    assert kept_meta["config"]["plane"] == FITTED and "plane_calibration" not in kept_meta


def test_plane_option_and_its_old_spellings(capsys):
    from bevgs.cli import build_parser
    from bevgs.commands._args import OLD_TRACK_PLANE, add_plane_argument

    p = build_parser()
    base = ["eval", "--data", "d", "--out", "o"]
    assert p.parse_args(base).plane == "car"
    assert capsys.readouterr().err == ""
    for old, new in ((["--lane-pitch"], "lanes"), (["--track-plane"], "track"), (["--track-plane", "drive"], "track"),
                     (["--track-plane", "past"], "track-past")):
        assert p.parse_args(base + old).plane == p.parse_args(base + ["--plane", new]).plane == new
        err = capsys.readouterr().err
        assert f"{' '.join(old)} is deprecated" in err and f"use --plane {new}" in err
    assert p.parse_args(["train", "geometry", "--data", "d", "--out", "o", "--track-plane"]).plane == "track"
    assert p.parse_args(["compare", "--data", "d", "--out", "o", "--track-plane"]).plane == "track"
    with pytest.raises(SystemExit):
        p.parse_args(["train", "geometry", "--data", "d", "--out", "o", "--plane", "lanes"])
    # what another command (bevgs map) takes: some of the planes, the old --track-plane beside
    q = argparse.ArgumentParser()
    add_plane_argument(q, "the model", planes=("car", "track", "track-past"), old=OLD_TRACK_PLANE)
    assert q.parse_args(["--track-plane", "past"]).plane == "track-past" and q.parse_args([]).plane == "car"
    with pytest.raises(ValueError, match="unknown planes"):
        add_plane_argument(argparse.ArgumentParser(), "x", planes=("car", "road"))

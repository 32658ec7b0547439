"""The spread's scale: the model puts its bins' std out times ``spread_scale``, and
``bevgs calibrate`` fits it to the errors on training frames (``bevgs.eval.spread``)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bevgs.config import get_preset
from bevgs.eval.spread import fit_spread_factor, spread_frames


def tiny_cfg():
    cfg = get_preset("cpu")
    cfg.data.image_scale = 0.25
    cfg.model.pretrained, cfg.model.channels, cfg.model.n_anchors = False, 8, 3
    return cfg


def geometry_checkpoint(path, cfg):
    from bevgs.model.checkpoint import save_checkpoint
    from bevgs.train.geometry import build_model

    torch.manual_seed(0)
    model = build_model("bevgs", cfg)
    save_checkpoint(path, {"config": cfg.to_dict(), "branch": "geometry", "model": model.state_dict(),
                           "meta": {"arch": "bevgs"}, "epoch": 1, "step": 1})
    return path


def test_the_fit_recovers_the_factor_the_errors_were_drawn_with():
    rng = np.random.default_rng(1)
    s, p = rng.uniform(0.2, 1.5, 200_000), rng.uniform(0.0, 0.5, 200_000)
    e = rng.normal(0.0, np.sqrt((0.45 * s) ** 2 + p ** 2))
    assert fit_spread_factor(np.abs(e), s, p) == pytest.approx(0.45, rel=0.02)
    e = rng.normal(0.0, 1.3 * s)  # no plane: the errors' rms over the spread's
    assert fit_spread_factor(np.abs(e), s) == pytest.approx(1.3, rel=0.02)
    with pytest.raises(ValueError, match="spread is 0 on every cell"):
        fit_spread_factor(np.abs(e), np.zeros_like(s))
    with pytest.raises(ValueError, match="the plane's sd alone"):
        fit_spread_factor(np.full(10, 0.1), np.ones(10), np.full(10, 0.2))
    with pytest.raises(ValueError, match="NaN or inf"):
        fit_spread_factor(np.array([np.nan, 1.0]), np.ones(2))


def test_the_frames_read_are_spread_over_the_split():
    assert spread_frames(10, None) == list(range(10)) == spread_frames(10, 30)
    assert spread_frames(100, 5) == [0, 25, 50, 74, 99]


def test_the_spread_scale_scales_the_uncertainty_alone():
    from bevgs.train.geometry import build_model

    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = build_model("bevgs", cfg).eval()
    H, W = cfg.data.input_size
    image = torch.rand(1, 3, H, W)
    K = torch.tensor([[[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]]])
    R = torch.tensor([[[1.0, 0, 0], [0, 0.94, 0.34], [0, -0.34, 0.94]]])
    args = (image, K, R, torch.eye(3)[None])
    with torch.no_grad():
        a = model(*args)
        model.cfg.spread_scale = 0.4
        b = model(*args)
    torch.testing.assert_close(b["elevation"], a["elevation"])
    torch.testing.assert_close(b["uncertainty"], 0.4 * a["uncertainty"])


@pytest.mark.slow
def test_calibrate_writes_the_run_with_its_spread_fitted_to_its_errors(synth_root, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.eval.loop import evaluate
    from bevgs.model import load_model

    ckpt = geometry_checkpoint(tmp_path / "geo.pt", tiny_cfg())
    out = tmp_path / "calibrated.pt"
    assert main(["calibrate", str(ckpt), "--data", str(synth_root), "--split", "train", "--track-plane",
                 "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "with the track plane" in said and f"wrote {out}" in said
    before, after = load_model(ckpt), load_model(out)
    rec = after.meta["spread_calibration"]
    assert after.config.model.spread_scale == pytest.approx(rec["spread_scale"]) == pytest.approx(rec["factor"])
    assert rec["track_plane"] == "drive" and rec["frames"] == 6 and rec["rms_plane_sd_cm"] > 0
    # on the frames it was fitted on, the elevation's sd is now the errors' rms
    from torch.utils.data import DataLoader

    from bevgs.data.samples import open_samples
    from bevgs.plane.track_samples import TrackPlaneSamples

    ds = TrackPlaneSamples(open_samples(synth_root, after.config, "train", "geometry"), synth_root, "train",
                           after.config)
    errors, sds = [], []

    def collect(batch, out_, start):
        v = batch["valid"].bool()
        errors.append((out_["elevation"] - batch["ele_gt"])[v].numpy())

    pred = evaluate(after.model, DataLoader(ds, batch_size=3), on_batch=collect)
    valid = np.stack([ds[i]["valid"].numpy() for i in range(len(ds))])
    rms_error = np.sqrt(np.mean(np.concatenate(errors) ** 2))
    assert np.sqrt(np.mean(pred.uncertainty[valid] ** 2)) == pytest.approx(rms_error, rel=1e-3)
    # the weights are the same: only the uncertainty moved
    first = ds[0]
    batch = {k: first[k][None] for k in ("image", "K", "R_vert2cam", "R_l2c", "prior_offset_cm")}
    with torch.no_grad():
        a = before.model(**batch)
        b = after.model(**batch)
    torch.testing.assert_close(b["elevation"], a["elevation"])
    torch.testing.assert_close(b["uncertainty"], rec["factor"] * a["uncertainty"])


@pytest.mark.slow
def test_calibrate_writes_a_model_file_and_refuses_what_it_cannot_write(synth_root, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.model import export_model, load_model
    from bevgs.model.bevgs import BEVGS

    cfg = tiny_cfg()
    torch.manual_seed(0)
    path = export_model(BEVGS(cfg.model, cfg.data.input_size), cfg, tmp_path / "m.safetensors", {"name": "t"})
    out = tmp_path / "cal" / "m_cal.safetensors"
    assert main(["calibrate", str(path), "--data", str(synth_root), "--split", "train", "--frames", "3",
                 "--out", str(out)]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["name"] == "t" and meta["spread_calibration"]["frames"] == 3
    assert meta["spread_calibration"]["track_plane"] is None and meta["spread_calibration"]["rms_plane_sd_cm"] == 0
    assert out.read_bytes() == path.read_bytes()  # the weights as they were
    assert load_model(out).config.model.spread_scale == pytest.approx(meta["spread_calibration"]["factor"])
    capsys.readouterr()
    assert main(["calibrate", str(path), "--data", str(synth_root), "--out", str(tmp_path / "x.pt")]) == 2
    assert "a model file is written as a .safetensors file" in capsys.readouterr().err
    onnx = tmp_path / "g.onnx"
    onnx.write_bytes(b"not a graph")
    assert main(["calibrate", str(onnx), "--data", str(synth_root), "--out", str(tmp_path / "y.pt")]) == 2
    assert "calibrate the run or model file, then export it again" in capsys.readouterr().err


@pytest.mark.slow
def test_frames_read_to_calibrate_or_evaluate_are_never_augmented(synth_root, tmp_path, monkeypatch):
    """A run trained with ``--augment`` keeps it in its config; what reads its training
    split to score or fit it must see the frames as they are."""
    from bevgs.cli import main
    from bevgs.data import samples

    cfg = tiny_cfg()
    cfg.data.augment = True
    ckpt = geometry_checkpoint(tmp_path / "aug.pt", cfg)
    calls = []
    real = samples.photometric_augment
    monkeypatch.setattr(samples, "photometric_augment", lambda s, *a, **k: calls.append(s["time"]) or real(s, *a, **k))
    assert main(["calibrate", str(ckpt), "--data", str(synth_root), "--frames", "2", "--out", str(tmp_path / "c.pt")]) == 0
    assert main(["eval", "--data", str(synth_root), "--split", "train", "--ckpt", str(ckpt), "--limit", "2",
                 "--out", str(tmp_path / "e"), "--no-examples"]) == 0
    assert calls == []
    assert len(samples.open_samples(synth_root, cfg, "train", augment=True)[0]) and len(calls) == 1  # a trainer's

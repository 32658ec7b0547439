"""Texture branch: elevation-guided query, SH layout, the full model, views, training and evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bevgs.config import get_preset
from bevgs.frames import GEOMETRY_GRID, StereoCamera, elevation_to_y, project, scale_intrinsics, vert2cam
from bevgs.model.bevgs import BEVGS, view_matrices
from bevgs.model.texture import TextureNet, surface_points, upsample_to
from bevgs.rig import RSRD_RIG  # the camera of every render test

torch.set_num_threads(2)

SCALE = 0.125  # 66 x 120 input


def tiny_cfg(texture_factor=1, upsample=2):
    cfg = get_preset("cpu")
    cfg.data.image_scale = SCALE
    cfg.model.pretrained = False
    cfg.model.channels = 8
    cfg.model.n_anchors = 3
    cfg.model.texture_factor = texture_factor
    cfg.model.gaussian_upsample = upsample
    return cfg


def _camera(pitch_deg=19.0, roll_deg=1.0):
    K = scale_intrinsics(RSRD_RIG.K, SCALE)
    return K, vert2cam(np.deg2rad(pitch_deg), np.deg2rad(roll_deg))


def _bumpy_elevation():
    rows, cols = torch.meshgrid(torch.arange(164.0), torch.arange(64.0), indexing="ij")
    h = 6.0 * torch.sin(rows / 9.0) + 4.0 * torch.cos(cols / 7.0)
    h[60:90, 20:40] -= 10.0  # a deep pothole
    return h


def test_elevation_guidance_samples_the_pixel_where_the_surface_point_projects():
    cfg = tiny_cfg()
    H, W = cfg.data.input_size
    net = TextureNet(cfg.model, (H, W), query="elevation", encoder=False)
    h_feat, w_feat = 17, 30  # the 1/4 feature map of a 66 x 120 image
    vv, uu = torch.meshgrid(torch.arange(h_feat, dtype=torch.float32), torch.arange(w_feat, dtype=torch.float32),
                            indexing="ij")
    feats = torch.stack([uu, vv] + [torch.zeros_like(uu)] * 6)[None]  # channel 0 = u, 1 = v: bilinear-exact
    K, R = _camera()
    elev = _bumpy_elevation()
    f_bev, valid = net.query(feats, torch.tensor(K, dtype=torch.float32)[None],
                             torch.tensor(R, dtype=torch.float32)[None], elev[None])
    # Independent expectation with bevgs.frames (NumPy, float64): the cell centre at the
    # PREDICTED elevation, rotated into the camera, projected with the feature map's K.
    x, z = GEOMETRY_GRID.centres()
    pts = np.stack([x, elevation_to_y(elev.numpy().astype(np.float64)), z], axis=-1)
    uv, depth = project(scale_intrinsics(K, w_feat / W), pts @ R.T)
    inside = (depth > 0.1) & (uv[..., 0] >= 0) & (uv[..., 0] <= w_feat - 1) & (uv[..., 1] >= 0) & \
             (uv[..., 1] <= h_feat - 1)
    assert inside.sum() > 2000
    got = f_bev[0, :2].permute(1, 2, 0).numpy()
    np.testing.assert_allclose(got[inside], uv[inside], atol=2e-3)
    assert valid[0].numpy()[inside].all()
    # The query really follows the elevation: on a flat road the pothole cells read other pixels.
    f_flat, _ = net.query(feats, torch.tensor(K, dtype=torch.float32)[None], torch.tensor(R, dtype=torch.float32)[None],
                          torch.zeros(1, 164, 64))
    shift = (f_flat[0, :2] - f_bev[0, :2]).norm(dim=0).numpy()
    assert shift[60:90, 20:40][inside[60:90, 20:40]].min() > 0.05


def test_surface_points_upsample_elevation_like_the_gaussians():
    cfg = tiny_cfg(texture_factor=2, upsample=2)
    grid = GEOMETRY_GRID.refined(2)
    elev = _bumpy_elevation()[None]
    pts = surface_points(elev, grid)
    assert pts.shape == (1, 328, 128, 3)
    from bevgs.render import GridGaussians

    g = GridGaussians.from_elevation(elev, torch.zeros(1, 328 * 128, 4, 3), grid=grid)
    torch.testing.assert_close(pts.reshape(1, -1, 3), g.means)
    const = upsample_to(torch.full((1, 164, 64), 3.0), (328, 128))
    torch.testing.assert_close(const, torch.full((1, 328, 128), 3.0))
    assert cfg.model.texture_grid_shape == (328, 128) and cfg.model.gaussian_grid_shape == (656, 256)


@pytest.mark.slow
def test_bevgs_outputs_gaussians_on_the_predicted_surface():
    cfg = tiny_cfg()
    H, W = cfg.data.input_size
    torch.manual_seed(0)
    model = BEVGS(cfg.model, (H, W)).eval()
    K, R = _camera()
    image = torch.rand(1, 3, H, W)
    Kt, Rt = torch.tensor(K, dtype=torch.float32)[None], torch.tensor(R, dtype=torch.float32)[None]
    with torch.no_grad():
        out = model(image, Kt, Rt)
    n = 328 * 128
    g = out["gaussians"]
    assert out["elevation"].shape == (1, 164, 64) and out["uncertainty"].shape == (1, 164, 64)
    assert g.means.shape == (1, n, 3) and g.sh.shape == (1, n, 4, 3) and g.opacities.shape == (1, n)
    assert torch.allclose(g.scales, torch.full_like(g.scales, cfg.model.gaussian_scale))
    assert torch.allclose(g.quats[..., 0], torch.ones(1, n))
    # Centres: x, z of the Gaussian grid, y from the predicted elevation (up-sampled).
    y = elevation_to_y(upsample_to(out["elevation"], (328, 128))).reshape(1, n)
    torch.testing.assert_close(g.means[..., 1], y)
    x, z = GEOMETRY_GRID.refined(2).centres()
    torch.testing.assert_close(g.means[0, :, 0], torch.tensor(x, dtype=torch.float32).reshape(-1))
    torch.testing.assert_close(g.means[0, :, 2], torch.tensor(z, dtype=torch.float32).reshape(-1))
    # A fresh model renders the input image's colours (the colour skip: colour = C0 DC + 0.5),
    # with no view dependence yet; without the skip, a mid-grey road (SH near zero).
    from bevgs.render import SH_C0

    assert (g.sh[..., 0, :] * SH_C0 + 0.5 - out["base_rgb"]).abs().max() < 0.05
    assert g.sh[..., 1:, :].abs().max() < 0.2
    cfg.model.texture_skip = "none"
    with torch.no_grad():
        plain = BEVGS(cfg.model, (H, W), geometry=model.geometry).eval()(image, Kt, Rt)
    assert plain["sh"].abs().max() < 0.2 and "base_rgb" not in plain


@pytest.mark.slow
def test_frozen_geometry_stays_in_eval_mode_and_gets_no_gradient():
    cfg = tiny_cfg()
    model = BEVGS(cfg.model, cfg.data.input_size).train()
    assert model.texture.training and not model.geometry.training
    assert not any(p.requires_grad for p in model.geometry.parameters())
    assert all(p.requires_grad for p in model.texture.parameters())
    shared = BEVGS(cfg.model, cfg.data.input_size, geometry=model.geometry, texture_arch="shared")
    assert shared.texture.encoder is None and shared.texture.query_mode == "elevation"
    anchors = BEVGS(cfg.model, cfg.data.input_size, geometry=model.geometry, texture_arch="anchors")
    assert anchors.texture.query_mode == "anchors" and anchors.texture.anchors.shape == (164, 64, 3, 3)
    with pytest.raises(ValueError, match="unknown texture architecture"):
        BEVGS(cfg.model, cfg.data.input_size, geometry=model.geometry, texture_arch="nope")


def test_view_matrices_follow_the_stereo_camera():
    K, R = _camera()
    B = 2
    nR = torch.tensor(vert2cam(0.01, 0.0), dtype=torch.float32)  # any rotation will do
    batch = {"image": torch.zeros(B, 3, 66, 120), "K": torch.tensor(K, dtype=torch.float32).expand(B, 3, 3),
             "R_vert2cam": torch.tensor(R, dtype=torch.float32).expand(B, 3, 3), "baseline": torch.full((B,), 0.12),
             "next_R": nR.expand(B, 3, 3), "next_T": torch.tensor([0.0, 0.02, -1.5]).expand(B, 3)}
    V = view_matrices(batch, ("left", "right", "next"))
    cam = StereoCamera(K, R, 0.12, 120, 66)
    np.testing.assert_allclose(V[1, 0].numpy(), cam.viewmat_left(), atol=1e-6)
    np.testing.assert_allclose(V[1, 1].numpy(), cam.viewmat_right(), atol=1e-6)
    np.testing.assert_allclose(V[1, 2].numpy(), cam.viewmat_other(nR.double().numpy(), [0.0, 0.02, -1.5]),
                               atol=1e-6)


# ------------------------------------------------------------------ training


def make_geometry_run(run, augment: bool = False):
    """An (untrained) tiny geometry run in the checkpoint format, for the texture branch to freeze."""
    from bevgs.train import Trainer
    from bevgs.train.geometry import GeometryTask, build_model

    cfg = tiny_cfg(upsample=1)  # 10k Gaussians: quick to render
    cfg.data.augment = augment
    cfg.model.texture_backbone = "tf_mobilenetv3_small_minimal_100"  # the texture runs inherit it: quick
    cfg.train.batch_size = 2
    model = build_model("bevgs", cfg)
    fake = [{"image": torch.zeros(3, 66, 120)}] * 2
    tr = Trainer(model, GeometryTask(), cfg, run, fake, meta={"arch": "bevgs", "pretrained_backbone": False},
                 progress=False)
    run.mkdir(parents=True, exist_ok=True)
    cfg.save(run / "config.json")
    tr.save()
    return run


@pytest.fixture(scope="module")
def geometry_run(tmp_path_factory):
    return make_geometry_run(tmp_path_factory.mktemp("geo"))


@pytest.mark.slow
def test_texture_training_lowers_the_colour_loss_and_evaluates(synth_root, geometry_run, tmp_path):
    from bevgs.eval import run_full_eval
    from bevgs.model import load_model
    from bevgs.train import train_texture

    run = tmp_path / "tex"
    overrides = {"model": {"gaussian_scale": 0.016}, "train": {"epochs": 5, "batch_size": 2, "lr": 3e-3}}
    res = train_texture(synth_root, geometry_run, run, overrides=overrides, val_split=None, limit=2,
                        progress=False, log=lambda *_: None)
    assert res.step == 5 and (run / "checkpoints" / "last.pt").is_file()
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["texture_pretrained"] is False  # asked for no pretraining, says so
    # Both frames form the one batch of every step, so the step losses are on the same data.
    losses = [r["loss"] for r in res.history["train"]]
    assert len(losses) == 5 and losses[-1] < losses[0] - 0.01, losses
    trained = load_model(run)
    assert trained.branch == "texture" and trained.source == "texture run" and trained.meta["texture_arch"] == "bevgs"
    assert not any(p.requires_grad for p in trained.model.geometry.parameters())

    # Full-model evaluation: geometry keys plus novel views; LPIPS null with a reason offline.
    out = tmp_path / "eval"
    r = run_full_eval(synth_root, out, run, limit=1, batch_size=1, progress=False, lpips_weights=tmp_path / "none.pth")
    m = json.loads((out / "metrics.json").read_text())
    for view in ("right", "next"):
        assert set(m[view]) >= {"psnr", "ssim", "lpips", "n_samples"}
        assert m[view]["lpips"] is None and "not found" in m[view]["lpips_unavailable"]
    assert 5 < m["right"]["psnr"] < 60 and 0 < m["right"]["ssim"] <= 1 and 5 < m["right"]["psnr_common"] < 60
    assert m["next"]["n_samples"] >= 1 and "aae_cm" in m and r["texture_arch"] == "bevgs"
    # the warp baseline beside the model, over the same pixels
    for view in ("right", "next"):
        w = m["warp"][view]
        assert w["n_samples"] == m[view]["n_samples"] and 0.5 < w["coverage"] <= 1.0
        assert 10 < w["psnr"] < 60
    assert list(out.glob("examples/novel_right_best_*.png")) and list(out.glob("examples/novel_next_worst_*.png"))
    assert (out / "novel_view.csv").read_text().startswith("view,index,time,psnr")
    # The same model with its novel views scored at twice its input size: the model sees the
    # same input (same elevation), the views, the warp and the examples are at the new size.
    out2 = tmp_path / "eval_x2"
    run_full_eval(synth_root, out2, run, limit=1, batch_size=1, progress=False, lpips_weights=tmp_path / "none.pth",
                  view_scale=0.25)
    m2 = json.loads((out2 / "metrics.json").read_text())
    assert m["novel_view_size"] == [66, 120] and m2["novel_view_size"] == [132, 240]
    assert m2["aae_cm"] == pytest.approx(m["aae_cm"], abs=1e-6)
    for view in ("right", "next"):
        assert m2[view]["n_samples"] == m[view]["n_samples"] == m2["warp"][view]["n_samples"]
        assert 5 < m2[view]["psnr"] < 60 and m2[view]["psnr"] != m[view]["psnr"]
        assert 0.5 < m2["warp"][view]["coverage"] <= 1.0
    assert list(out2.glob("examples/novel_next_best_*.png"))

    # Resume continues the same run for more epochs.
    res2 = train_texture(synth_root, None, run, overrides={"train": {"epochs": 6}}, resume=True, val_split=None,
                         limit=2, progress=False, log=lambda *_: None)
    assert res2.epochs == 6 and res2.step == 6


@pytest.mark.slow
def test_cli_train_texture_refuses_to_overwrite(synth_root, geometry_run, tmp_path):
    from bevgs.cli import main

    out = tmp_path / "cli"
    args = ["train", "texture", "--data", str(synth_root), "--geometry", str(geometry_run), "--out", str(out),
            "--epochs", "1", "--batch-size", "2", "--limit", "2", "--max-steps-per-epoch", "1", "--val-limit", "1",
            "--arch", "anchors"]
    assert main(args) == 0
    ck = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert ck["meta"]["texture_arch"] == "anchors"
    val = ck["history"]["epochs"][-1]["val"]  # novel views of the validation split, every epoch
    assert 5 < val["psnr_right"] < 60 and 5 < val["psnr_next"] < 60 and 0 < val["ssim_next"] <= 1
    assert main(args) == 2  # already trained: a clear error, not an overwrite
    # bevgs refine on that run: per-frame PLYs and curve, a summary with PSNR per iteration.
    ref = tmp_path / "refine"
    assert main(["refine", "--ckpt", str(out), "--data", str(synth_root), "--out", str(ref), "--iterations", "2",
                 "--report-at", "1,2"]) == 0
    summary = json.loads((ref / "summary.json").read_text())
    assert len(summary["mean_psnr_curve"]["next"]) == 3 and summary["ms_per_iteration"] > 0
    assert set(summary["psnr_at"]["right"]) == {"0", "1", "2"}
    frame = ref / summary["frames"][0]
    assert (frame / "refined.ply").is_file() and (frame / "predicted.ply").is_file() and (frame / "curve.csv").is_file()


@pytest.mark.slow
def test_cli_train_texture_augment_takes_effect(synth_root, tmp_path, monkeypatch):
    """``--augment`` is the texture run's own setting: it augments the training frames when
    given, and a run without it is not augmented even on a geometry run trained with it."""
    import bevgs.data.samples as samples
    from bevgs.cli import main

    calls = []
    real = samples.photometric_augment
    monkeypatch.setattr(samples, "photometric_augment", lambda s, *a, **k: calls.append(s["time"]) or real(s))
    geo = make_geometry_run(tmp_path / "geo_aug", augment=True)
    base = ["train", "texture", "--data", str(synth_root), "--geometry", str(geo), "--epochs", "1",
            "--batch-size", "2", "--limit", "2", "--max-steps-per-epoch", "1", "--val-split", "none"]
    assert main(base + ["--out", str(tmp_path / "plain")]) == 0
    assert json.loads((tmp_path / "plain" / "config.json").read_text())["data"]["augment"] is False
    assert calls == []  # not inherited from the geometry run
    assert main(base + ["--out", str(tmp_path / "aug"), "--augment"]) == 0
    assert json.loads((tmp_path / "aug" / "config.json").read_text())["data"]["augment"] is True
    assert len(calls) == 2  # both training frames of the one step were augmented
    ck = torch.load(tmp_path / "aug" / "checkpoints" / "last.pt", weights_only=True)
    assert ck["config"]["data"]["augment"] is True


@pytest.mark.slow
def test_loading_a_geometry_run_keeps_its_config(synth_root, tmp_path):
    """The networks are built without ImageNet weights (the checkpoint has them), but the
    loaded config, and the config.json an evaluation writes, stay as the run was trained."""
    from bevgs.eval import run_geometry_eval
    from bevgs.model import load_model

    run = make_geometry_run(tmp_path / "geo")
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    ck["config"]["model"]["pretrained"] = True  # as a run trained from ImageNet weights records it
    torch.save(ck, run / "checkpoints" / "last.pt")
    loaded = load_model(run, branch="geometry")
    assert loaded.config.model.pretrained is True and loaded.source == "geometry run"
    run_geometry_eval(synth_root, tmp_path / "eval", ckpt=run, limit=1, progress=False, examples=False)
    assert json.loads((tmp_path / "eval" / "config.json").read_text())["model"]["pretrained"] is True


@pytest.mark.slow
def test_texture_run_on_a_model_files_geometry_and_refusing_another_preset(synth_root, geometry_run, tmp_path):
    """``--geometry`` takes a model file (its geometry frozen, the texture trained anew, the
    texture fields from the preset); ``--init`` of a run of another preset is refused."""
    from bevgs.model import export_model, load_model
    from bevgs.model.checkpoint import CheckpointError
    from bevgs.train import train_texture

    geo = load_model(geometry_run, branch="geometry")
    full = BEVGS(geo.config.model, geo.config.data.input_size, geometry=geo.model)
    path = export_model(full, geo.config, tmp_path / "m.safetensors")
    run = tmp_path / "tex"
    res = train_texture(synth_root, path, run, overrides={"train": {"epochs": 1, "batch_size": 2}}, val_split=None,
                        limit=2, progress=False, log=lambda *_: None)
    assert res.step == 1
    trained = load_model(run)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["model"]["texture_skip"] == "colour" and cfg["model"]["texture_backbone"] == "tf_efficientnet_lite0"
    assert cfg["model"]["texture_pretrained"] is True  # E_t starts from the offline EfficientNet-Lite0 weights
    for k, v in geo.model.state_dict().items():  # the model file's geometry (float16), frozen
        if v.is_floating_point():
            torch.testing.assert_close(trained.model.geometry.state_dict()[k], v.half().float(), msg=k)
    ck = torch.load(run / "checkpoints" / "last.pt", weights_only=True)
    ck["config"]["preset"] = "paper"
    torch.save(ck, tmp_path / "paper.pt")
    with pytest.raises(CheckpointError, match="preset"):
        train_texture(synth_root, geometry_run, tmp_path / "tex2", init=tmp_path / "paper.pt", val_split=None,
                      limit=2, progress=False, log=lambda *_: None)


def test_texture_fields_come_from_the_preset_and_the_command_line_not_the_geometry_run():
    from bevgs.train.texture import TEXTURE_FIELDS, texture_config

    geo = get_preset("cpu")
    geo.model.gaussian_antialiased = False  # as written by a geometry run trained before the preset said True
    geo.model.texture_patch = 7
    geo.model.channels = 48  # a geometry setting: kept
    cfg = texture_config(geo, pretrained_geometry=True)
    preset = get_preset("cpu").model
    assert all(getattr(cfg.model, f) == getattr(preset, f) for f in TEXTURE_FIELDS)
    assert cfg.model.gaussian_antialiased is True and cfg.model.texture_patch == 3 and cfg.model.channels == 48
    asked = texture_config(geo, True, {"model": {"texture_patch": 5, "gaussian_antialiased": False}})
    assert asked.model.texture_patch == 5 and asked.model.gaussian_antialiased is False


@pytest.mark.slow
def test_the_models_common_score_is_over_exactly_the_pixels_the_warp_is_scored_on(synth_root):
    from torch.utils.data import DataLoader

    from bevgs.data.samples import open_samples
    from bevgs.data.manifest import nominal_camera_height
    from bevgs.eval.full import NovelViewScorer, WarpScores, predict_views
    from bevgs.eval.loop import evaluate
    from bevgs.losses import splat_mask
    from bevgs.metrics.image import masked_psnr
    from bevgs.model.bevgs import target_views
    from bevgs.model.warp import warp_views

    cfg = tiny_cfg()
    torch.manual_seed(0)
    model = BEVGS(cfg.model, cfg.data.input_size).eval()
    dataset = open_samples(synth_root, cfg, "test", "texture", with_next=True, limit=2)
    height = nominal_camera_height(synth_root)
    scorer = NovelViewScorer(None, "auto", warp=WarpScores(height))
    with torch.no_grad():
        evaluate(model, DataLoader(dataset, batch_size=2), "cpu", False, scorer)
    # the same numbers by hand: the model's render over (splatted & reached by the warp)
    batch = next(iter(DataLoader(dataset, batch_size=2)))
    _, rgb, alpha = predict_views(model, batch, ("left", "right"))
    mask = splat_mask(alpha)[:, 1]
    _, valid = warp_views(batch, ("right",), height)
    region = mask & valid[:, 0]
    assert 0 < region.sum() < mask.sum()  # the warp misses part of the splatted pixels: the test bites
    want = masked_psnr(rgb[:, 1], target_views(batch, ("right",))[:, 0], region)
    got = torch.tensor([r["psnr"] for r in scorer.common.rows["right"]])
    torch.testing.assert_close(got, want, rtol=0, atol=1e-4)
    s = scorer.summary()["right"]
    assert s["psnr_common"] == pytest.approx(float(want.mean()), abs=1e-4)
    assert s["psnr"] == pytest.approx(float(masked_psnr(rgb[:, 1], target_views(batch, ("right",))[:, 0],
                                                         mask).mean()), abs=1e-4)
    assert 0 < s["ssim_common"] <= 1

"""Trainer, checkpoints, resume, the geometry task, evaluation reports and the CLI."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch
from torch import nn

from bevgs.config import get_preset
from bevgs.frames import HALF_PI, rot_x, scale_intrinsics, vert2cam
from bevgs.model.checkpoint import CheckpointError, load_checkpoint
from bevgs.train import Trainer, lr_factor
from bevgs.losses import elevation_loss
from bevgs.rig import RSRD_RIG
from bevgs.train.geometry import GeometryTask, build_model, train_geometry

torch.set_num_threads(2)

RSRD_K = RSRD_RIG.K
SCALE = 0.125  # 66 x 120 input: small enough for CPU tests, the full 164 x 64 output


class FakeRoads(torch.utils.data.Dataset):
    """Samples shaped like RSRDDataset's, made up on the spot (no files)."""

    def __init__(self, n: int, seed: int = 0, scale: float = SCALE):
        g = torch.Generator().manual_seed(seed)
        H, W = round(528 * scale), round(960 * scale)
        self.items = []
        for i in range(n):
            tilt = float(torch.rand((), generator=g)) * 4 - 2
            ele = tilt * torch.linspace(-1, 1, 164)[:, None].expand(164, 64).clone()
            ele[60:80, 20:30] -= 5.0  # a pothole
            valid = torch.rand(164, 64, generator=g) > 0.3
            img = torch.rand(3, H, W, generator=g) * 0.2 + 0.4
            img[:, H // 2:, :] += 0.1 * tilt  # the image says something about the tilt
            R_vert2cam = vert2cam(np.deg2rad(17 + i % 4), 0.01 * (i % 3))
            self.items.append({
                "image": img.clamp(0, 1), "K": torch.tensor(scale_intrinsics(RSRD_K, scale), dtype=torch.float32),
                "R_vert2cam": torch.tensor(R_vert2cam, dtype=torch.float32),
                "R_l2c": torch.tensor(R_vert2cam @ rot_x(HALF_PI), dtype=torch.float32),  # a level car
                "ele_gt": ele, "ele_mask": valid, "valid": valid, "time": f"20230317{i:06d}.000",
                "sequence": f"seq{i % 2}"})

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        return self.items[i]


def small_cfg(epochs=1, batch=2, lr=1e-3):
    cfg = get_preset("cpu")
    cfg.data.image_scale = SCALE
    cfg.model.pretrained = False
    cfg.model.channels = 8
    cfg.model.n_anchors = 3
    cfg.train.epochs, cfg.train.batch_size, cfg.train.lr = epochs, batch, lr
    return cfg


class TinyGeo(nn.Module):
    """A few hundred parameters with GeometryNet's interface (for fast trainer tests)."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3, padding=1)
        self.head = nn.Conv2d(4, 1, 1)

    def forward(self, image, K, R_vert2cam):
        x = nn.functional.adaptive_avg_pool2d(torch.relu(self.conv(image)), (164, 64))
        return {"elevation": 10 * self.head(x).squeeze(1)}


# ------------------------------------------------------------------ schedule


def test_lr_decays_linearly_to_one_twentieth():
    assert lr_factor(0, 11, 0.05) == 1.0
    assert lr_factor(10, 11, 0.05) == pytest.approx(0.05)
    assert lr_factor(5, 11, 0.05) == pytest.approx(0.525)
    t = Trainer(TinyGeo(), GeometryTask(), small_cfg(epochs=3, batch=2), "/nonexistent-not-written",
                FakeRoads(4), progress=False)
    lrs = []
    for _ in range(t.total_steps):
        lrs.append(t.optimizer.param_groups[0]["lr"])
        t.optimizer.step()
        t.scheduler.step()
    assert lrs[0] == pytest.approx(1e-3) and lrs[-1] == pytest.approx(5e-5)
    assert np.allclose(np.diff(lrs), np.diff(lrs)[0])


def test_elevation_loss_uses_valid_cells_only():
    pred = torch.zeros(1, 164, 64)
    gt = torch.zeros(1, 164, 64)
    valid = torch.zeros(1, 164, 64, dtype=torch.bool)
    gt[0, 0, 0], valid[0, 0, 0] = 3.0, True  # smooth L1 (beta 1): 3 - 0.5
    gt[0, 1, 1], valid[0, 1, 1] = 0.5, True  # 0.5 * 0.5^2
    gt[0, 2, 2] = 100.0  # invalid
    assert elevation_loss(pred, gt, valid).item() == pytest.approx((2.5 + 0.125) / 2)
    empty = elevation_loss(pred.requires_grad_(), gt, torch.zeros_like(valid))
    assert empty.item() == 0.0 and empty.requires_grad


# ------------------------------------------------------------------ training


@pytest.mark.slow
def test_two_training_steps_lower_the_loss(tmp_path):
    from bevgs.model import GeometryNet

    cfg = small_cfg(batch=2, lr=5e-4)
    torch.manual_seed(0)
    net = GeometryNet(cfg.model, cfg.data.input_size)
    data = FakeRoads(2)
    t = Trainer(net, GeometryTask(), cfg, tmp_path / "run", data, progress=False)
    batch = torch.utils.data.default_collate([data[0], data[1]])

    def loss_now():
        net.train()  # the same BN mode the step uses
        with torch.no_grad():
            return GeometryTask().loss(net, batch)[0].item()

    before = loss_now()
    l1, _ = t.train_step(batch)
    l2, logs = t.train_step(batch)
    after = loss_now()
    assert t.step == 2
    assert l2 < l1 and after < before
    assert "grad_norm" in logs and logs["grad_norm"] > 0


def test_fit_writes_checkpoints_config_and_curves(tmp_path):
    cfg = small_cfg(epochs=2, batch=2)
    t = Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "run", FakeRoads(4), val_set=FakeRoads(2, seed=1),
                progress=False, meta={"arch": "tiny"})
    res = t.fit()
    assert res.step == 4 and res.epochs == 2
    run = tmp_path / "run"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["epoch_001.pt", "epoch_002.pt", "last.pt"]
    assert not list(run.rglob("*.tmp"))  # atomic writes leave no temporaries
    ck = load_checkpoint(run, expected_preset="cpu", branch="geometry")
    assert ck["step"] == 4 and ck["epoch"] == 2 and ck["bevgs_version"]
    assert {"model", "optimizer", "scheduler", "scaler", "history", "meta"} <= set(ck)
    assert ck["config"].train.epochs == 2 and ck["meta"]["arch"] == "tiny"
    assert json.loads((run / "config.json").read_text())["preset"] == "cpu"
    curves = json.loads((run / "stats" / "curves.json").read_text())
    assert [e["epoch"] for e in curves["epochs"]] == [1, 2]
    assert {"aae_cm", "rmse_cm", "over_5mm_pct", "loss"} <= set(curves["epochs"][0]["val"])
    assert curves["train"][0]["step"] == 1


class CrashAt(GeometryTask):
    def __init__(self, step):
        super().__init__()
        self.calls, self.crash = 0, step

    def loss(self, model, batch):
        self.calls += 1
        if self.calls == self.crash:
            raise KeyboardInterrupt("simulated crash")
        return super().loss(model, batch)


def test_resume_continues_from_saved_step_and_matches_uninterrupted_run(tmp_path):
    cfg = small_cfg(epochs=3, batch=2)
    data = FakeRoads(6)  # 3 steps per epoch
    torch.manual_seed(1)
    ref = Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "ref", data, progress=False)
    ref.fit()

    torch.manual_seed(1)
    crashed = Trainer(TinyGeo(), CrashAt(5), cfg, tmp_path / "run", data, progress=False)
    with pytest.raises(KeyboardInterrupt):
        crashed.fit()  # crashes in epoch 2, after the epoch-1 checkpoint
    assert load_checkpoint(tmp_path / "run")["step"] == 3

    torch.manual_seed(123)  # a different init: the checkpoint must override it
    again = Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "run", data, progress=False)
    again.resume()
    assert (again.epoch, again.step) == (1, 3)
    assert again.optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * lr_factor(3, 9, 0.05))
    res = again.fit()
    assert res.step == 9
    for (k, a), b in zip(ref.model.state_dict().items(), again.model.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    assert [e["step"] for e in res.history["epochs"]] == [3, 6, 9]


def test_checkpoint_with_other_preset_or_missing_file_is_a_clear_error(tmp_path):
    cfg = small_cfg(epochs=1)
    Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "run", FakeRoads(2), progress=False).fit()
    with pytest.raises(CheckpointError, match=r"preset 'cpu'.*'paper'"):
        load_checkpoint(tmp_path / "run", expected_preset="paper")
    paper = get_preset("paper")
    paper.model.pretrained = False
    with pytest.raises(CheckpointError, match="preset"):
        Trainer(TinyGeo(), GeometryTask(), paper, tmp_path / "run", FakeRoads(2), progress=False).resume()
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "nope.pt")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        load_checkpoint(tmp_path / "empty")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(CheckpointError, match="texture"):
        load_checkpoint(tmp_path / "run", branch="texture")


@pytest.mark.slow
def test_averaged_checkpoints_are_the_mean_of_their_weights_and_refuse_what_does_not_fit(tmp_path):
    from bevgs.cli import main
    from bevgs.model.checkpoint import average_checkpoints, save_checkpoint

    cfg = small_cfg(epochs=3, batch=2)
    torch.manual_seed(0)
    Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "run", FakeRoads(4), progress=False).fit()
    ck = tmp_path / "run" / "checkpoints"
    assert main(["average", str(tmp_path / "run"), "--last", "2", "--out", str(tmp_path / "avg.pt")]) == 0
    avg = load_checkpoint(tmp_path / "avg.pt", expected_preset="cpu", branch="geometry")
    two = [load_checkpoint(ck / f"epoch_00{i}.pt")["model"] for i in (2, 3)]
    for k, v in avg["model"].items():
        torch.testing.assert_close(v, (two[0][k] + two[1][k]) / 2, msg=k)
        assert not torch.equal(v, two[1][k])  # the weights moved between the epochs
    assert avg["step"] == 6 and [s["step"] for s in avg["meta"]["averaged_from"]] == [4, 6]
    # It is read like any checkpoint, and refused where only a real run's state will do.
    model = TinyGeo()
    model.load_state_dict(avg["model"])
    with pytest.raises(CheckpointError, match="no optimiser state.*--init"):
        Trainer(TinyGeo(), GeometryTask(), cfg, tmp_path / "again", FakeRoads(4), progress=False).resume(
            tmp_path / "avg.pt")
    with pytest.raises(CheckpointError, match="same weights"):
        average_checkpoints([ck / "epoch_003.pt", ck / "last.pt"])
    with pytest.raises(CheckpointError, match="at least two"):
        average_checkpoints([ck / "epoch_003.pt"])
    other = load_checkpoint(ck / "epoch_001.pt")
    other["config"].model.offset_bins = 20
    other["config"] = other["config"].to_dict()
    save_checkpoint(tmp_path / "other.pt", other)
    with pytest.raises(CheckpointError, match="model differs"):
        average_checkpoints([tmp_path / "other.pt", ck / "epoch_003.pt"])
    # Texture checkpoints: only over one frozen geometry.
    for name, src, g in (("t1.pt", "epoch_002.pt", 0.0), ("t2.pt", "epoch_003.pt", 1.0)):
        t = load_checkpoint(ck / src)
        t.update(branch="texture", config=t["config"].to_dict(),
                 model={**t["model"], "geometry.w": torch.full((2,), g)})
        save_checkpoint(tmp_path / name, t)
    with pytest.raises(CheckpointError, match="frozen geometry differs"):
        average_checkpoints([tmp_path / "t1.pt", tmp_path / "t2.pt"])
    assert main(["average", str(ck / "epoch_003.pt"), "--out", str(tmp_path / "x.pt")]) == 2
    assert main(["average", str(ck / "epoch_002.pt"), str(ck / "epoch_003.pt"), "--out",
                 str(tmp_path / "x.safetensors")]) == 2
    assert main(["average", str(tmp_path / "run"), "--last", "4", "--out", str(tmp_path / "x.pt")]) == 2
    assert not (tmp_path / "x.pt").exists()


# -------------------------------------------------- geometry run end to end


@pytest.fixture
def fake_splits(monkeypatch):
    """Point the data layer at in-memory fake splits (no RSRD files needed)."""
    import bevgs.data.samples as samples

    splits = {"train": FakeRoads(2, seed=0), "test": FakeRoads(2, seed=5)}
    monkeypatch.setattr(samples, "RSRDDataset", lambda root, split, config: splits[split])
    return splits


@pytest.mark.slow
def test_cli_train_eval_compare(tmp_path, fake_splits, monkeypatch, capsys):
    import bevgs.config as bc
    from bevgs.cli import main

    real = bc.get_preset

    def tiny_preset(name):  # the cpu preset at test size
        cfg = real(name)
        small = small_cfg()
        cfg.data, cfg.model = small.data, small.model
        return cfg

    monkeypatch.setattr(bc, "get_preset", tiny_preset)
    run = tmp_path / "run"
    assert main(["train", "geometry", "--data", "fake", "--preset", "cpu", "--out", str(run), "--epochs", "1",
                 "--batch-size", "2", "--no-pretrained", "--val-split", "none"]) == 0
    info = json.loads((run / "run.json").read_text())
    assert info["arch"] == "bevgs" and info["steps"] == 1 and info["pretrained_backbone"] is False
    # A finished run is not silently overwritten; --resume with more epochs continues it.
    assert main(["train", "geometry", "--data", "fake", "--out", str(run)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(["train", "geometry", "--data", "fake", "--out", str(run), "--resume", "--epochs", "2",
                 "--val-split", "none"]) == 0
    assert load_checkpoint(run)["step"] == 2

    ev = tmp_path / "eval"
    assert main(["eval", "--data", "fake", "--ckpt", str(run), "--out", str(ev)]) == 0
    m = json.loads((ev / "metrics.json").read_text())
    assert {"aae_cm", "rmse_cm", "over_5mm_pct", "n_samples", "segment_aae_cm"} <= set(m)
    assert m["n_samples"] == 2 and len(m["segment_aae_cm"]) == 15
    rows = list(csv.DictReader((ev / "per_sample.csv").open()))
    assert len(rows) == 2
    assert m["aae_cm"] == pytest.approx(np.mean([float(r["aae_cm"]) for r in rows]), rel=1e-5)
    examples = sorted(p.name.split("_")[0] for p in (ev / "examples").glob("*.png"))
    assert examples == ["best", "median", "relief", "worst"] and (ev / "segment_aae.png").stat().st_size > 0
    # The mean of the run's two epochs is evaluated like the run itself.
    assert main(["average", str(run), "--last", "2", "--out", str(tmp_path / "avg.pt")]) == 0
    assert main(["eval", "--data", "fake", "--ckpt", str(tmp_path / "avg.pt"), "--out", str(tmp_path / "ev2"),
                 "--no-examples"]) == 0
    assert json.loads((tmp_path / "ev2" / "metrics.json").read_text())["n_samples"] == 2

    assert main(["eval", "--data", "fake", "--ckpt", str(run), "--preset", "paper", "--out", str(ev)]) == 2
    assert "--overwrite" in capsys.readouterr().err  # an earlier result is never mixed with a new one
    assert main(["eval", "--data", "fake", "--ckpt", str(run), "--preset", "paper", "--out", str(ev),
                 "--overwrite"]) == 2
    assert "preset 'cpu'" in capsys.readouterr().err
    assert main(["eval", "--data", "fake", "--ckpt", str(tmp_path / "missing"), "--out", str(ev)]) == 2
    assert "not found" in capsys.readouterr().err

    flat = tmp_path / "flat"
    assert main(["eval", "--data", "fake", "--baseline", "flat", "--preset", "cpu", "--out", str(flat),
                 "--no-examples"]) == 0
    fm = json.loads((flat / "metrics.json").read_text())
    gts = fake_splits["test"]
    expect = np.mean([float(s["ele_gt"][s["valid"]].abs().mean()) for s in gts])
    assert fm["aae_cm"] == pytest.approx(expect, rel=1e-5)

    cmp_dir = tmp_path / "cmp"
    assert main(["compare", "--data", "fake", "--out", str(cmp_dir), "--run", f"bevgs={run}",
                 "--baselines", "flat,car-plane,plane-fit", "--no-examples"]) == 0
    table = json.loads((cmp_dir / "comparison.json").read_text())
    assert [r["name"] for r in table["rows"]] == ["bevgs", "flat", "car-plane", "plane-fit"]
    by_name = {r["name"]: r for r in table["rows"]}
    # a level car at the nominal height: the car plane is the reference plane, as the flat road
    assert by_name["car-plane"]["aae_cm"] == pytest.approx(by_name["flat"]["aae_cm"], abs=0.05)
    assert by_name["plane-fit"]["aae_cm"] < by_name["flat"]["aae_cm"]  # the oracle knows each frame's tilt
    assert "oracle" in (cmp_dir / "comparison.md").read_text()
    assert table["rows"][0]["aae_cm"] == pytest.approx(m["aae_cm"])
    assert "| BEV-GS geometry |" in (cmp_dir / "comparison.md").read_text()
    assert by_name["bevgs"]["spearman_rho"] == pytest.approx(m["uncertainty_calibration"]["spearman_rho"])
    assert by_name["flat"]["spearman_rho"] is None  # no uncertainty: no rho


def test_train_geometry_records_pretrained_and_refuses_flat(tmp_path):
    with pytest.raises(ValueError, match="no parameters"):
        train_geometry("x", small_cfg(), tmp_path / "r", arch="flat", train_set=FakeRoads(2))


@pytest.mark.slow
def test_init_starts_a_new_run_from_another_runs_weights(tmp_path):
    from bevgs.model.checkpoint import init_from_checkpoint

    cfg = small_cfg(epochs=1)
    src = train_geometry("x", cfg, tmp_path / "src", train_set=FakeRoads(2), val_split=None, progress=False)
    assert src.step > 0
    trained = load_checkpoint(tmp_path / "src")["model"]
    res = train_geometry("x", small_cfg(epochs=1, lr=1e-12), tmp_path / "ft", train_set=FakeRoads(2),
                         val_split=None, progress=False, init=tmp_path / "src")
    ft = load_checkpoint(tmp_path / "ft")
    assert res.step == src.step and ft["step"] == src.step  # its own schedule, from step 0
    assert ft["meta"]["init_from"].endswith("last.pt")
    for k, v in trained.items():  # lr 1e-12: the weights are still the source run's (BN statistics move)
        if v.is_floating_point() and "running_" not in k:
            torch.testing.assert_close(ft["model"][k], v, atol=1e-6, rtol=0, msg=k)
    with pytest.raises(CheckpointError, match="arch is 'bevgs'"):
        train_geometry("x", small_cfg(), tmp_path / "rb", arch="roadbev", train_set=FakeRoads(2), val_split=None,
                       progress=False, init=tmp_path / "src")
    with pytest.raises(CheckpointError, match="do not fit this model"):
        init_from_checkpoint(TinyGeo(), tmp_path / "src", "geometry", "cpu")
    with pytest.raises(CheckpointError, match="preset"):
        init_from_checkpoint(TinyGeo(), tmp_path / "src", "geometry", "paper")


def test_cli_sets_the_geometry_runs_channels_and_input_size(capsys):
    from bevgs.cli import build_parser, main
    from bevgs.commands._args import overrides_from_args
    from bevgs.config import apply_overrides

    args = build_parser().parse_args(["train", "geometry", "--data", "d", "--out", "o", "--channels", "48",
                                      "--image-scale", "0.75"])
    cfg = apply_overrides(get_preset("cpu"), overrides_from_args(args, "geometry"))
    assert cfg.model.channels == 48 and cfg.data.input_size == (396, 720)
    unset = apply_overrides(get_preset("cpu"), overrides_from_args(
        build_parser().parse_args(["train", "geometry", "--data", "d", "--out", "o"]), "geometry"))
    assert unset.model.channels == 32 and unset.data.input_size == (264, 480)  # the preset's
    with pytest.raises(SystemExit):
        build_parser().parse_args(["train", "geometry", "--data", "d", "--out", "o", "--image-scale", "1.5"])
    assert "must be in (0, 1]" in capsys.readouterr().err
    assert main(["train", "geometry", "--data", "d", "--out", "o", "--channels", "0"]) == 2
    assert "--channels must be positive" in capsys.readouterr().err


@pytest.mark.slow
def test_a_run_can_start_from_the_shipped_models_geometry_and_texture(shipped):
    """``--init shipped`` (or a model file): the new run's branch holds the model file's
    weights; a file whose branch means something else is refused, saying what differs."""
    from bevgs.model.loading import build_full_model, init_branch
    from bevgs.model.model_file import ModelFileError

    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    geo = build_model("bevgs", cfg)
    assert init_branch(geo, "shipped", "geometry", cfg, "bevgs").endswith(".safetensors")
    for k, v in shipped.model.geometry.state_dict().items():
        torch.testing.assert_close(geo.state_dict()[k], v, rtol=0, atol=0, msg=k)

    full = build_full_model(shipped.config, shipped.arch)
    before = {k: v.clone() for k, v in full.geometry.state_dict().items()}
    init_branch(full, "shipped", "texture", shipped.config, shipped.arch)
    for k, v in shipped.model.texture.state_dict().items():
        torch.testing.assert_close(full.texture.state_dict()[k], v, rtol=0, atol=0, msg=k)
    for k, v in full.geometry.state_dict().items():  # the texture run's geometry is its own
        torch.testing.assert_close(v, before[k], rtol=0, atol=0, msg=k)

    with pytest.raises(ModelFileError, match="geometry branch is 'bevgs'"):
        init_branch(geo, "shipped", "geometry", cfg, "roadbev")
    cfg.model.geometry_prior = "none"
    with pytest.raises(ModelFileError, match="geometry_prior is 'car-plane'"):
        init_branch(build_model("bevgs", cfg), "shipped", "geometry", cfg, "bevgs")
    with pytest.raises(ModelFileError, match="preset"):
        init_branch(geo, "shipped", "geometry", get_preset("paper"), "bevgs")

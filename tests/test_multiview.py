"""The learned multi-view geometry (``bevgs.model.multiview``, ``bevgs.train.multiview``).

An untrained tiny head on tiny inputs: a small mono net (random weights) on a frame of the
session's synthetic dataset, the sweep over its right view alone (no pose refinement, a
few seconds), the cache, the checkpoint, eval's source check and resume.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from bevgs.config import get_preset
from bevgs.model import multiview as MV
from bevgs.model import multiview_sweep as MVS
from bevgs.model.registry import build_geometry_model
from bevgs.train import multiview as TMV


def tiny_mono(size=(32, 64)):
    cfg = get_preset("cpu")
    mc = dataclasses.replace(cfg.model, pretrained=False, channels=8)
    torch.manual_seed(0)
    return build_geometry_model("bevgs", mc, size).eval()


def frame_batch(root, split="train", index=1, sources=("right",)):
    ds = TMV.open_frames(root, split, get_preset("cpu"), sources)
    return ds, TMV.batch_of(ds[index])


def randomise_head(model, seed=1, scale=0.05, plane=True):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.head.out[-1].parameters():
            p.copy_(torch.randn(p.shape, generator=g) * scale)
        if not plane:  # the best plane's gain: a plane fit is a search, moved ~0.05 cm by float16 rounding
            model.head.out[-1].weight[-1].zero_()
            model.head.out[-1].bias[-1].zero_()


def run(model, b):
    from bevgs.model.inputs import run_model

    return run_model(model, b)


@pytest.mark.slow
def test_zero_logits_give_the_mono_prediction_with_or_without_sources(synth_root):
    model = MV.MultiViewGeometry(tiny_mono(), sources=("right",)).eval()
    _, b = frame_batch(synth_root)
    mono, sd = model.mono_prediction(b["image"].float(), b["K"].float(), b["R_vert2cam"].float(), b["R_l2c"].float())
    model.use_sources(())
    out = run(model, b)
    assert torch.allclose(out["elevation"], mono, atol=1e-5)
    assert not out["sources_present"].any()
    model.use_sources(("right",))
    out = run(model, b)  # the sweep is there, but a zero-initialised head adds nothing to the mono prediction
    assert out["sources_present"][0, 0] and out["visible"].any()
    assert torch.allclose(out["elevation"], mono, atol=1e-5)
    with torch.no_grad():
        model.head.out[-1].bias[-1] = 1  # the plane's gain: mono x the sweep's best plane
    assert not torch.allclose(run(model, b)["elevation"], mono, atol=1e-3)
    assert out["uncertainty"].shape == mono.shape and bool((out["uncertainty"] > 0).all())


def test_the_mono_branch_gets_the_frame_resized_with_its_intrinsics():
    K = torch.tensor([[[1000.0, 0, 498.0], [0, 1000.0, 259.0], [0, 0, 1]]])
    Ks = MV.scale_K(K, 0.5, 0.5)
    from bevgs.frames import scale_intrinsics

    assert torch.allclose(Ks[0].double(), torch.as_tensor(scale_intrinsics(K[0].numpy(), 0.5)), atol=1e-4)


@pytest.mark.slow
def test_the_cache_round_trips(synth_root, tmp_path):
    model = MV.MultiViewGeometry(tiny_mono(), sources=("right",)).eval()
    randomise_head(model, plane=False)
    ds, b = frame_batch(synth_root)
    live = run(model, b)
    model.sweep_cache = tmp_path / "eval_cache"  # the evaluation's cache: written, then read
    first = run(model, b)
    assert len(list(model.sweep_cache.glob("*.pt"))) == 1
    again = run(model, b)
    assert torch.allclose(first["elevation"], again["elevation"])
    assert torch.allclose(live["elevation"], again["elevation"], atol=0.02)  # float16 features
    assert not torch.allclose(live["elevation"], live["mono"], atol=1e-3)  # the head does act
    # the training cache gives the head the same inputs as the live sweep
    files = TMV.build_cache(model, ds, [1], tmp_path / "train_cache", {"test": 1}, log=lambda *a, **k: None)
    rec = TMV.load_records(files)
    batch = TMV.collate(rec, ("right",))
    out = MV.fuse(model.head, batch["slots"], batch["mono"], batch["mono_sd"], batch["prior"], model.offsets)
    assert torch.allclose(out["elevation"], live["elevation"], atol=0.02)
    live_plane = MV.sweep_plane(MVS.stack_slots([MVS.sweep_features(
        b["image"].float(), b["K"].float(), b["R_vert2cam"].float(), batch["prior"], b, ("right",), model.offsets)],
        1, MVS.N_BINS, batch["prior"]), model.offsets)
    assert bool(live_plane[1][0]) and float((live_plane[0] - batch["plane"][0]).abs().max()) < 0.1
    with pytest.raises(ValueError, match="other settings"):
        MVS.check_cache_settings(tmp_path / "train_cache", {"test": 2})


@pytest.fixture(scope="module")
def mv_run(synth_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("mv") / "run"
    lines = []
    TMV.train_multiview(synth_root, out, geometry="shipped", sources=("right",), epochs=1, limit=2, val_drives=1,
                        log=lambda *a, **k: lines.append(" ".join(map(str, a))))
    return out, lines


@pytest.mark.slow
def test_the_checkpoint_records_its_sources_and_load_model_rebuilds_it(mv_run):
    from bevgs.model import load_model
    from bevgs.model.checkpoint import load_checkpoint

    out, lines = mv_run
    assert any(line.startswith("cache 1/2") for line in lines) and any("epoch 1/1" in line for line in lines)
    ck = load_checkpoint(out)
    assert ck["meta"]["arch"] == "multiview" and ck["meta"]["arch_options"]["sources"] == ["right"]
    loaded = load_model(out, branch="geometry")
    assert isinstance(loaded.model, MV.MultiViewGeometry) and loaded.model.sources == ("right",)
    for k, v in ck["model"].items():
        assert torch.equal(loaded.model.state_dict()[k], v)
    with pytest.raises(ValueError, match="not trained with \\['prev'\\]"):
        loaded.model.use_sources(("right", "prev"))


def test_eval_refuses_a_source_the_model_does_not_take(mv_run, synth_root, tmp_path, capsys):
    from bevgs.cli import main

    out, _ = mv_run
    assert main(["eval", "--data", str(synth_root), "--ckpt", str(out), "--sources", "prev", "--out",
                 str(tmp_path / "e"), "--no-examples", "--limit", "1"]) != 0
    err = capsys.readouterr()
    assert "takes the sources ['right']" in (err.err + err.out)


@pytest.mark.slow
def test_eval_fuses_a_multiview_run_s_frames_with_their_later_frames(mv_run, synth_root, tmp_path):
    import json

    from bevgs.cli import main

    out, _ = mv_run
    ev = tmp_path / "later"
    assert main(["eval", "--data", str(synth_root), "--ckpt", str(out), "--later-frames", "1", "--out", str(ev),
                 "--no-examples"]) == 0
    m = json.loads((ev / "metrics.json").read_text())
    assert m["multiview"]["sources"] == ["right"] and m["later_frames"]["n_frames_with_later"] == 1
    assert "later frame" in m["label"]


def test_train_resumes_from_its_checkpoint(mv_run, synth_root):
    from bevgs.model.checkpoint import load_checkpoint

    out, _ = mv_run
    lines = []
    with pytest.raises(FileExistsError):
        TMV.train_multiview(synth_root, out, sources=("right",), epochs=2, limit=2, val_drives=1, log=lines.append)
    TMV.train_multiview(synth_root, out, sources=("right",), epochs=2, limit=2, val_drives=1, resume=True,
                        log=lambda *a, **k: lines.append(" ".join(map(str, a))))
    assert not any(line.startswith("cache 1/") for line in lines)  # the cached frames are not recomputed
    assert any("resumed" in line for line in lines) and any("epoch 2/2" in line for line in lines)
    ck = load_checkpoint(out)
    assert ck["epoch"] == 2 and len(ck["history"]) == 2

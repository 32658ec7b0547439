"""The learned relief read-out (``bevgs.model.relief_head``) and its training
(``bevgs.train.relief_head``, ``bevgs train relief-head``)."""

from __future__ import annotations

import json

import pytest
import torch

from bevgs import frames as F
from bevgs import sweep as SW
from bevgs.model.relief_head import (FEATURES, ReliefHead, ReliefHeadError, detrend, load_relief_head,
                                     relief_features, save_relief_head, shipped_relief_head_path)

SHAPE = F.GEOMETRY_GRID.shape


def _maps(seed=0, B=2):
    g = torch.Generator().manual_seed(seed)
    ms = detrend(torch.randn(B, *SHAPE, generator=g))
    vs = detrend(torch.randn(B, *SHAPE, generator=g))
    views_sd = torch.rand(B, *SHAPE, generator=g) * 5 + 0.5
    views_sd[:, :10] = float("inf")  # a band no view measured
    mono_sd = torch.rand(B, *SHAPE, generator=g) + 0.3
    return ms, vs, views_sd, mono_sd


def test_detrend_removes_the_plane_and_keeps_the_shape():
    plane = SW.plane_map(torch.tensor([[1.5, -0.4, 0.7]], dtype=torch.float64)).float()
    bump = torch.zeros(1, *SHAPE)
    bump[0, 60:70, 20:30] = 2.0
    out = detrend(plane + bump)
    torch.testing.assert_close(out, detrend(bump), atol=1e-5, rtol=0)
    assert float(SW.plane_fit(out, torch.ones_like(out)).abs().max()) < 1e-5
    assert float(detrend(plane).abs().max()) < 1e-5


def test_an_untrained_head_is_the_mean_of_the_two_shapes():
    ms, vs, views_sd, mono_sd = _maps()
    shape, b = ReliefHead().read_out(ms, vs, views_sd, mono_sd)
    unmeasured = torch.isinf(views_sd)
    mean = detrend(0.5 * (ms + torch.where(unmeasured, 0.0, vs)))
    torch.testing.assert_close(shape, mean, atol=1e-5, rtol=0)
    torch.testing.assert_close(b, mono_sd, atol=1e-5, rtol=1e-5)


def test_the_features_mark_the_cells_no_view_measured():
    ms, vs, views_sd, mono_sd = _maps()
    x = relief_features(ms, vs, views_sd, mono_sd)
    assert x.shape == (2, len(FEATURES), *SHAPE) and bool(torch.isfinite(x).all())
    measured = x[:, FEATURES.index("views_measured")]
    assert bool((measured[:, :10] == 0).all()) and bool((measured[:, 10:] == 1).all())
    assert bool((x[:, FEATURES.index("views_shape_cm"), :10] == 0).all())


def test_a_trained_head_keeps_the_plane_and_changes_the_shape(tmp_path):
    torch.manual_seed(1)
    head = ReliefHead(width=8, dilations=(1, 2))
    torch.nn.init.normal_(head.out.weight, std=0.5)
    ms, vs, views_sd, mono_sd = _maps(2)
    with torch.no_grad():
        shape, b = head.read_out(ms, vs, views_sd, mono_sd)
    assert float(SW.plane_fit(shape, torch.ones_like(shape)).abs().max()) < 1e-4  # the plane stays the views'
    assert float((shape - detrend(0.5 * (ms + vs))).abs().mean()) > 0.01
    assert bool((b > 0).all())
    path = save_relief_head(head, tmp_path / "h.safetensors", {"note": "test"})
    back, meta = load_relief_head(path)
    assert meta["note"] == "test" and meta["width"] == 8 and meta["dilations"] == [1, 2]
    with torch.no_grad():
        s2, b2 = back.read_out(ms, vs, views_sd, mono_sd)
    torch.testing.assert_close(s2, shape)
    torch.testing.assert_close(b2, b)


def test_a_bad_relief_head_file_says_which_file_and_what_is_wrong(tmp_path):
    with pytest.raises(ReliefHeadError, match="not found"):
        load_relief_head(tmp_path / "none.safetensors")
    path = save_relief_head(ReliefHead(width=8, dilations=(1,)), tmp_path / "h.safetensors")
    meta = json.loads(path.with_suffix(".json").read_text())
    path.with_suffix(".json").write_text(json.dumps({**meta, "format": "other"}))
    with pytest.raises(ReliefHeadError, match=r"h\.json: not a relief-head file"):
        load_relief_head(path)
    path.with_suffix(".json").write_text(json.dumps({**meta, "features": ["a"]}))
    with pytest.raises(ReliefHeadError, match="reads features"):
        load_relief_head(path)
    path.with_suffix(".json").write_text(json.dumps({**meta, "width": 16}))
    with pytest.raises(ReliefHeadError, match="do not fit"):
        load_relief_head(path)
    path.with_suffix(".json").write_text(json.dumps(meta))
    path.write_bytes(b"not safetensors")
    with pytest.raises(ReliefHeadError, match=r"h\.safetensors: not a readable relief head"):
        load_relief_head(path)


def test_the_shipped_relief_head_loads_and_was_trained():
    head, meta = load_relief_head(None)
    assert shipped_relief_head_path().is_file()
    assert float(head.out.weight.detach().abs().max()) > 0  # not the untrained mean
    assert meta["sources"] == ["right"] and meta["best"]["val_aae_cm"] > 0


def test_relief_head_is_refused_where_it_does_not_apply(tmp_path, capsys):
    from bevgs.cli import main

    out = str(tmp_path / "o")
    assert main(["eval", "--data", str(tmp_path), "--out", out, "--sources", "right", "--relief-head", "none"]) == 2
    assert "give --sweep-readout relief" in capsys.readouterr().err
    assert main(["compare", "--data", str(tmp_path), "--out", out, "--sources", "right", "--relief-head", "none"]) == 2
    assert "give --sweep-readout relief" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # refused before anything was written
    assert main(["eval", "--data", str(tmp_path), "--out", out, "--baseline", "sweep", "--sources", "right",
                 "--sweep-readout", "relief", "--relief-head", "none"]) == 2
    assert "the sweep baseline has no model" in capsys.readouterr().err


@pytest.mark.slow
def test_training_caches_trains_resumes_and_the_head_is_read_by_eval(synth_root, tmp_path, capsys):
    from bevgs.cli import main
    from bevgs.train.relief_head import train_relief_head

    run = tmp_path / "run"
    res = train_relief_head(synth_root, run, epochs=2, batch_size=2, val_drives=1)
    assert res["epochs_done"] == 2 and res["train_frames"] > 0 and res["val_frames"] > 0
    assert len(res["history"]) == 2 and (run / "relief_head.safetensors").is_file()
    cached = sorted((run / "cache" / "data0").glob("*.pt"))
    assert len(cached) == 6  # the train split: 3 chunks of 2 frames
    stamps = [p.stat().st_mtime_ns for p in cached]
    with pytest.raises(FileExistsError, match="--resume"):
        train_relief_head(synth_root, run, epochs=3)
    res = train_relief_head(synth_root, run, epochs=3, batch_size=2, val_drives=1, resume=True)
    assert res["epochs_done"] == 3 and len(res["history"]) == 3
    assert [p.stat().st_mtime_ns for p in cached] == stamps  # the cache was reused, not recomputed
    with pytest.raises(ValueError, match="sources"):
        train_relief_head(synth_root, run, sources="right,next", epochs=4, resume=True)
    out = tmp_path / "ev"
    assert main(["eval", "--data", str(synth_root), "--sources", "right", "--sweep-readout", "relief",
                 "--relief-head", str(run / "relief_head.safetensors"), "--out", str(out), "--no-examples",
                 "--threads", "2"]) == 0
    rep = json.loads((out / "metrics.json").read_text())
    assert rep["relief_head"].endswith("relief_head.safetensors") and "learned relief head" in rep["label"]
    capsys.readouterr()

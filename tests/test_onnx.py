"""ONNX deployment: the shipped model exported, run by onnxruntime beside PyTorch, and
``bevgs reconstruct --ckpt M.onnx`` without bevgs's networks."""

import json
import pickle

import numpy as np
import pytest
import torch

pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
pytest.importorskip("onnx", reason="the onnx extra is not installed")

from bevgs.cli import main  # noqa: E402
from bevgs.deploy import OnnxModel, OnnxModelError  # noqa: E402
from bevgs.deploy.onnx_export import OnnxExportError, PredictorGraph, check_inputs, export_onnx  # noqa: E402
from bevgs.model import load_model  # noqa: E402


def _frame(root):
    """A synthetic frame: (image path, calibration path, index path)."""
    idx = sorted((root / "filenames" / "train").glob("*.pkl"))[0]
    rec = pickle.loads(idx.read_bytes())[0]
    seq = rec["path"].split("/", 1)[1]
    return (root / "train" / seq / "left_half" / f"{rec['time']}.jpg",
            root / "calib" / f"calib_{rec['time'][:8]}_half.pkl", idx)


def _batch(root, shipped):
    """Two frames of the synthetic test set as the shipped model's inputs."""
    from bevgs.data.rsrd import RSRDDataset

    ds = RSRDDataset(root, "train", config=shipped.config.data)
    return {k: torch.stack([ds[i][k] for i in (0, 3)]).float() for k in ("image", "K", "R_vert2cam", "R_l2c")}


@pytest.mark.slow
def test_shipped_model_on_onnxruntime_matches_pytorch(shipped, shipped_onnx, synth_root):
    path, meta = shipped_onnx
    assert meta["inputs"] == ["image", "K", "R_vert2cam", "R_l2c", "prior_offset_cm"]
    assert meta["outputs"] == ["elevation", "uncertainty", "sh"]
    assert meta["parity"]["elevation"] < 1e-3 and meta["parity"]["sh"] < 1e-4  # measured at export
    m = OnnxModel(path)
    assert m.config.to_dict() == shipped.config.to_dict() and m.branch == "texture"
    batch = _batch(synth_root, shipped)  # two real frames at once: the batch axis is dynamic
    with torch.no_grad():
        ref = shipped.model(batch["image"], batch["K"], batch["R_vert2cam"], R_l2c=batch["R_l2c"])
    got = m.run(*(batch[k].numpy() for k in ("image", "K", "R_vert2cam", "R_l2c")))
    assert got["elevation"].shape == (2, 164, 64) and got["sh"].shape == tuple(ref["sh"].shape)
    assert np.abs(got["elevation"] - ref["elevation"].numpy()).max() < 1e-3  # cm
    assert np.abs(got["uncertainty"] - ref["uncertainty"].numpy()).max() < 1e-3
    assert np.abs(got["sh"] - ref["sh"].numpy()).max() < 1e-4
    # without R_l2c the runtime takes the car as level, as the PyTorch model does
    level = m.run(*(batch[k].numpy() for k in ("image", "K", "R_vert2cam")))
    with torch.no_grad():
        ref_level = shipped.model(batch["image"], batch["K"], batch["R_vert2cam"])
    assert np.abs(level["elevation"] - ref_level["elevation"].numpy()).max() < 1e-3
    # the prior offset (the track plane's) is an input of the graph, per image
    offset = torch.tensor([0.7, -1.3])
    with torch.no_grad():
        ref_raised = shipped.model(batch["image"], batch["K"], batch["R_vert2cam"], R_l2c=batch["R_l2c"],
                                   prior_offset_cm=offset)
    raised = m.run(*(batch[k].numpy() for k in ("image", "K", "R_vert2cam", "R_l2c")), prior_offset_cm=offset.numpy())
    assert np.abs(raised["elevation"] - ref_raised["elevation"].numpy()).max() < 1e-3
    assert np.abs(raised["sh"] - ref_raised["sh"].numpy()).max() < 1e-4
    moved = (raised["elevation"] - got["elevation"]).mean(axis=(1, 2))
    np.testing.assert_allclose(moved, offset.numpy(), atol=0.3)  # the map follows its raised prior
    with pytest.raises(ValueError, match=r"prior_offset_cm must be \[2\]"):
        m.run(*(batch[k].numpy() for k in ("image", "K", "R_vert2cam", "R_l2c")), prior_offset_cm=np.zeros(3))


@pytest.mark.slow
def test_a_graph_exported_without_the_prior_offset_runs_and_refuses_one(tmp_path, monkeypatch):
    """Graphs written before the prior offset became an input still load; given an offset,
    they say to export again rather than drop it silently."""
    from bevgs.config import get_preset
    from bevgs.deploy import onnx_export
    from bevgs.model.geometry import GeometryNet

    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    torch.manual_seed(0)
    model = GeometryNet(cfg.model, cfg.data.input_size).eval()
    monkeypatch.setattr(onnx_export, "OPTIONAL_INPUTS", ())
    meta = export_onnx(model, cfg, tmp_path / "old.onnx")
    assert meta["inputs"] == ["image", "K", "R_vert2cam", "R_l2c"]
    m = OnnxModel(tmp_path / "old.onnx")
    assert m.extra_inputs == ("R_l2c",) and m.optional_inputs == ()
    x = {k: v.numpy() for k, v in check_inputs(cfg.data.input_size).items()}
    assert m.run(x["image"], x["K"], x["R_vert2cam"], x["R_l2c"])["elevation"].shape == (1, 164, 64)
    with pytest.raises(ValueError, match="takes no prior_offset_cm .*export the model again"):
        m.run(x["image"], x["K"], x["R_vert2cam"], x["R_l2c"], prior_offset_cm=x["prior_offset_cm"])


@pytest.mark.slow
def test_reconstruct_runs_the_onnx_model_without_bevgs_networks(shipped_onnx, synth_root, tmp_path, monkeypatch):
    from bevgs.model.bevgs import BEVGS
    from bevgs.model.geometry import GeometryNet
    from bevgs.model.texture import TextureNet

    image, calib, idx = _frame(synth_root)
    right = image.parent.parent / "right_half" / image.name
    # the track plane's offset goes into the graph; the right view's plane (no weights: bevgs.sweep) beside it
    args = [str(image), "--calib", str(calib), "--index", str(idx), "--video-frames", "2", "--track-plane",
            "--right", str(right), "--sources", "right"]
    assert main(["reconstruct", *args, "--out", str(tmp_path / "torch")]) == 0

    def refuse(*a, **k):
        raise AssertionError("a bevgs network was built")

    for cls in (GeometryNet, TextureNet, BEVGS):
        monkeypatch.setattr(cls, "__init__", refuse)
    assert main(["reconstruct", *args, "--ckpt", str(shipped_onnx[0]), "--out", str(tmp_path / "onnx")]) == 0
    a, b = (np.load(tmp_path / d / "elevation.npy") for d in ("onnx", "torch"))
    for d in ("onnx", "torch"):  # the graph takes the track plane's offset, as the torch model does
        said = json.loads((tmp_path / d / "summary.json").read_text())
        assert said["track_plane"]["points"] > 0 and said["track_plane"]["offset_given"]
        assert said["stereo_plane"]["measured"] and said["stereo_plane"]["frame"]["sources_used"] == ["right"]
    assert np.isfinite(a).sum() > 1000
    np.testing.assert_allclose(a, b, atol=1e-3, equal_nan=True)
    assert (tmp_path / "onnx" / "gaussians.ply").stat().st_size == (tmp_path / "torch" / "gaussians.ply").stat().st_size


def test_an_opset_without_grid_sample_is_refused_with_the_reason(shipped, tmp_path):
    with pytest.raises(OnnxExportError, match=r"opset 15: .*grid_sample.* needs opset 16"):
        export_onnx(shipped.model, shipped.config, tmp_path / "m.onnx", opset=15)
    with pytest.raises(OnnxExportError, match=r"opset 99: .*writes up to opset"):
        export_onnx(shipped.model, shipped.config, tmp_path / "m.onnx", opset=99)
    assert not (tmp_path / "m.onnx").exists()


@pytest.mark.slow
def test_an_operator_the_exporter_lacks_is_named(shipped, tmp_path, monkeypatch):
    """The exporter's own error, e.g. an operator of a newer opset, reaches the user by name."""
    import torch.onnx._constants as c

    monkeypatch.setattr(c, "ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET", 30)  # let a too-low opset through the pre-check
    from bevgs.deploy import onnx_export

    monkeypatch.setattr(onnx_export, "MIN_OPSET", 9)
    with pytest.raises(OnnxExportError, match=r"cannot export to ONNX opset 15: .*'aten::grid_sampler'"):
        export_onnx(shipped.model, shipped.config, tmp_path / "m.onnx", opset=15)


#: The opset and IR version of the hand-built graphs below (onnxruntime >= 1.17 loads both).
PLAIN_GRAPH_OPSET = 17
PLAIN_GRAPH_IR = 8


@pytest.mark.slow
def test_onnx_files_that_are_not_bevgs_predictors_are_refused(tmp_path, shipped_onnx):
    import onnx
    from onnx import helper, TensorProto

    with pytest.raises(OnnxModelError, match="ONNX model not found"):
        OnnxModel(tmp_path / "none.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a protobuf")
    with pytest.raises(OnnxModelError, match="onnxruntime cannot load it"):
        OnnxModel(tmp_path / "junk.onnx")
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    # opset and IR version named: onnx's defaults run ahead of what a given onnxruntime loads
    plain = helper.make_model(g, opset_imports=[helper.make_opsetid("", PLAIN_GRAPH_OPSET)], ir_version=PLAIN_GRAPH_IR)
    onnx.save(plain, tmp_path / "plain.onnx")
    with pytest.raises(OnnxModelError, match="without bevgs metadata"):
        OnnxModel(tmp_path / "plain.onnx")
    m = OnnxModel(shipped_onnx[0])
    with pytest.raises(ValueError, match=r"takes images \[B, 3, 264, 480\]"):
        m.run(np.zeros((1, 3, 100, 100), np.float32), np.eye(3)[None], np.eye(3)[None])
    with pytest.raises(ValueError, match=r"K must be \[1, 3, 3\]"):
        m.run(np.zeros((1, 3, 264, 480), np.float32), np.eye(3), np.eye(3)[None])


@pytest.mark.slow
def test_commands_that_need_the_networks_refuse_an_onnx_model(shipped_onnx):
    from bevgs.model import ModelFileError

    with pytest.raises(ModelFileError, match="runs in 'bevgs reconstruct'"):
        load_model(shipped_onnx[0])
    loaded = load_model(shipped_onnx[0], onnx_ok=True)
    assert loaded.source == "onnx model" and loaded.branch == "texture"
    with pytest.raises(ModelFileError, match="'cpu' preset, not 'paper'"):
        load_model(shipped_onnx[0], expected_preset="paper", onnx_ok=True)


def test_the_graph_of_a_geometry_model_has_no_sh(tmp_path):
    from bevgs.config import get_preset
    from bevgs.model.geometry import GeometryNet

    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    graph = PredictorGraph(GeometryNet(cfg.model, cfg.data.input_size))
    assert graph.output_names == ("elevation", "uncertainty")
    assert graph.input_names[-2:] == ("R_l2c", "prior_offset_cm")
    inputs = check_inputs(cfg.data.input_size, batch=2)
    assert inputs["image"].shape == (2, 3, *cfg.data.input_size) and float(inputs["image"].std()) > 0.05


@pytest.mark.slow
def test_a_calibrated_spread_goes_into_the_graph(tmp_path):
    """``spread_scale`` (``bevgs calibrate``) is part of the model's maths, so the graph puts
    out the calibrated uncertainty as PyTorch does."""
    from bevgs.config import get_preset
    from bevgs.model.geometry import GeometryNet

    cfg = get_preset("cpu")
    cfg.model.pretrained, cfg.model.spread_scale = False, 0.45
    torch.manual_seed(0)
    model = GeometryNet(cfg.model, cfg.data.input_size).eval()
    meta = export_onnx(model, cfg, tmp_path / "cal.onnx")
    assert meta["config"]["model"]["spread_scale"] == 0.45
    x = check_inputs(cfg.data.input_size)
    got = OnnxModel(tmp_path / "cal.onnx").run(*(x[k].numpy() for k in ("image", "K", "R_vert2cam", "R_l2c")))
    with torch.no_grad():
        want = model(x["image"], x["K"], x["R_vert2cam"], x["R_l2c"])["uncertainty"].numpy()
        model.cfg.spread_scale = 1.0
        plain = model(x["image"], x["K"], x["R_vert2cam"], x["R_l2c"])["uncertainty"].numpy()
    np.testing.assert_allclose(got["uncertainty"], want, atol=1e-3)
    np.testing.assert_allclose(want, 0.45 * plain, rtol=1e-5)

"""Do no harm, the inputs a user writes or a file claims: every class is held by tests named
after it, each with more than one input (other fields, other files, other commands).

6  a result with no valid cell is an error that says why; a partly valid one says how much
7  unknown and duplicate keys in camera, INS and config files are refused, the nearest key named
8  EXIF orientation is applied to a user's image before the size checks, and recorded
9  a camera matrix with skew (or another non-pinhole entry) is refused, naming the entry
12 bad files and options are input errors (exit 2), never "internal error"
13 ``bevgs view --port`` outside 1-65535 is an argument error; a port in use is refused at once
14 ``bevgs view`` drops (and counts) or refuses Gaussians it cannot show
15 one-line YAML errors, image size checked from the header, unknown presets, the file named
"""

from __future__ import annotations

import json
import pickle
import socket
import struct
import threading
import tracemalloc
import zlib

import numpy as np
import pytest
import torch
import yaml
from PIL import Image, ImageOps

from bevgs import validate as V
from bevgs.cli import build_parser, main
from bevgs.config import ConfigError, config_from_dict, get_preset, load_config
from bevgs.frames import GEOMETRY_GRID, StereoCamera, vert2cam
from bevgs.infer import viewer, viewer_server
from bevgs.infer.camera_file import CAMERA_KEYS, CameraFileError, load_camera_file, load_ins_record
from bevgs.infer.outputs import ResultError, check_prediction
from bevgs.infer.reconstruct import image_reading, load_user_image
from bevgs.model.model_file import ModelFileError, export_model, read_model_file
from bevgs.render import GridGaussians, save_ply
from bevgs.render.ply import PLYError, load_ply

K_RSRD = [[1004.78, 0.0, 498.22], [0.0, 1004.78, 259.52], [0.0, 0.0, 1.0]]
CAMERA = {"width": 960, "height": 540, "K": K_RSRD, "camera_height": 1.1, "pitch_deg": 19.0, "roll_deg": 0.0,
          "baseline": 0.1188}


def _camera(tmp_path, d: dict | None = None, name: str = "cam.yaml", **edits) -> "Path":  # noqa: F821
    d = dict(CAMERA if d is None else d)
    d.update(edits)
    p = tmp_path / name
    p.write_text(json.dumps(d) if name.endswith(".json") else yaml.safe_dump(d))
    return p


def _image(path, size=(960, 540), orientation: int | None = None, seed: int = 0):
    a = (np.random.default_rng(seed).random((size[1], size[0], 3)) * 255).astype(np.uint8)
    im = Image.fromarray(a)
    if orientation is None:
        im.save(path)
    else:
        exif = Image.Exif()
        exif[V.EXIF_ORIENTATION_TAG] = orientation
        im.save(path, exif=exif)
    return path


def _const_onnx(path, elevation: float, uncertainty: float = 1.0, config: dict | None = None):
    """A bevgs ONNX predictor whose graph outputs constant maps (a broken or a flat model)."""
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from onnx import TensorProto, helper, numpy_helper

    def const(name, value):
        arr = np.full((1, *GEOMETRY_GRID.shape), value, np.float32)
        return helper.make_node("Constant", [], [name], value=numpy_helper.from_array(arr, f"{name}_value"))

    f = TensorProto.FLOAT
    inputs = [helper.make_tensor_value_info("image", f, ["B", 3, "H", "W"]),
              helper.make_tensor_value_info("K", f, ["B", 3, 3]),
              helper.make_tensor_value_info("R_vert2cam", f, ["B", 3, 3])]
    outputs = [helper.make_tensor_value_info(n, f, [1, *GEOMETRY_GRID.shape]) for n in ("elevation", "uncertainty")]
    graph = helper.make_graph([const("elevation", elevation), const("uncertainty", uncertainty)], "constant",
                              inputs, outputs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"format": "bevgs-onnx-1", "config": config or get_preset("cpu").to_dict(), "branch": "geometry"}
    helper.set_model_props(model, {"bevgs": json.dumps(meta)})
    onnx.save(model, str(path))
    return path


@pytest.fixture(scope="module")
def flat_onnx(tmp_path_factory):
    return _const_onnx(tmp_path_factory.mktemp("onnx") / "flat.onnx", 0.0)


@pytest.fixture(scope="module")
def road_image(tmp_path_factory):
    return _image(tmp_path_factory.mktemp("img") / "road.jpg")


def _reconstruct(capsys, image, camera, ckpt, out, *more) -> tuple[int, str]:
    code = main(["reconstruct", str(image), "--camera", str(camera), "--ckpt", str(ckpt), "--out", str(out),
                 "--video-frames", "1", *more])
    return code, capsys.readouterr().err


def _model_file(tmp_path, edit=None, name="m"):
    """A (tiny) bevgs model file whose metadata's config is edited by ``edit(config_dict)``."""
    path = export_model(torch.nn.Linear(2, 2), get_preset("cpu"), tmp_path / f"{name}.safetensors")
    meta = json.loads(path.with_suffix(".json").read_text())
    if edit:
        edit(meta["config"])
    path.with_suffix(".json").write_text(json.dumps(meta))
    return path


# ------------------------------------------------------------------ 6: no all-NaN result with status 0


@pytest.mark.parametrize("edits", [{"pitch_deg": -9.9}, {"pitch_deg": 59.0},
                                   {"pitch_deg": 58.0, "camera_height": 0.5, "roll_deg": 5.0}])
def test_class6_a_pitch_that_puts_the_road_out_of_view_is_an_error_naming_the_pitches_that_work(
        tmp_path, capsys, flat_onnx, road_image, edits):
    cam = _camera(tmp_path, **edits)
    code, err = _reconstruct(capsys, road_image, cam, flat_onnx, tmp_path / "out")
    assert code == 2, err
    assert "no cell of the road region" in err and f"{edits['pitch_deg']:.2f} deg" in err
    assert "pitches from" in err and str(road_image) in err and "internal error" not in err
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.parametrize("elevation, uncertainty, message", [
    (float("nan"), 1.0, "elevation output is not finite"),
    (1e30, 1.0, "elevation output is outside"),
    (-float("inf"), 1.0, "elevation output is not finite"),
    (0.0, float("nan"), "uncertainty output is not"),
])
def test_class6_an_onnx_graph_that_outputs_nan_or_1e30_is_an_error(tmp_path, capsys, road_image, elevation,
                                                                   uncertainty, message):
    onnx_path = _const_onnx(tmp_path / "broken.onnx", elevation, uncertainty)
    code, err = _reconstruct(capsys, road_image, _camera(tmp_path), onnx_path, tmp_path / "out")
    assert code == 2 and message in err and str(road_image) in err
    assert "[-20, 20] cm" in err or "uncertainty" in message
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.slow
def test_class6_a_partly_valid_map_says_how_much_is_valid_and_a_full_one_too(tmp_path, capsys, flat_onnx,
                                                                             road_image):
    code, err = _reconstruct(capsys, road_image, _camera(tmp_path, pitch_deg=40.0), flat_onnx, tmp_path / "part")
    assert code == 0, err
    s = json.loads((tmp_path / "part" / "summary.json").read_text())
    v = s["valid_cells"]
    assert v["cells"] == 164 * 64 and 0 < v["valid"] < v["cells"] and v["share"] == round(v["valid"] / v["cells"], 4)
    assert v["outside_image"] == v["cells"] - v["valid"]
    assert any("cells valid" in w for w in s["warnings"])
    assert np.isfinite(np.load(tmp_path / "part" / "elevation.npy")).sum() == v["valid"]
    code, err = _reconstruct(capsys, road_image, _camera(tmp_path, pitch_deg=19.0), flat_onnx, tmp_path / "full")
    s = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert code == 0 and s["valid_cells"]["share"] == 1.0 and s["warnings"] == []


class _ConstantModel:
    """What ``predict`` calls: a model giving fixed maps (as ``map``'s per-frame path runs it)."""

    def __init__(self, elevation, uncertainty=1.0):
        self.e, self.u = elevation, uncertainty

    def eval(self):
        return self

    def __call__(self, image, K, R_vert2cam, **_):
        shape = (image.shape[0], *GEOMETRY_GRID.shape)
        return {"elevation": torch.full(shape, self.e), "uncertainty": torch.full(shape, self.u)}


@pytest.mark.parametrize("pitch, elevation, message", [(59.0, 0.0, "no cell of the road region"),
                                                       (19.0, float("nan"), "not finite"),
                                                       (19.0, 500.0, "outside")])
def test_class6_the_shared_check_holds_for_the_per_frame_path_of_map(pitch, elevation, message):
    from bevgs.infer.reconstruct import predict

    K = np.array([[502.4, 0, 249.0], [0, 502.4, 129.6], [0, 0, 1.0]])
    cam = StereoCamera(K, vert2cam(np.radians(pitch), 0.0), 0.12, 480, 264)
    with pytest.raises(ResultError, match=message):
        predict(_ConstantModel(elevation), torch.zeros(1, 3, 264, 480), cam, source="drive/frame_0003.jpg")
    e = np.full(GEOMETRY_GRID.shape, elevation, np.float32)
    with pytest.raises(ResultError, match="frame_0003.jpg: "):
        check_prediction(e, np.ones_like(e), cam, "drive/frame_0003.jpg")


def test_class6_a_valid_prediction_passes_the_check_with_its_share():
    K = np.array([[502.4, 0, 249.0], [0, 502.4, 129.6], [0, 0, 1.0]])
    for pitch, full in ((19.0, True), (35.0, False)):
        cam = StereoCamera(K, vert2cam(np.radians(pitch), 0.0), 0.12, 480, 264)
        valid, info = check_prediction(np.zeros(GEOMETRY_GRID.shape), np.ones(GEOMETRY_GRID.shape), cam, "x.jpg")
        assert info["valid"] == int(valid.sum()) and (info["share"] == 1.0) == full


# ------------------------------------------------------------------ 7: unknown and duplicate keys


@pytest.mark.parametrize("typo, meant, fmt", [("camera_heigth", "camera_height", "yaml"),
                                              ("pitch_degs", "pitch_deg", "json"),
                                              ("rol_deg", "roll_deg", "yaml"), ("basline", "baseline", "json")])
def test_class7_an_unknown_camera_key_is_refused_with_the_nearest_known_key(tmp_path, typo, meant, fmt):
    d = dict(CAMERA)
    d[typo] = d.pop(meant) if meant in d else 1.0
    p = _camera(tmp_path, d, name=f"cam.{fmt}")
    with pytest.raises(CameraFileError, match=rf"unknown key '{typo}' \(did you mean '{meant}'\?\)") as e:
        load_camera_file(p)
    assert str(p) in str(e.value)


def test_class7_an_unknown_key_with_no_near_one_is_refused_listing_the_keys(tmp_path, capsys, road_image, flat_onnx):
    p = _camera(tmp_path, exposure_ms=3.0)
    with pytest.raises(CameraFileError, match="unknown key 'exposure_ms'; expected keys") as e:
        load_camera_file(p)
    assert "did you mean" not in str(e.value) and all(k in str(e.value) for k in CAMERA_KEYS)
    code, err = _reconstruct(capsys, road_image, _camera(tmp_path, camera_heigth=1.6), flat_onnx, tmp_path / "o")
    assert code == 2 and "did you mean 'camera_height'" in err and not (tmp_path / "o").exists()


@pytest.mark.parametrize("text, name, key", [
    ("width: 960\nheight: 540\nfx: 1000\ncx: 480\ncy: 270\npitch_deg: 19\npitch_deg: 25\n", "cam.yaml", "pitch_deg"),
    ('{"width": 960, "height": 540, "fx": 1000, "cx": 480, "cy": 270, "pitch_deg": 19, "camera_height": 1.1,'
     ' "camera_height": 1.6}', "cam.json", "camera_height"),
    ("width: 960\nheight: 540\nK: [[1000, 0, 480], [0, 1000, 270], [0, 0, 1]]\nK: [[900, 0, 480], [0, 900, 270], "
     "[0, 0, 1]]\npitch_deg: 19\n", "cam.yml", "K"),
])
def test_class7_a_duplicate_camera_key_is_refused_naming_the_key_and_the_file(tmp_path, text, name, key):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(CameraFileError, match=f"duplicate key '{key}'") as e:
        load_camera_file(p)
    assert str(p) in str(e.value)
    if name != "cam.json":
        assert f"{p}:" in str(e.value) and "line" in str(e.value)  # where the second one is


def test_class7_k_and_fx_that_disagree_are_refused_rather_than_one_ignored(tmp_path):
    with pytest.raises(CameraFileError, match=r"'fx' = 900.0 but K\[0\]\[0\]"):
        load_camera_file(_camera(tmp_path, fx=900.0))
    with pytest.raises(CameraFileError, match=r"'cy' = 100.0 but K\[1\]\[2\]"):
        load_camera_file(_camera(tmp_path, name="c.json", cy=100.0))
    assert load_camera_file(_camera(tmp_path, fx=1004.78)).K[0, 0] == pytest.approx(1004.78)  # the same: fine


@pytest.mark.parametrize("text, message", [
    ('{"yaw": 200.0, "pitch": 1.0, "roll": 0.5, "pich": 2.0}', "unknown key 'pich' \\(did you mean 'pitch'\\?\\)"),
    ('{"yaw": 200.0, "pitch": 1.0, "roll": 0.5, "pitch": -3.0}', "duplicate key 'pitch'"),
    ('{"yaw": 200.0, "pitch": 1.0, "roll": 0.5, "heading": 3.0}', "unknown key 'heading'"),
])
def test_class7_the_ins_record_file_has_the_same_key_rules(tmp_path, text, message):
    p = tmp_path / "ins.json"
    p.write_text(text)
    with pytest.raises(CameraFileError, match=message) as e:
        load_ins_record(p)
    assert str(p) in str(e.value)


def test_class7_a_full_rsrd_record_is_still_a_valid_ins_file(tmp_path):
    rec = {"time": "20230317065805.000", "lon": 121.19, "lat": 31.07, "alt": 7306.2, "vel_e": 3243.6,
           "vel_n": -8685.6, "yaw": 202.9, "roll": 0.92, "pitch": -1.46, "path": "dense/seq"}
    p = tmp_path / "ins.json"
    p.write_text(json.dumps(rec))
    assert load_ins_record(p)["pitch"] == pytest.approx(-1.46)


@pytest.mark.parametrize("reader", ["model file", "run config", "onnx metadata"])
def test_class7_model_configs_refuse_unknown_and_duplicate_keys(tmp_path, reader):
    def typo(cfg):
        cfg["model"]["chanels"] = cfg["model"].pop("channels")

    if reader == "model file":
        with pytest.raises(ModelFileError, match=r"unknown key 'chanels' \(did you mean 'channels'\?\)"):
            read_model_file(_model_file(tmp_path, typo))
        path = _model_file(tmp_path, name="dup")
        meta = path.with_suffix(".json")
        meta.write_text(meta.read_text().replace('"channels": 32,', '"channels": 32, "channels": 64,'))
        with pytest.raises(ModelFileError, match="duplicate key 'channels'") as e:
            read_model_file(path)
        assert str(meta) in str(e.value)
    elif reader == "run config":
        d = get_preset("cpu").to_dict()
        typo(d)
        (tmp_path / "config.json").write_text(json.dumps(d))
        with pytest.raises(ConfigError, match="did you mean 'channels'"):
            load_config(tmp_path)
        (tmp_path / "config.json").write_text('{"preset": "cpu", "preset": "paper"}')
        with pytest.raises(ConfigError, match="duplicate key 'preset'"):
            load_config(tmp_path)
    else:
        d = get_preset("cpu").to_dict()
        typo(d)
        from bevgs.deploy import OnnxModel, OnnxModelError

        with pytest.raises(OnnxModelError, match="did you mean 'channels'"):
            OnnxModel(_const_onnx(tmp_path / "typo.onnx", 0.0, config=d))


# ------------------------------------------------------------------ 8: EXIF orientation


@pytest.mark.parametrize("orientation, fmt", [(6, "jpg"), (8, "png"), (3, "jpg"), (5, "png")])
def test_class8_the_exif_orientation_is_applied_as_a_viewer_shows_the_image(tmp_path, orientation, fmt):
    stored = (540, 960) if orientation in (5, 6, 7, 8) else (960, 540)
    p = _image(tmp_path / f"photo.{fmt}", stored, orientation)
    im = load_user_image(p)
    assert im.size == (960, 540) and im.mode == "RGB"
    expected = np.asarray(ImageOps.exif_transpose(Image.open(p)).convert("RGB"))
    assert np.array_equal(np.asarray(im), expected)
    reading = image_reading(im)
    assert reading["exif_orientation"] == orientation and reading["applied"] == V.EXIF_ORIENTATIONS[orientation]
    with Image.open(p) as raw:
        assert V.check_image_header(raw, p) == (960, 540)  # the size as shown, from the header alone


@pytest.mark.slow
def test_class8_reconstruct_reads_a_rotated_photo_upright_and_records_it(tmp_path, capsys, flat_onnx):
    p = _image(tmp_path / "phone.jpg", (540, 960), 6)
    code, err = _reconstruct(capsys, p, _camera(tmp_path), flat_onnx, tmp_path / "out")
    assert code == 0, err
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["image_reading"] == {"exif_orientation": 6, "applied": "rotated 270 (90 clockwise)"}
    plain = _image(tmp_path / "plain.jpg")
    code, err = _reconstruct(capsys, plain, _camera(tmp_path), flat_onnx, tmp_path / "out2")
    s = json.loads((tmp_path / "out2" / "summary.json").read_text())
    assert code == 0 and s["image_reading"] == {"exif_orientation": 1, "applied": "none"}


def test_class8_the_size_check_is_of_the_upright_image(tmp_path, capsys, flat_onnx):
    p = _image(tmp_path / "phone.jpg", (960, 540), 6)  # shown as 540 x 960: not the camera's 960 x 540
    code, err = _reconstruct(capsys, p, _camera(tmp_path), flat_onnx, tmp_path / "out")
    assert code == 2 and "the image is 540x960" in err and str(p) in err


# ------------------------------------------------------------------ 9: skew and other non-pinhole entries


@pytest.mark.parametrize("entry, value", [((0, 1), 2.0), ((1, 0), 1.0), ((2, 0), 1e-3), ((2, 1), -0.5),
                                          ((2, 2), 2.0)])
def test_class9_a_camera_matrix_that_is_not_zero_skew_pinhole_is_refused_naming_the_entry(tmp_path, entry, value):
    K = [row[:] for row in K_RSRD]
    K[entry[0]][entry[1]] = value
    for name in ("cam.yaml", "cam.json"):
        p = _camera(tmp_path, K=K, name=name)
        with pytest.raises(CameraFileError, match=rf"'K\[{entry[0]}\]\[{entry[1]}\]'") as e:
            load_camera_file(p)
        assert str(p) in str(e.value)
        if entry == (0, 1):
            assert "skew" in str(e.value)


def test_class9_a_negligible_skew_is_taken_as_zero(tmp_path):
    K = [row[:] for row in K_RSRD]
    K[0][1] = 1e-4  # 1e-7 fx
    spec = load_camera_file(_camera(tmp_path, K=K))
    assert spec.K[0, 1] == 0.0


def test_class9_a_calibration_pickle_with_skew_is_refused_too(tmp_path):
    from bevgs.data import DatasetError
    from bevgs.data.rsrd import load_calibration

    R = np.array([[0.99997107, 0.00674081, 0.00352317], [0.00550804, -0.32233659, -0.9466091],
                  [-0.00524526, 0.94660112, -0.3223644]])
    cal = {"K": np.array([[997.7, 3.0, 498.2], [0, 997.7, 259.4], [0, 0, 1.0]]), "B": 118.9, "R": R,
           "T": np.array([0.049, -0.279, -0.121]), "Width": 960, "Height": 540}
    p = tmp_path / "calib_20230317_half.pkl"
    p.write_bytes(pickle.dumps(cal))
    with pytest.raises(DatasetError, match=r"'K\[0\]\[1\]' \(the skew\)"):
        load_calibration(p)
    cal["K"][0, 1] = 0.0
    p.write_bytes(pickle.dumps(cal))
    assert load_calibration(p).K[0, 1] == 0.0


# ------------------------------------------------------------------ 12: bad input is not an internal error


def _ply_header(n: int, fmt: str = "binary_little_endian", props=("x", "y", "z")) -> bytes:
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n}", *[f"property float {p}" for p in props],
             "end_header"]
    return ("\n".join(lines) + "\n").encode()


@pytest.mark.parametrize("content, message", [
    (b"hello, this is a text file\n", "not a PLY file"),
    (_ply_header(2_000_000_000) + b"\0" * 64, "announces 2000000000 vertex elements"),
    (_ply_header(1000) + b"\0" * 100, "truncated or its header is wrong"),
    (_ply_header(500, "ascii") + b"1 2 3\n", "truncated or its header is wrong"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n", "no 'end_header'"),
    (b"ply\nformat zip 1.0\nelement vertex 3\nend_header\n", "format 'zip'"),
    (_ply_header(2) + b"\0" * 24, "missing 3DGS properties"),
])
def test_class12_a_bad_ply_is_a_named_input_error_in_load_ply_and_in_view(tmp_path, capsys, content, message):
    p = tmp_path / "scene.ply"
    p.write_bytes(content)
    tracemalloc.start()
    try:
        with pytest.raises(PLYError, match=message):
            load_ply(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20  # refused before anything the header announces is allocated
    assert main(["view", str(p)]) == 2
    err = capsys.readouterr().err
    assert message.split("'")[0] in err and str(p) in err and "internal error" not in err


@pytest.mark.parametrize("edit, field", [
    (lambda c: c["model"].update(channels=1e9), "model.channels"),
    (lambda c: c["model"].update(offset_bins=-5), "model.offset_bins"),
    (lambda c: c["model"].update(texture_factor=0.5), "model.texture_factor"),
    (lambda c: c["model"].update(gaussian_scale=float("nan")), "model.gaussian_scale"),
    (lambda c: c["data"].update(image_scale=40.0), "data.image_scale"),
    (lambda c: c["train"].update(batch_size="8"), "train.batch_size"),
    (lambda c: c["model"].update(texture_skip="rgb"), "model.texture_skip"),
])
def test_class12_model_config_values_outside_their_bounds_are_named(tmp_path, capsys, road_image, edit, field):
    path = _model_file(tmp_path, edit)
    with pytest.raises(ModelFileError, match=field.replace(".", r"\.")) as e:
        read_model_file(path)
    assert str(path.with_suffix(".json")) in str(e.value)
    d = get_preset("cpu").to_dict()
    edit(d)
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config_from_dict(d, "run/config.json")
    code, err = _reconstruct(capsys, road_image, _camera(tmp_path), path, tmp_path / "o")
    assert code == 2 and field in err and "internal error" not in err


def test_class12_every_numeric_config_field_has_declared_bounds():
    import dataclasses

    from bevgs.config import FIELD_CHOICES, FIELD_LIMITS, Config

    cfg = Config()
    for section in ("data", "model", "train"):
        for f in dataclasses.fields(getattr(cfg, section)):
            if str(f.type) in ("int", "float"):
                assert (section, f.name) in FIELD_LIMITS, f"{section}.{f.name} has no bounds"
    for preset in ("cpu", "paper"):  # every preset is inside its own bounds
        assert config_from_dict(get_preset(preset).to_dict()) == get_preset(preset)
    assert set(FIELD_CHOICES) <= {(s, f.name) for s in ("model",) for f in dataclasses.fields(cfg.model)}


@pytest.mark.parametrize("argv, message", [
    (["view", "x.ply", "--max-gaussians", "0"], "--max-gaussians: 0 is outside"),
    (["view", "x.ply", "--max-gaussians", "-5"], "--max-gaussians: -5 is outside"),
    (["train", "texture", "--data", "d", "--out", "o", "--epochs", "0"], "--epochs: 0 is outside"),
    (["train", "texture", "--data", "d", "--out", "o", "--gaussian-scale", "nan"], "--gaussian-scale: nan"),
    (["train", "geometry", "--data", "d", "--out", "o", "--bin-weight", "-1"], "--bin-weight: -1"),
    (["refine", "--data", "d", "--out", "o", "--lr-sh0", "inf"], "--lr-sh0: inf"),
    (["synth", "o", "--supersample", "100"], "--supersample: 100 is outside"),
    (["synth", "o", "--test-fraction", "2"], "--test-fraction: 2"),
    (["demo", "--frames", "0"], "--frames: 0 is outside"),
    (["compare", "--data", "d", "--out", "o", "--eval-batch-size", "0"], "--eval-batch-size: 0"),
])
def test_class12_numeric_options_out_of_range_are_argument_errors(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(argv)
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_class12_no_numeric_option_is_left_without_a_range():
    """Every int/float option of every sub-command parses through a bounded type (the map
    command's belong to its owner and are listed apart; --channels is bounded by the config)."""
    import argparse

    unbounded = []

    def walk(parser, prefix):
        for a in parser._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sub in a.choices.items():
                    walk(sub, f"{prefix} {name}")
            elif a.type in (int, float):
                unbounded.append(f"{prefix} {a.option_strings[0] if a.option_strings else a.dest}")

    walk(build_parser(), "bevgs")
    allowed = {"bevgs train geometry --channels", "bevgs export --opset"}  # bounded where they are used
    left = [u for u in unbounded if u not in allowed]
    assert left == [], left


# ------------------------------------------------------------------ 13: view's port


def _gaussians(n: int, seed: int = 0) -> GridGaussians:
    g = torch.Generator().manual_seed(seed)
    return GridGaussians(means=torch.randn(n, 3, generator=g), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                         scales=torch.full((n, 3), 0.01), opacities=torch.full((n,), 0.8),
                         sh=torch.randn(n, 4, 3, generator=g) * 0.1)


@pytest.fixture()
def small_ply(tmp_path):
    save_ply(tmp_path / "small.ply", _gaussians(50))
    return tmp_path / "small.ply"


@pytest.mark.parametrize("port", ["99999", "0", "-1", "65536", "http"])
def test_class13_a_port_outside_1_to_65535_is_an_argument_error(small_ply, capsys, port):
    with pytest.raises(SystemExit) as e:
        main(["view", str(small_ply), "--port", port])
    assert e.value.code == 2 and "--port" in capsys.readouterr().err
    with pytest.raises(viewer.ViewerError, match="expected a whole number in \\[1, 65535\\]"):
        viewer_server.check_address("127.0.0.1", int(port) if port.lstrip("-").isdigit() else port)


def test_class13_a_port_in_use_is_refused_at_once_and_the_command_ends(small_ply, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        result = {}
        t = threading.Thread(target=lambda: result.update(code=main(["view", str(small_ply), "--port", str(port)])),
                             daemon=True)
        t.start()
        t.join(60)
        assert not t.is_alive(), "bevgs view hangs on a port in use"
        assert result["code"] == 2
        err = capsys.readouterr().err
        assert f"port {port} on 127.0.0.1 is in use" in err
        with pytest.raises(viewer.ViewerError, match="in use"):
            viewer_server.check_address("localhost", port)


# ------------------------------------------------------------------ 14: Gaussians the viewer cannot show


def test_class14_nan_positions_and_zero_quaternions_are_dropped_and_counted(tmp_path):
    g = _gaussians(100)
    g.means[[3, 7, 9]] = float("nan")
    g.means[11, 2] = float("inf")
    g.quats[[20, 21]] = 0.0
    save_ply(tmp_path / "holes.ply", g)
    scene = viewer.load_scene(tmp_path / "holes.ply")
    assert len(scene.means) == 94 and np.isfinite(scene.means).all() and np.isfinite(scene.covariances).all()
    (note,) = scene.warnings
    assert "6 of 100 Gaussians dropped" in note and "4 with non-finite positions" in note
    assert "2 with zero-norm or non-finite quaternions" in note and "holes.ply" in note


def test_class14_a_reconstruction_folder_with_bad_gaussians_says_so_too(tmp_path, capsys):
    d = tmp_path / "rec"
    d.mkdir()
    np.save(d / "elevation.npy", np.zeros(GEOMETRY_GRID.shape, np.float32))
    g = _gaussians(40)
    g.means[:5] = float("nan")
    save_ply(d / "gaussians.ply", g)
    scene = viewer.load_scene(d)
    assert len(scene.means) == 35 and "5 of 40 Gaussians dropped" in scene.warnings[0]
    g.means[:] = float("nan")
    save_ply(d / "gaussians.ply", g)
    with pytest.raises(viewer.ViewerError, match="none of its 40 Gaussians can be shown .*refused"):
        viewer.load_scene(d)


def _map_folder(d, rows=20, cols=10):
    from bevgs.mapping.grid import MapGrid

    d.mkdir()
    grid = MapGrid((121.19, 31.07, 7.3), 0.3, -1.5, 4.0, 0.03, rows, cols)
    (d / "summary.json").write_text(json.dumps({"kind": "bevgs map", "drive": "d1", "grid": grid.to_dict()}))
    for name in ("height", "map", "uncertainty", "count"):
        np.save(d / f"{name}.npy", np.ones((rows, cols), np.float32))
    (d / "poses.json").write_text(json.dumps([{"position": [0, 0, 1.1], "R_cam2map": np.eye(3).tolist()}]))
    g = _gaussians(30)
    g.means[0] = float("nan")
    save_ply(d / "map.ply", g)
    return d


def test_class14_a_map_folder_drops_bad_gaussians_and_refuses_bad_files_naming_them(tmp_path):
    d = _map_folder(tmp_path / "map")
    scene = viewer.load_scene(d)
    assert scene.kind == "map" and len(scene.means) == 29 and "1 of 30 Gaussians dropped" in scene.warnings[0]
    assert len(scene.cameras) == 1
    np.save(d / "count.npy", np.ones((3, 3), np.float32))
    with pytest.raises(viewer.ViewerError, match=r"count\.npy: array float32 \(3, 3\), expected \[20, 10\]"):
        viewer.load_scene(d)
    np.save(d / "count.npy", np.ones((20, 10), np.float32))
    (d / "poses.json").write_text('[{"position": [0, 0]}]')
    with pytest.raises(viewer.ViewerError, match="poses.json: not a list of camera poses"):
        viewer.load_scene(d)
    (d / "poses.json").write_text("[")
    with pytest.raises(viewer.ViewerError, match=r"poses.json:1:2: not valid JSON"):
        viewer.load_scene(d)
    summary = json.loads((d / "summary.json").read_text())
    del summary["grid"]["cell_m"]
    (d / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(viewer.ViewerError, match="summary.json: its 'grid' is not a bevgs map grid"):
        viewer.load_scene(d)


@pytest.mark.parametrize("case", ["empty", "all nan", "all zero quaternions"])
def test_class14_a_ply_with_nothing_to_show_is_refused_saying_why(tmp_path, capsys, case):
    g = _gaussians(0 if case == "empty" else 10)
    if case == "all nan":
        g.means[:] = float("nan")
    elif case == "all zero quaternions":
        g.quats[:] = 0.0
    p = tmp_path / "bad.ply"
    save_ply(p, g)
    message = "no vertices" if case == "empty" else "none of its 10 Gaussians can be shown"
    with pytest.raises(viewer.ViewerError, match=message):
        viewer.load_scene(p)
    assert main(["view", str(p)]) == 2 and message in capsys.readouterr().err


# ------------------------------------------------------------------ 15: smaller ones


@pytest.mark.parametrize("text", ["width: 960\n  height: 540\n", "K: [[1, 0, 0], [0, 1, 0]\npitch_deg: 3\n",
                                  "width: 960\nheight: 540\n\tpitch_deg: 19\n", "a: &x 1\nb: *y\n"])
def test_class15_a_yaml_error_is_one_line_with_file_line_and_column(tmp_path, text):
    p = tmp_path / "cam.yaml"
    p.write_text(text)
    with pytest.raises(CameraFileError) as e:
        load_camera_file(p)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(f"{p}:") and "not valid YAML" in msg
    import re

    assert re.match(rf"{re.escape(str(p))}:\d+:\d+: ", msg), msg


def test_class15_a_json_error_is_one_line_with_file_line_and_column(tmp_path):
    for reader, name, error in ((load_camera_file, "cam.json", CameraFileError),
                                (load_ins_record, "ins.json", CameraFileError),
                                (load_config, "config.json", ConfigError)):
        p = tmp_path / name
        p.write_text('{"width": 960,\n "height": 540,,\n}')
        with pytest.raises(error, match=rf"{name}:2:16: not valid JSON") as e:
            reader(p)
        assert "\n" not in str(e.value)


def _png_header_only(path, width: int, height: int, color_type: int = 3) -> None:
    """A PNG whose header announces width x height pixels and whose data is a few bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    body = chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0))
    if color_type == 3:
        body += chunk(b"PLTE", bytes(range(48)))
    body += chunk(b"IDAT", zlib.compress(b"\0" * 4096, 9)) + chunk(b"IEND", b"")
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + body)


@pytest.mark.parametrize("size, mode", [((16000, 16000), 3), ((20000, 10000), 2), ((9000, 9000), 6)])
def test_class15_an_image_is_sized_from_its_header_before_decoding(tmp_path, size, mode):
    p = tmp_path / "bomb.png"
    _png_header_only(p, *size, color_type=mode)
    tracemalloc.start()
    try:
        with pytest.raises(V.InputError, match=f"header (says {size[0]}x{size[1]}|announces {size[0] * size[1]}) "
                                               "pixels") as e:
            load_user_image(p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20 and str(p) in str(e.value)
    assert "scale the image down" in str(e.value)


def test_class15_a_normal_palette_image_still_reads(tmp_path):
    p = tmp_path / "palette.png"
    Image.fromarray((np.arange(960 * 540) % 200).astype(np.uint8).reshape(540, 960), "L").convert("P").save(p)
    assert load_user_image(p).size == (960, 540)


@pytest.mark.parametrize("where", ["model file", "run config", "get_preset"])
def test_class15_an_unknown_preset_is_refused_with_the_list_of_presets(tmp_path, where):
    if where == "model file":
        path = _model_file(tmp_path, lambda c: c.update(preset="fast"))
        with pytest.raises(ModelFileError, match=r"'preset' = 'fast': expected one of the presets \['cpu', 'paper'\]"):
            read_model_file(path)
    elif where == "run config":
        d = get_preset("cpu").to_dict()
        d["preset"] = "cpuu"
        (tmp_path / "config.json").write_text(json.dumps(d))
        with pytest.raises(ConfigError, match=r"'cpuu' \(did you mean 'cpu'\?\).*\['cpu', 'paper'\]") as e:
            load_config(tmp_path)
        assert "config.json" in str(e.value)
    else:
        with pytest.raises(V.InputError, match=r"unknown preset 'tiny'; expected one of \['cpu', 'paper'\]"):
            get_preset("tiny")


def test_class15_every_message_of_reconstruct_names_the_file(tmp_path, capsys, flat_onnx, road_image):
    bad_image = tmp_path / "not_an_image.jpg"
    bad_image.write_text("text")
    bad_ins = tmp_path / "ins.json"
    bad_ins.write_text('{"yaw": 1, "pitch": 1, "roll": 1, "yaw": 2}')
    cases = [
        ([str(bad_image), "--camera", str(_camera(tmp_path))], bad_image),
        ([str(road_image), "--camera", str(_camera(tmp_path, d={**CAMERA, "width": 1280}, name="c1.yaml"))],
         road_image),
        ([str(road_image), "--camera", str(_camera(tmp_path, d={**CAMERA, "width": 1280, "K": [[1004.78, 0.0, 640],
          [0.0, 1004.78, 259.52], [0.0, 0.0, 1.0]]}, name="c2.yaml"))], tmp_path / "c2.yaml"),
        ([str(road_image), "--calib", str(tmp_path / "none.pkl"), "--ins", str(bad_ins)], bad_ins),
        ([str(road_image), "--camera", str(_camera(tmp_path)), "--right", str(bad_image)], bad_image),
    ]
    for k, (argv, named) in enumerate(cases):
        code = main(["reconstruct", *argv, "--ckpt", str(flat_onnx), "--out", str(tmp_path / f"o{k}"),
                     "--video-frames", "1"])
        err = capsys.readouterr().err
        assert code == 2 and str(named) in err and "internal error" not in err, (k, err)


# ------------------------------------------------------------------ property: camera files

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

#: Keys a user might write: the real ones, near misses and strangers.
NEAR_KEYS = list(CAMERA_KEYS) + ["camera_heigth", "pitch", "Pitch_deg", "roll", "k", "fx ", "base_line",
                                 "height_px", "skew", "camera", "1", ""]
ODD_NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10 ** 30, 10 ** 30),
                        st.sampled_from([0, -1, 1e308, -0.0, 5e-324, 16, 20000, 20001, 0.3, 3.0, 59.9, -9.9, 60.0]))
YAML_SCALARS = st.one_of(ODD_NUMBERS.map(lambda v: yaml.safe_dump(v).replace("\n...\n", "").strip()),
                         st.sampled_from([".nan", ".inf", "-.inf", "~", "yes", "'1.1'", "1e999", "0x10", "2023-01-01",
                                          "!!binary aGVsbG8=", "&a 3", "*a", "!!python/object:os.system x", "[]",
                                          "{}", "1" * 5000, "[[1, 2], [3, [4, [5]]]]", "'"]),
                         st.text(alphabet="ab:#-[]{}&*!|>'\"% \t,", max_size=8))


def _k_text(draw):
    rows = draw(st.lists(st.lists(YAML_SCALARS, min_size=0, max_size=4), min_size=0, max_size=4))
    return "[" + ", ".join("[" + ", ".join(r) + "]" for r in rows) + "]"


@st.composite
def camera_yaml(draw):
    """YAML text of a camera file: near-real keys (duplicates too) with odd values."""
    lines = []
    base = dict(CAMERA) if draw(st.booleans()) else {}
    for k, v in base.items():
        lines.append(f"{k}: {json.dumps(v)}")
    for _ in range(draw(st.integers(0, 5))):
        key = draw(st.sampled_from(NEAR_KEYS))
        value = _k_text(draw) if key == "K" and draw(st.booleans()) else draw(YAML_SCALARS)
        lines.insert(draw(st.integers(0, len(lines))), f"{key}: {value}")
    return "\n".join(lines) + "\n"


JSON_VALUES = st.recursive(st.one_of(ODD_NUMBERS, st.booleans(), st.none(), st.text(max_size=6)),
                           lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                   st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                           max_leaves=12)


@st.composite
def camera_json(draw):
    """JSON text of a camera file, keys written out one by one (so a key may repeat)."""
    pairs = list(CAMERA.items()) if draw(st.booleans()) else []
    for _ in range(draw(st.integers(0, 4))):
        pairs.insert(draw(st.integers(0, len(pairs))), (draw(st.sampled_from(NEAR_KEYS)), draw(JSON_VALUES)))
    return "{" + ", ".join(f"{json.dumps(k)}: {json.dumps(v)}" for k, v in pairs) + "}"


def _spec_is_within_limits(spec):
    L = V.LIMITS
    assert isinstance(spec.width, int) and L["image_side_px"].contains(spec.width)
    assert isinstance(spec.height, int) and L["image_side_px"].contains(spec.height)
    K = spec.K
    assert K.shape == (3, 3) and np.isfinite(K).all()
    assert L["focal_px"].contains(K[0, 0]) and L["focal_px"].contains(K[1, 1])
    assert K[0, 1] == 0 and K[1, 0] == 0 and list(K[2]) == [0, 0, 1]
    assert 0 <= K[0, 2] <= spec.width and 0 <= K[1, 2] <= spec.height
    assert L["camera_pitch_deg"].contains(np.degrees(spec.pitch)) and L["camera_roll_deg"].contains(np.degrees(spec.roll))
    assert L["camera_height_m"].contains(spec.camera_height)
    assert spec.baseline is None or L["baseline_m"].contains(spec.baseline)


def _holds(path):
    try:
        spec = load_camera_file(path)
    except CameraFileError as e:
        msg = str(e)
        assert str(path) in msg and "\n" not in msg and len(msg) < 2000, msg
        return None
    _spec_is_within_limits(spec)
    return spec


PROPERTY = settings(max_examples=120, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


@pytest.mark.slow
@PROPERTY
@given(st.one_of(camera_yaml().map(lambda t: ("yaml", t)), camera_json().map(lambda t: ("json", t))))
def test_property_a_camera_file_gives_a_valid_spec_or_the_camera_file_error_naming_it(tmp_path_factory, fmt_text):
    fmt, text = fmt_text
    path = tmp_path_factory.mktemp("prop") / f"camera.{fmt}"
    path.write_text(text)
    spec = _holds(path)
    if spec is not None:  # accepted: no key was unknown or given twice
        d = V.load_json_text(text, path) if fmt == "json" else V.load_yaml_text(text, path)
        assert set(d) <= set(CAMERA_KEYS)


@pytest.mark.slow
@PROPERTY
@given(st.dictionaries(st.sampled_from(NEAR_KEYS), JSON_VALUES, max_size=8), st.sampled_from(["yaml", "json"]))
def test_property_camera_dicts_of_odd_values(tmp_path_factory, edits, fmt):
    d = {**CAMERA, **edits}
    path = tmp_path_factory.mktemp("propd") / f"camera.{fmt}"
    path.write_text(json.dumps(d) if fmt == "json" else yaml.safe_dump(d))
    _holds(path)

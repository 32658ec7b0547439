"""End to end: ``bevgs reconstruct`` on a synthetic frame, with a model file."""

import json
import pickle

import numpy as np
import pytest
import torch

from bevgs.cli import main


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    """An untrained cpu-preset full model exported as a model file (the format the shipped one uses)."""
    from bevgs.config import get_preset
    from bevgs.model.bevgs import BEVGS
    from bevgs.model import export_model

    torch.manual_seed(0)
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    model = BEVGS(cfg.model, cfg.data.input_size)
    path = export_model(model, cfg, tmp_path_factory.mktemp("model") / "tiny.safetensors", {"name": "untrained"})
    return path, model


@pytest.mark.slow
def test_model_file_round_trip(model_file):
    from bevgs.model import load_model

    path, model = model_file
    loaded = load_model(path)
    assert loaded.config.preset == "cpu" and loaded.info["name"] == "untrained"
    assert loaded.source == "model file" and loaded.branch == "texture"
    for k, v in model.state_dict().items():
        torch.testing.assert_close(loaded.model.state_dict()[k].float(), v.float().half().float(), msg=k)


def test_model_file_for_another_preset_is_refused(model_file):
    from bevgs.model import ModelFileError, load_model

    with pytest.raises(ModelFileError, match="is for the 'cpu' preset, not 'paper'"):
        load_model(model_file[0], expected_preset="paper")
    with pytest.raises(ModelFileError, match="model weights not found"):
        load_model(model_file[0].with_name("none.safetensors"))


@pytest.mark.slow
def test_reconstruct_writes_every_output(synth_root, model_file, tmp_path):
    idx = sorted((synth_root / "filenames" / "train").glob("*.pkl"))[0]
    rec = pickle.loads(idx.read_bytes())[0]
    seq = rec["path"].split("/", 1)[1]
    image = synth_root / "train" / seq / "left_half" / f"{rec['time']}.jpg"
    right = synth_root / "train" / seq / "right_half" / f"{rec['time']}.jpg"
    calib = synth_root / "calib" / f"calib_{rec['time'][:8]}_half.pkl"
    out = tmp_path / "rec"
    code = main(["reconstruct", str(image), "--calib", str(calib), "--index", str(idx), "--right", str(right),
                 "--ckpt", str(model_file[0]), "--out", str(out), "--video-frames", "3"])
    assert code == 0
    for name in ("elevation.npy", "elevation.png", "surface.png", "uncertainty.npy", "uncertainty.png",
                 "gaussians.ply", "render_left.png", "render_right.png", "render_bev.png", "render_next.png",
                 "fly_forward.mp4", "fly_forward.gif", "summary.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    ele = np.load(out / "elevation.npy")
    assert ele.shape == (164, 64) and ele.dtype == np.float32 and np.isfinite(ele).mean() > 0.9
    summary = json.loads((out / "summary.json").read_text())
    assert summary["preset"] == "cpu" and "predict_s" in summary["timings_s"]
    right_score = summary["novel_view_scores"]["right"]
    assert 0 < right_score["psnr"] < 60 and -1 <= right_score["ssim"] <= 1 and right_score["splat_fraction"] > 0.3
    assert "next" not in summary["novel_view_scores"]  # no real next frame was given
    from plyfile import PlyData

    ply = PlyData.read(str(out / "gaussians.ply"))
    names = [p.name for p in ply["vertex"].properties]
    assert names[:3] == ["x", "y", "z"] and names[3:6] == ["f_dc_0", "f_dc_1", "f_dc_2"]
    for n in ("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"):
        assert n in names
    assert len(ply["vertex"]) == 256 * 656  # the shipped model's Gaussian grid


def test_reconstruct_refuses_a_mismatched_camera(synth_root, model_file, tmp_path, capsys):
    image = next((synth_root / "train").glob("*/left_half/*.jpg"))
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"width": 1280, "height": 720, "fx": 1000, "cx": 640, "cy": 360, "pitch_deg": 19}))
    code = main(["reconstruct", str(image), "--camera", str(cam), "--ckpt", str(model_file[0]), "--out", str(tmp_path / "x")])
    assert code == 2
    assert "camera is for 1280x720 images but the image is 960x540" in capsys.readouterr().err
    code = main(["reconstruct", str(image), "--camera", str(tmp_path / "none.yaml"), "--ckpt", str(model_file[0]),
                 "--out", str(tmp_path / "x")])
    assert code == 2 and "camera file not found" in capsys.readouterr().err


def test_camera_at_another_height_is_scaled_exactly(synth_root, model_file):
    """A camera h above the road sees what a 1.1 m camera sees of the road scaled by
    1.1 / h; reconstruct runs the model on that scaled road and scales every metric
    output back by h / 1.1."""
    from dataclasses import replace

    from bevgs.infer.camera_file import camera_from_rsrd
    from bevgs.config import get_preset
    from bevgs.frames import GEOMETRY_GRID, REF_PLANE_Y
    from bevgs.infer.reconstruct import height_note, load_user_image, predict, prepare_input, world_scale

    idx = sorted((synth_root / "filenames" / "train").glob("*.pkl"))[0]
    rec = pickle.loads(idx.read_bytes())[0]
    seq = rec["path"].split("/", 1)[1]
    image = load_user_image(synth_root / "train" / seq / "left_half" / f"{rec['time']}.jpg")
    spec = camera_from_rsrd(synth_root / "calib" / f"calib_{rec['time'][:8]}_half.pkl", rec)
    high = replace(spec, camera_height=1.43)
    s = world_scale(high)
    assert s == pytest.approx(1.43 / REF_PLANE_Y) and world_scale(spec) == 1.0
    assert height_note(spec) is None and "outside the range the shipped model was trained on" in height_note(high)

    cfg = get_preset("cpu")
    x, cam, _ = prepare_input(image, spec, cfg)
    x_h, cam_h, _ = prepare_input(image, high, cfg)
    torch.testing.assert_close(x_h, x)  # the same framing: the scaled ROI projects where the 1.1 m one does
    assert cam_h.baseline == pytest.approx(cam.baseline / s)

    # The premise: real points s * p project to the pixel of the model-world point p.
    xs, zs = GEOMETRY_GRID.centres()
    p = np.stack([xs, REF_PLANE_Y + 0.03 * np.sin(zs), zs], -1)[::20, ::8]
    uv, _ = cam.project_vertical(p)
    uv_real, _ = cam.project_vertical(s * p)
    np.testing.assert_allclose(uv_real, uv, atol=1e-6)

    model = model_file[1]
    r1, rh = predict(model, x, cam), predict(model, x_h, cam_h, scale=s)
    np.testing.assert_allclose(rh.elevation, s * r1.elevation, rtol=1e-5, atol=1e-5, equal_nan=True)
    np.testing.assert_allclose(rh.uncertainty, s * r1.uncertainty, rtol=1e-5, atol=1e-5)
    g = rh.grid()
    assert g["cell_cm"] == pytest.approx(3 * s, abs=1e-3) and g["z_range_m"][1] == pytest.approx(7.08 * s)
    torch.testing.assert_close(rh.real_gaussians().means, s * r1.gaussians.means)
    torch.testing.assert_close(rh.real_gaussians().scales, s * r1.gaussians.scales)
    torch.testing.assert_close(rh.gaussians.means, r1.gaussians.means)  # renders stay in the model world

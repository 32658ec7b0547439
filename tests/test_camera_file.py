"""Camera files for users' own images, and how their images are framed."""

import json

import numpy as np
import pytest

from bevgs.infer.camera_file import CameraFileError, load_camera_file, plan_view
from bevgs.frames import GEOMETRY_GRID, StereoCamera, vert2cam


def test_example_camera_file_loads(tmp_path):
    from pathlib import Path

    spec = load_camera_file(Path(__file__).parents[1] / "examples" / "camera.yaml")
    assert spec.width == 960 and spec.height == 540
    assert spec.pitch == pytest.approx(np.deg2rad(19.0)) and spec.baseline == pytest.approx(0.1187945)
    view = plan_view(spec, (960, 540))
    assert view.top == 0 and view.scale == 1.0 and np.allclose(view.K, spec.K)


def _write(tmp_path, d, name="cam.json"):
    p = tmp_path / name
    p.write_text(json.dumps(d))
    return p


BASE = {"width": 1920, "height": 1080, "fx": 2000.0, "cx": 960.0, "cy": 540.0, "pitch_deg": 15.0}


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("pitch_deg"), "missing 'pitch_deg'"),
    (lambda d: d.update(fx="wide"), "'fx' must be a number"),
    (lambda d: d.update(camera_height=12.0), "outside the plausible range"),
    (lambda d: d.update(K=[[1, 2], [3, 4]]), "'K' must be a 3x3 matrix"),
])
def test_bad_camera_files(tmp_path, edit, message):
    d = dict(BASE)
    edit(d)
    with pytest.raises(CameraFileError, match=message):
        load_camera_file(_write(tmp_path, d))


def test_missing_and_mismatched_camera(tmp_path):
    with pytest.raises(CameraFileError, match="camera file not found"):
        load_camera_file(tmp_path / "none.yaml")
    spec = load_camera_file(_write(tmp_path, BASE))
    with pytest.raises(CameraFileError, match="camera is for 1920x1080 images but the image is 960x540"):
        plan_view(spec, (960, 540))


def test_other_sizes_are_scaled_and_cropped_around_the_road(tmp_path):
    d = dict(BASE, width=1280, height=960, fx=1300.0, cx=640.0, cy=480.0)  # 4:3
    spec = load_camera_file(_write(tmp_path, d))
    view = plan_view(spec, (1280, 960))
    assert view.scale == pytest.approx(0.75) and 0 < view.top <= 720 - 528
    assert "scaled by 0.7500" in view.note
    # the whole ROI lies inside the 960 x 528 band
    cam = StereoCamera(view.K, vert2cam(spec.pitch, spec.roll), 0.0, 960, 528)
    x, z = GEOMETRY_GRID.centres()
    uv, _ = cam.project_vertical(np.stack([x, np.full_like(x, 1.1), z], -1))
    assert uv[..., 1].min() >= 0 and uv[..., 1].max() < 528


def test_too_wide_images_are_refused_with_the_reason(tmp_path):
    spec = load_camera_file(_write(tmp_path, dict(BASE, width=1920, height=600)))
    with pytest.raises(CameraFileError, match="fewer than the 528 the network needs"):
        plan_view(spec, (1920, 600))

"""``bevgs synth --camera clean``: the same roads, light and exposure through a better camera."""

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

from bevgs.data.synth import SynthConfig, config_from_manifest, write_dataset
from bevgs.cli import build_parser
from bevgs.data.synth.looks import CAMERAS, CLEAN_CAMERA, random_appearance, with_camera


def test_the_clean_camera_changes_the_camera_alone():
    look = random_appearance(np.random.default_rng(3), "broad")
    assert with_camera(look, "drawn") is look
    clean = with_camera(look, "clean")
    for name, value in CLEAN_CAMERA.items():
        assert getattr(clean, name) == value
    kept = {f.name for f in dataclasses.fields(look)} - set(CLEAN_CAMERA)
    assert all(np.array_equal(np.asarray(getattr(clean, f), dtype=object), np.asarray(getattr(look, f), dtype=object))
               for f in kept)
    with pytest.raises(ValueError, match="unknown camera"):
        with_camera(look, "perfect")
    with pytest.raises(ValueError, match="unknown camera"):
        SynthConfig(camera="perfect")


def _frame(root):
    left = sorted(root.glob("train/*/left_half/*.jpg")) or sorted(root.glob("*/*/left_half/*.jpg"))
    gt = sorted(root.glob("preprocessed/*/*.pkl"))
    return np.asarray(Image.open(left[0]), dtype=np.float64), gt[0].read_bytes()


def test_a_clean_dataset_has_the_drawn_one_s_roads(tmp_path):
    cfg = SynthConfig(sequences=1, frames=1, chunk=1, test_fraction=0.0, pcd=False, seed=11)
    write_dataset(tmp_path / "drawn", cfg)
    write_dataset(tmp_path / "clean", dataclasses.replace(cfg, camera="clean"))
    (drawn, drawn_gt), (clean, clean_gt) = _frame(tmp_path / "drawn"), _frame(tmp_path / "clean")
    assert clean_gt == drawn_gt  # the same road, the same pose, the same GT
    assert drawn.shape == clean.shape and np.abs(drawn - clean).mean() > 0.1
    assert np.corrcoef(drawn.mean(2).ravel(), clean.mean(2).ravel())[0, 1] > 0.9  # the same scene
    settings = json.loads((tmp_path / "clean" / "synth.json").read_text())
    assert settings["camera"] == "clean"
    del settings["camera"]
    assert config_from_manifest(settings, 1).camera == "drawn"  # manifests written before the option
    with pytest.raises(ValueError, match="camera"):
        write_dataset(tmp_path / "clean", cfg)


def test_the_command_offers_the_generator_s_cameras():
    args = build_parser().parse_args(["synth", "OUT", "--camera", "clean"])
    assert args.camera == "clean"
    synth = next(a for a in build_parser()._subparsers._group_actions[0].choices["synth"]._actions
                 if a.dest == "camera")
    assert tuple(synth.choices) == CAMERAS and synth.default == CAMERAS[0]

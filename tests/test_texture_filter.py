"""The broad look's texture filter: ``fade`` keeps the bytes the generator wrote before the
option; ``prefilter`` averages each noise octave over the pixel footprint, so distant road
keeps the texture a camera records, the same at a surface point from any view."""

import hashlib
import json
import dataclasses

import numpy as np
import pytest
import torch

from bevgs.data.synth import SynthConfig, config_from_manifest, write_dataset
from bevgs.data.synth.looks import random_broad_appearance
from bevgs.data.synth.raycast import render
from bevgs.data.synth.scene import NoiseBank, RoadScene
from bevgs.frames import HALF_PI, rot_x

W, H = 160, 90
K = np.array([[166.0, 0.0, 79.5], [0.0, 166.0, 44.5], [0.0, 0.0, 1.0]])
CAM_FROM_ROAD = rot_x(np.deg2rad(19.0) + HALF_PI)
CENTRE = np.array([0.0, 0.0, 1.1])
#: md5 of ``_image("fade")``, by the renderer before the texture filter existed (at fa6fd45).
FADE_RENDER_MD5 = "d41016e2a7d55e83bfb1b0979c250beb"


def _look():
    """A coarse asphalt, overcast, without noise, blur or vignetting (the texture alone)."""
    look = random_broad_appearance(np.random.default_rng(5), "asphalt_coarse", "overcast")
    return dataclasses.replace(look, noise_std=0.0, shot_noise=0.0, blur_sigma=0.0, vignette=0.0, markings=[])


def _scene(texture_filter: str) -> RoadScene:
    scene = RoadScene(-2.5, 1.0, 500, 3000, (0.0, 0.0, 0.0), _look(), torch.Generator().manual_seed(3),
                      texture_filter)
    scene.finalise()
    return scene


def _image(texture_filter: str, centre=CENTRE) -> np.ndarray:
    return render(_scene(texture_filter), K, CAM_FROM_ROAD, centre, W, H, 1, 1.0,
                  torch.Generator().manual_seed(1))


def _highpass_std(img: np.ndarray, rows: slice) -> float:
    g = torch.as_tensor(np.asarray(img, dtype=np.float64).mean(-1))[None, None]
    blur = torch.nn.functional.avg_pool2d(g, 5, 1, 2, count_include_pad=False)
    return float((g - blur)[0, 0, rows, 10:-10].std())


def test_fade_renders_the_broad_look_byte_for_byte_as_before():
    assert hashlib.md5(np.ascontiguousarray(_image("fade")).tobytes()).hexdigest() == FADE_RENDER_MD5


def test_prefilter_keeps_the_distant_texture_that_fade_smooths_away():
    fade, pre = _image("fade"), _image("prefilter")
    far, near = slice(30, 45), slice(75, 90)  # rows of road ~6-9 m and ~2 m ahead
    assert _highpass_std(pre, far) > 1.5 * _highpass_std(fade, far)
    assert _highpass_std(pre, near) >= 0.9 * _highpass_std(fade, near)


def test_a_filtered_octave_is_the_texture_below_a_texel_and_loses_variance_as_the_footprint_grows():
    bank = NoiseBank(torch.Generator().manual_seed(0))
    g = torch.rand(2, 20000, generator=torch.Generator().manual_seed(1), dtype=torch.float64).float() * 5.0
    X, Y = g[0], g[1]
    period = 0.5  # m: 128 texels of 3.9 mm
    fine = torch.full_like(X, 0.5 * period / bank.size)
    assert torch.allclose(bank.sample_filtered(0, X, Y, period, fine), bank.sample(0, X, Y, period))
    stds = [float(bank.sample_filtered(0, X, Y, period, torch.full_like(X, f * period / bank.size)).std())
            for f in (1, 4, 16, 64)]
    assert stds[0] > 0.9 and all(a > b for a, b in zip(stds, stds[1:]))
    assert stds[-1] < 0.1  # averaged over half the tile
    # a footprint between two levels blends them linearly
    mid = bank.sample_filtered(0, X, Y, period, torch.full_like(X, 2 ** 1.5 * period / bank.size))
    lo = bank.sample_filtered(0, X, Y, period, torch.full_like(X, 2 * period / bank.size))
    hi = bank.sample_filtered(0, X, Y, period, torch.full_like(X, 4 * period / bank.size))
    assert torch.allclose(mid, 0.5 * (lo + hi), atol=1e-6)


def test_a_points_prefiltered_albedo_depends_on_it_alone():
    """Fixed on the surface: a point's albedo is a function of where it is and its footprint,
    not of the other points evaluated with it (their distances, so their mip levels). (Point
    sets, not images: an image's metre-scale octaves are evaluated every few pixels.)"""
    scene = _scene("prefilter")
    X = torch.linspace(-0.5, 0.5, 64).repeat(32)
    Y = torch.linspace(3.0, 9.0, 32).repeat_interleave(64)
    foot = 0.001 * Y  # an image's footprints: growing with distance
    whole, _, _, _ = scene.material_albedo(X, Y, foot)
    for r in (0, 17, 31):
        row = slice(64 * r, 64 * (r + 1))
        alone, _, _, _ = scene.material_albedo(X[row].clone(), Y[row].clone(), foot[row].clone())
        assert torch.allclose(whole[:, row], alone, atol=1e-6)
    assert float(whole.std()) > 0


def test_an_unknown_texture_filter_is_refused():
    with pytest.raises(ValueError, match="texture filter"):
        SynthConfig(texture_filter="blur")
    with pytest.raises(ValueError, match="texture filter"):
        RoadScene(0.0, 0.0, 10, 10, (0.0, 0.0, 0.0), _look(), torch.Generator(), "blur")


def test_the_manifest_records_the_filter_and_old_manifests_read_as_fade(tmp_path):
    cfg = SynthConfig(sequences=1, frames=1, chunk=1, test_fraction=0.0, pcd=False)
    write_dataset(tmp_path / "d", cfg)
    settings = json.loads((tmp_path / "d" / "synth.json").read_text())
    assert settings["texture_filter"] == "prefilter"
    del settings["texture_filter"]
    assert config_from_manifest(settings, 1).texture_filter == "fade"
    with pytest.raises(ValueError, match="texture_filter"):
        write_dataset(tmp_path / "d", dataclasses.replace(cfg, texture_filter="fade"))

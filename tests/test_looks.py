"""The ``broad`` appearance look, and the original looks left exactly as they were."""

import hashlib

import numpy as np
import pytest
import torch

from bevgs.data.synth.looks import CAMERA, MATERIAL_FAMILIES, SKIES, random_broad_appearance
from bevgs.data.synth.raycast import render
from bevgs.data.synth.scene import Appearance, RoadScene
from bevgs.frames import HALF_PI, rot_x

W, H = 96, 54
K = np.array([[100.0, 0.0, 49.8], [0.0, 100.0, 26.0], [0.0, 0.0, 1.0]])
PITCH = np.deg2rad(19.0)
CAM_FROM_ROAD = rot_x(PITCH + HALF_PI)
CENTRE = np.array([0.0, 0.0, 1.1])


def _scene(look: Appearance, seed: int = 0) -> RoadScene:
    """A flat 5 m x 30 m road with one pothole-like dent and a darker, wet disc."""
    scene = RoadScene(-2.5, 1.0, 500, 3000, (0.01, 0.0, 0.0), look, torch.Generator().manual_seed(seed))
    X, Y = scene.raster_xy()
    r2 = (X - 0.4) ** 2 + (Y - 5.0) ** 2
    scene.height -= 0.03 * torch.exp(-r2 / 0.05)
    scene.tone *= 1 - 0.3 * torch.exp(-r2 / 0.1)
    scene.wet = torch.maximum(scene.wet, torch.exp(-((X + 0.8) ** 2 + (Y - 8.0) ** 2) / 0.2))
    scene.finalise()
    return scene


def _render(look: Appearance, camera: str = "left", seed: int = 0, width: int = W, height: int = H) -> np.ndarray:
    return render(_scene(look, seed), K, CAM_FROM_ROAD, CENTRE, width, height, 1, 1.0,
                  torch.Generator().manual_seed(1), camera=camera)


def _plain(**kw) -> Appearance:
    """A fixed look of the original kind (no broad fields set), without noise or blur."""
    base = dict(albedo=(0.12, 0.12, 0.12), aggregate=0.3, grain=0.004, tone_var=0.08,
                sun_dir=np.array([0.3, 0.5, 0.81]) / np.linalg.norm([0.3, 0.5, 0.81]), sun=2.4, ambient=0.8,
                sky=(0.6, 0.7, 0.85), shadow_amount=0.6, shadow_period=1.2, gain=1.0,
                white_balance=(1.0, 1.0, 1.0), noise_std=0.0, blur_sigma=0.0,
                markings=[(0.9, 0.15, 3.0, 6.0, (0.8, 0.8, 0.78), 0.2)])
    base.update(kw)
    return Appearance(**base)


def _broad(seed: int, **kw) -> Appearance:
    return random_broad_appearance(np.random.default_rng(seed), **kw)


# --------------------------------------------------------- the original looks


#: md5 of ``_render(_plain(noise_std=0.008, blur_sigma=0.6))``, by the renderer before the
#: broad look existed: its new fields at their defaults must not change a byte.
PLAIN_RENDER_MD5 = "c3e173273d43b0e9fed483c263ae0d54"


def test_original_look_renders_byte_for_byte_as_before():
    img = _render(_plain(noise_std=0.008, blur_sigma=0.6))
    assert hashlib.md5(img.tobytes()).hexdigest() == PLAIN_RENDER_MD5


def _frozen_random_appearance(rng, r):
    """The original looks' draws, as ``synth.random_appearance`` made them before the broad look."""
    def draw(key, size=None):
        return rng.uniform(*r[key], size)

    concrete = rng.random() < 0.25
    grey = draw("concrete_grey") if concrete else draw("asphalt_grey")
    tint = rng.uniform(-r["tint"], r["tint"], 3)
    sun_el, sun_az = np.deg2rad(draw("sun_elevation")), rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)])
    overcast = rng.random() < 0.3
    markings = []
    for _ in range(rng.integers(0, r["markings"])):
        yellow = rng.random() < 0.3
        colour = (0.75, 0.6, 0.15) if yellow else (0.8, 0.8, 0.78)
        dash = rng.choice([0.0, rng.uniform(2.0, 6.0)])
        markings.append((float(rng.uniform(-1.6, 1.6)), float(rng.uniform(0.1, 0.2)), float(dash),
                         float(rng.uniform(2.0, 9.0)), colour, float(rng.uniform(0.0, 0.6))))
    return Appearance(
        albedo=tuple(float(grey + t) for t in tint),
        aggregate=float(rng.uniform(0.15, 0.5) if not concrete else rng.uniform(0.05, 0.15)),
        grain=float(rng.uniform(0.002, 0.006)), tone_var=float(rng.uniform(0.03, 0.15)),
        sun_dir=sun_dir, sun=float(0.5 if overcast else draw("sun")), ambient=float(draw("ambient")),
        sky=tuple(float(v) for v in np.array([0.6, 0.7, 0.85]) * rng.uniform(0.8, 1.2)),
        shadow_amount=float(0.0 if overcast or rng.random() < 0.5 else draw("shadow")),
        shadow_period=float(rng.uniform(0.5, 2.0)), gain=float(draw("gain")),
        white_balance=tuple(float(v) for v in draw("white_balance", 3)), noise_std=float(draw("noise")),
        blur_sigma=float(rng.choice([0.0, draw("blur")])), markings=markings)


@pytest.mark.parametrize("look", ["rsrd", "wide"])
def test_original_looks_make_exactly_their_old_draws(look):
    from bevgs.data.synth.looks import APPEARANCE_RANGES, random_appearance

    for seed in range(6):
        rng_new, rng_old = np.random.default_rng([seed, 3]), np.random.default_rng([seed, 3])
        new, old = random_appearance(rng_new, look), _frozen_random_appearance(rng_old, APPEARANCE_RANGES[look])
        assert rng_new.bit_generator.state == rng_old.bit_generator.state  # the same draws, so the rest follows
        for name, value in vars(old).items():  # incl. the broad look's fields, at their defaults in ``old``
            got = getattr(new, name)
            assert np.array_equal(got, value) if isinstance(value, np.ndarray) else got == value, name


# ----------------------------------------------------------------- the broad look


def test_broad_is_a_look_of_the_generator():
    from bevgs.data.synth import random_appearance

    a = random_appearance(np.random.default_rng(4), "broad")
    assert a.material is not None and a.material.family in MATERIAL_FAMILIES
    with pytest.raises(ValueError, match="broad"):
        random_appearance(np.random.default_rng(4), "nope")


@pytest.mark.slow
def test_broad_looks_span_brightness_colour_and_contrast():
    stats = []
    for seed in range(10):
        img = _render(_broad(seed)).astype(float)
        stats.append((img.mean(), img[..., 0].mean() - img[..., 2].mean(), img.mean(axis=2).std()))
    mean, warm, contrast = np.array(stats).T
    assert mean.max() - mean.min() > 50, mean
    assert warm.max() - warm.min() > 12, warm
    assert contrast.max() > 2 * contrast.min(), contrast
    assert (mean > 25).all() and (mean < 230).all(), mean  # neither black nor blown out


def test_broad_draws_stay_in_their_ranges():
    families = set()
    for seed in range(60):
        a = _broad(seed)
        families.add(a.material.family)
        assert CAMERA["jpeg_quality"][0] <= a.jpeg_quality <= CAMERA["jpeg_quality"][1]
        assert abs(a.right_gain - 1) <= CAMERA["right_gain"]
        assert all(abs(v - 1) <= CAMERA["right_white_balance"] for v in a.right_white_balance)
        assert np.isclose(np.linalg.norm(a.sun_dir), 1.0) and a.sun_dir[2] > 0
        assert a.tone_curve in ("gamma", "filmic") and 1.8 <= a.gamma <= 2.6
        lo, hi = min(s["elevation"][0] for s in SKIES.values()), max(s["elevation"][1] for s in SKIES.values())
        assert lo - 1e-9 <= np.degrees(np.arcsin(a.sun_dir[2])) <= hi + 1e-9
    assert families == set(MATERIAL_FAMILIES)


@pytest.mark.parametrize("family", sorted(MATERIAL_FAMILIES))
def test_every_material_family_renders_a_finite_plausible_image(family):
    look = _broad(7, family=family, sky="clear")
    assert look.material.family == family
    scene = _scene(look)
    X, Y = torch.meshgrid(torch.linspace(-2, 2, 40), torch.linspace(2, 20, 60), indexing="ij")
    rgb, wet, spec, shininess = scene.material_albedo(X, Y, torch.full_like(X, 0.004))
    assert torch.isfinite(rgb).all() and rgb.min() >= 0 and rgb.max() <= 1
    assert (spec >= 0).all() and (shininess > 0).all() and ((wet >= 0) & (wet <= 1)).all()
    img = _render(look)
    assert img.dtype == np.uint8 and img.shape == (H, W, 3)
    assert 15 < img.mean() < 240
    assert img.std() > 1.0  # texture, not a flat fill


def test_stereo_mismatch_is_applied_to_the_right_camera_only():
    look = _broad(3, sky="overcast")
    look.noise_std, look.shot_noise, look.blur_sigma, look.vignette = 0.0, 0.0, 0.0, 0.0
    look.gain *= 0.6  # keep clear of white, where gains do not show
    look.right_gain, look.right_white_balance = 1.03, (1.02, 1.0, 0.98)
    left, right = _render(look, "left"), _render(look, "right")
    same = _broad(3, sky="overcast")
    same.noise_std, same.shot_noise, same.blur_sigma, same.vignette = 0.0, 0.0, 0.0, 0.0
    same.gain *= 0.6
    same.right_gain, same.right_white_balance = 1.0, (1.0, 1.0, 1.0)
    assert np.array_equal(left, _render(same, "left"))  # the left camera ignores the mismatch
    assert np.array_equal(_render(same, "right"), left)  # no mismatch: the two cameras' responses agree
    ratio = right.reshape(-1, 3).astype(float).mean(0) / left.reshape(-1, 3).astype(float).mean(0)
    assert ratio[0] > ratio[1] > ratio[2] > 1.0
    assert abs(ratio[1] - 1.03 ** (1 / look.gamma)) < 0.01
    with pytest.raises(ValueError):
        _render(look, "middle")


def test_vignetting_darkens_the_corners():
    flat = _plain(shadow_amount=0.0, markings=[], aggregate=0.0, tone_var=0.0, gain=0.8)
    base = _render(flat).astype(float).mean(axis=2)
    flat.vignette = 0.4
    vig = _render(flat).astype(float).mean(axis=2)
    ratio = vig / np.maximum(base, 1)
    corners = np.array([ratio[:3, :3].mean(), ratio[:3, -3:].mean(), ratio[-3:, :3].mean(), ratio[-3:, -3:].mean()])
    assert (corners < 0.85).all(), corners
    assert abs(ratio[24:30, 45:53].mean() - 1) < 0.02  # the principal point is left alone


def test_specular_lobe_brightens_towards_the_suns_reflection():
    look = _broad(2, family="sealed", sky="clear")
    look.noise_std, look.shot_noise, look.blur_sigma, look.vignette, look.markings = 0.0, 0.0, 0.0, 0.0, []
    look.shadow_amount, look.material.wetness, look.material.sealant = 0.0, 0.0, 0.0
    look.material.specular, look.material.shininess = 0.08, 60.0
    look.gain *= 0.5
    # the sun where the ray through the image centre is mirrored by the road
    d = CAM_FROM_ROAD.T @ np.array([0.0, 0.0, 1.0])
    look.sun_dir = np.array([d[0], d[1], -d[2]]) / np.linalg.norm(d)
    shiny = _render(look).astype(float).mean(axis=2)
    look.material.specular = 0.0
    matte = _render(look).astype(float).mean(axis=2)
    gain = shiny - matte
    assert (gain >= -1).all()
    centre, far = gain[22:32, 40:56].mean(), np.concatenate([gain[-6:, :10].ravel(), gain[-6:, -10:].ravel()]).mean()
    assert centre > 20 and centre > 4 * far, (centre, far)


def test_broad_tone_curve_noise_and_blur_paths_run():
    look = _broad(5)
    look.tone_curve, look.contrast, look.black_level, look.shot_noise, look.blur_sigma = "filmic", 0.4, 0.04, 0.002, 1.5
    img = _render(look)
    assert img.min() >= int(0.04 * 255) - 12  # lifted black (less noise)
    look.tone_curve = "nope"
    with pytest.raises(ValueError, match="tone curve"):
        _render(look)

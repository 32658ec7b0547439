"""The generator's appearance looks, all of them: one sequence's materials, lighting and camera.

``random_appearance(rng, look)`` draws one sequence's look. ``rsrd`` is one RSRD-like
camera on one city's roads; ``wide`` is the same recipe over wider ranges (materials,
lighting, exposure, white balance, noise, blur and markings, for models meant for other
cameras); both draw from ``APPEARANCE_RANGES``. ``broad`` (below) is many road materials,
skies and cameras.

The ``broad`` look. A model trained on one renderer's roads learns its textures and its
camera. The ``broad`` look draws, once per sequence, a material family, a sky and a camera
from ranges wide enough that another renderer's (or a real camera's) roads fall
inside them. ``random_broad_appearance(rng)`` is what ``random_appearance(rng,
"broad")`` calls. All ranges are uniform (lo, hi) unless noted; "log" ranges
are uniform in the logarithm.

Materials (``MATERIAL_FAMILIES``, drawn with probability ``p``):

==============  ==========  ===========  ==========  =====================================
family          grey        grain (mm)   aggregate   extras
==============  ==========  ===========  ==========  =====================================
asphalt_fine    0.06-0.16   1.5-3        0.15-0.40   few stones
asphalt_coarse  0.06-0.16   4-8          0.30-0.60   stones 0.05-0.3
open_graded     0.04-0.10   5-10         0.40-0.70   stones, dark voids 0.3-0.8
concrete        0.25-0.55   1-3          0.05-0.20   joints (p 0.7), brushing (p 0.5)
sealed          0.025-0.07  1.5-4        0.03-0.12   glossy (shininess 30-120), sealant
patched         0.06-0.18   2-6          0.15-0.45   rectangular patches, sealant (p 0.5)
worn            0.14-0.30   3-7          0.25-0.50   exposed stones 0.3-0.7, mottled
fresh           0.03-0.07   2-5          0.05-0.15   uniform, slight gloss
==============  ==========  ===========  ==========  =====================================

Albedo noise: four aggregate octaves (grain x 2.4^k, weights aggregate x decay^k,
decay 0.4-0.8) and four macro octaves (periods 0.12, 0.5, 2 and 8 m, each x
0.7-1.4, weights macro x 0-1, macro per family), so the texture spans millimetres
to metres with per-sequence weights. Any family is wet all over with p 0.12
(wetness 0.2-0.8): darker, reflecting the sky, with a tight specular lobe.

Light (``SKIES``): clear, overcast, hazy or golden-hour sky, each with its sun
elevation, irradiance, sun colour, ambient level and tint (cool blue sky light,
neutral overcast, warm haze), sky colour and haze distance; sun azimuth 0-360
deg. Cast shadows (probability per sky) have amount 0.35-0.95, size 0.3-5 m
(log), coverage and softness varied through their edges (``SHADOWS``).

Camera (``CAMERA``): auto-exposure to a mid-grey drawn from 0.05-0.3 (log,
linear), white balance (temperature: R and B gains 1 +- 0.2 opposite; tint: G
1 +- 0.06), gamma 1.8-2.6, a filmic shoulder (p 0.4), S-curve contrast -0.3..0.5,
black level 0-0.05 (p 0.4), vignetting 0.05-0.45 (p 0.7), read noise 0.002-0.02
(log) and shot noise 0-0.002 (p 0.6), blur 0.3-1.6 px (none with p 0.25), JPEG
quality 70-97, and the right camera's gain (+-3 %) and colour (+-2 % a channel)
against the left.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .scene import AGGREGATE_PERIOD, Appearance, Material

#: ``--camera``: ``drawn`` keeps each sequence's camera as its look draws it; ``clean`` puts the
#: same roads, light and exposure through a better camera: read noise ``CLEAN_CAMERA``'s, no
#: shot noise, no blur, its JPEG quality (what the camera's quality costs a measurement).
CAMERAS = ("drawn", "clean")
CLEAN_CAMERA = {"noise_std": 0.0015, "shot_noise": 0.0, "blur_sigma": 0.0, "jpeg_quality": 97}


#: Appearance ranges (lo, hi) of the RSRD-like look and of the ``wide`` look (more
#: materials, lighting, exposure, white balance, noise and blur than a single
#: camera on one city's roads ever shows). The ``rsrd`` look makes exactly the
#: draws it always made, so datasets of a given seed keep their bytes.
APPEARANCE_RANGES = {
    "rsrd": {"asphalt_grey": (0.08, 0.2), "concrete_grey": (0.35, 0.5), "tint": 0.015, "sun_elevation": (20, 75),
             "sun": (1.8, 3.0), "ambient": (0.6, 1.0), "shadow": (0.5, 0.85), "gain": (0.75, 1.3),
             "white_balance": (0.9, 1.1), "noise": (0.002, 0.012), "blur": (0.3, 0.8), "markings": 3},
    "wide": {"asphalt_grey": (0.04, 0.3), "concrete_grey": (0.3, 0.65), "tint": 0.05, "sun_elevation": (8, 85),
             "sun": (1.2, 4.0), "ambient": (0.35, 1.3), "shadow": (0.4, 0.95), "gain": (0.45, 1.8),
             "white_balance": (0.75, 1.25), "noise": (0.002, 0.035), "blur": (0.3, 1.8), "markings": 5},
}


def with_camera(look: Appearance, camera: str) -> Appearance:
    """``look`` through the camera ``camera`` of ``CAMERAS`` (``drawn``: unchanged)."""
    if camera not in CAMERAS:
        raise ValueError(f"unknown camera {camera!r}; expected one of {CAMERAS}")
    return look if camera == "drawn" else dataclasses.replace(look, **CLEAN_CAMERA)


def random_appearance(rng, look: str = "rsrd") -> Appearance:
    """Draw one sequence's materials, lighting and camera response (``look``: a key of
    APPEARANCE_RANGES, or "broad": ``random_broad_appearance``)."""
    if look == "broad":
        return random_broad_appearance(rng)
    if look not in APPEARANCE_RANGES:
        raise ValueError(f"unknown appearance {look!r}; expected one of {sorted([*APPEARANCE_RANGES, 'broad'])}")
    r = APPEARANCE_RANGES[look]

    def draw(key, size=None):
        return rng.uniform(*r[key], size)

    concrete = rng.random() < 0.25
    grey = draw("concrete_grey") if concrete else draw("asphalt_grey")
    tint = rng.uniform(-r["tint"], r["tint"], 3)
    sun_el, sun_az = np.deg2rad(draw("sun_elevation")), rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)])
    overcast = rng.random() < 0.3
    markings = _ranged_markings(rng, r["markings"])
    return Appearance(
        albedo=tuple(float(grey + t) for t in tint),
        aggregate=float(rng.uniform(0.15, 0.5) if not concrete else rng.uniform(0.05, 0.15)),
        grain=float(rng.uniform(0.002, 0.006)),
        tone_var=float(rng.uniform(0.03, 0.15)),
        sun_dir=sun_dir, sun=float(0.5 if overcast else draw("sun")),
        ambient=float(draw("ambient")),
        sky=tuple(float(v) for v in np.array([0.6, 0.7, 0.85]) * rng.uniform(0.8, 1.2)),
        shadow_amount=float(0.0 if overcast or rng.random() < 0.5 else draw("shadow")),
        shadow_period=float(rng.uniform(0.5, 2.0)),
        gain=float(draw("gain")),
        white_balance=tuple(float(v) for v in draw("white_balance", 3)),
        noise_std=float(draw("noise")),
        blur_sigma=float(rng.choice([0.0, draw("blur")])),
        markings=markings,
    )


def _ranged_markings(rng, most: int) -> list:
    """The lane markings of an ``rsrd`` or ``wide`` look: fewer than ``most``, white or yellow
    paint (one in three), solid or dashed, each with its wear."""
    markings = []
    for _ in range(rng.integers(0, most)):
        yellow = rng.random() < 0.3
        colour = (0.75, 0.6, 0.15) if yellow else (0.8, 0.8, 0.78)
        dash = rng.choice([0.0, rng.uniform(2.0, 6.0)])
        markings.append((float(rng.uniform(-1.6, 1.6)), float(rng.uniform(0.1, 0.2)), float(dash),
                         float(rng.uniform(2.0, 9.0)), colour, float(rng.uniform(0.0, 0.6))))
    return markings


#: Material families: draw probability and ranges. grey: linear albedo of the
#: binder; grain: m, the finest aggregate octave; aggregate: its contrast; macro:
#: amplitude of the metre-scale mottling; tint: relative per-channel spread of the
#: albedo; specular / shininess: the dry sun lobe. Optional features: stones,
#: voids (0..1), joints / brushed / wet probability, patches, sealant.
MATERIAL_FAMILIES = {
    "asphalt_fine": {"p": 0.17, "grey": (0.06, 0.16), "grain": (0.0015, 0.003), "aggregate": (0.15, 0.4),
                     "macro": (0.03, 0.15), "tint": 0.06, "stones": (0.0, 0.15),
                     "specular": (0.005, 0.03), "shininess": (6.0, 20.0)},
    "asphalt_coarse": {"p": 0.15, "grey": (0.06, 0.16), "grain": (0.004, 0.008), "aggregate": (0.3, 0.6),
                       "macro": (0.03, 0.15), "tint": 0.06, "stones": (0.05, 0.3),
                       "specular": (0.005, 0.03), "shininess": (6.0, 20.0)},
    "open_graded": {"p": 0.10, "grey": (0.04, 0.10), "grain": (0.005, 0.01), "aggregate": (0.4, 0.7),
                    "macro": (0.02, 0.1), "tint": 0.05, "stones": (0.1, 0.3), "voids": (0.3, 0.8),
                    "specular": (0.003, 0.015), "shininess": (5.0, 12.0)},
    "concrete": {"p": 0.15, "grey": (0.25, 0.55), "grain": (0.001, 0.003), "aggregate": (0.05, 0.2),
                 "macro": (0.03, 0.2), "tint": 0.1, "joints": 0.7, "brushed": 0.5,
                 "specular": (0.005, 0.03), "shininess": (8.0, 25.0)},
    "sealed": {"p": 0.10, "grey": (0.025, 0.07), "grain": (0.0015, 0.004), "aggregate": (0.03, 0.12),
               "macro": (0.05, 0.25), "tint": 0.05, "sealant": (0.3, 0.9), "sealant_p": 0.6,
               "specular": (0.03, 0.1), "shininess": (30.0, 120.0)},
    "patched": {"p": 0.11, "grey": (0.06, 0.18), "grain": (0.002, 0.006), "aggregate": (0.15, 0.45),
                "macro": (0.03, 0.15), "tint": 0.06, "patches": {"cell": (0.8, 2.5), "share": (0.2, 0.6),
                                                                  "tone": (0.5, 1.5)},
                "sealant": (0.2, 0.7), "sealant_p": 0.5, "specular": (0.005, 0.04), "shininess": (6.0, 30.0)},
    "worn": {"p": 0.11, "grey": (0.14, 0.30), "grain": (0.003, 0.007), "aggregate": (0.25, 0.5),
             "macro": (0.1, 0.3), "tint": 0.08, "stones": (0.3, 0.7),
             "specular": (0.003, 0.015), "shininess": (5.0, 12.0)},
    "fresh": {"p": 0.11, "grey": (0.03, 0.07), "grain": (0.002, 0.005), "aggregate": (0.05, 0.15),
              "macro": (0.01, 0.05), "tint": 0.04, "specular": (0.02, 0.08), "shininess": (15.0, 40.0)},
}
#: Aggregate octaves: count, period ratio, weight decay per octave; macro octave periods (m)
#: and their per-sequence scale; stone colour (grey, tint).
AGGREGATE_OCTAVES, AGGREGATE_RATIO, AGGREGATE_DECAY = 4, 2.4, (0.4, 0.8)
MACRO_PERIODS, MACRO_PERIOD_SCALE = (0.12, 0.5, 2.0, 8.0), (0.7, 1.4)
STONE_GREY, STONE_TINT = (0.2, 0.45), 0.1
#: Concrete joints: spacing along and across the road (m), width (m), darkness; brushing contrast.
JOINTS = {"along": (3.5, 6.0), "across": (3.0, 4.0), "width": (0.006, 0.02), "darkness": (0.3, 0.8)}
BRUSHED = (0.03, 0.12)
#: Probability and wetness of a road wet all over (any family).
WET = {"p": 0.12, "wetness": (0.2, 0.8)}

#: Skies: probability, sun elevation (deg), sun irradiance, sun colour (G, B
#: relative to R), ambient irradiance and tint (R, G, B ranges), sky colour (RGB
#: and brightness), haze distance (m), probability of cast shadows.
SKIES = {
    "clear": {"p": 0.45, "elevation": (15, 85), "sun": (1.8, 4.0), "sun_gb": ((0.95, 1.0), (0.85, 1.0)),
              "ambient": (0.4, 1.0), "tint": ((0.8, 0.95), (0.92, 1.0), (1.05, 1.3)),
              "sky": (0.45, 0.6, 0.9), "sky_scale": (0.8, 1.2), "haze": (100, 250), "shadow_p": 0.6},
    "overcast": {"p": 0.3, "elevation": (20, 85), "sun": (0.1, 0.6), "sun_gb": ((0.97, 1.0), (0.95, 1.0)),
                 "ambient": (0.9, 1.8), "tint": ((0.96, 1.04), (0.97, 1.03), (0.96, 1.06)),
                 "sky": (0.8, 0.8, 0.82), "sky_scale": (0.7, 1.2), "haze": (70, 200), "shadow_p": 0.15},
    "hazy": {"p": 0.1, "elevation": (10, 60), "sun": (0.8, 2.0), "sun_gb": ((0.9, 1.0), (0.8, 0.95)),
             "ambient": (0.7, 1.4), "tint": ((0.98, 1.08), (0.97, 1.03), (0.9, 1.0)),
             "sky": (0.85, 0.84, 0.8), "sky_scale": (0.8, 1.15), "haze": (35, 90), "shadow_p": 0.3},
    "golden": {"p": 0.15, "elevation": (4, 15), "sun": (1.0, 3.0), "sun_gb": ((0.7, 0.88), (0.45, 0.7)),
               "ambient": (0.3, 0.8), "tint": ((0.75, 1.0), (0.8, 0.95), (1.0, 1.35)),
               "sky": (0.75, 0.62, 0.6), "sky_scale": (0.7, 1.1), "haze": (80, 200), "shadow_p": 0.7},
}
#: Cast shadows: amount, size (m, log), lower edge (coverage: lower covers more) and
#: edge width in noise units (0.03 hard .. 0.8 very soft).
SHADOWS = {"amount": (0.35, 0.95), "period": (0.3, 5.0), "edge": (0.0, 0.6), "softness": (0.03, 0.8)}
#: Camera response. target: linear mid-grey the auto-exposure aims the road at
#: (log); white balance as a colour temperature (R gain 1 + t, B gain 1 - t) and a
#: green tint (G gain 1 + g); probabilities of a filmic curve, of a lifted black,
#: of vignetting, of shot noise and of no blur.
CAMERA = {
    "target": (0.05, 0.3), "temperature": (-0.2, 0.2), "tint": (-0.06, 0.06),
    "gamma": (1.8, 2.6), "filmic_p": 0.4, "contrast": (-0.3, 0.5), "black_p": 0.4, "black": (0.0, 0.05),
    "vignette_p": 0.7, "vignette": (0.05, 0.45), "noise": (0.002, 0.02), "shot_p": 0.6, "shot": (0.0, 0.002),
    "sharp_p": 0.25, "blur": (0.3, 1.6), "jpeg_quality": (70, 97),
    "right_gain": 0.03, "right_white_balance": 0.02,
}
#: Lane markings: at most this many, paint brightness, yellow probability and wear.
MARKINGS = {"max": 5, "white": (0.6, 0.85), "yellow_p": 0.3, "wear": (0.0, 0.7)}


def _u(rng, lo_hi, size=None):
    return rng.uniform(lo_hi[0], lo_hi[1], size)


def _log_u(rng, lo_hi):
    return float(np.exp(rng.uniform(np.log(lo_hi[0]), np.log(lo_hi[1]))))


def _pick(rng, table: dict) -> str:
    names = list(table)
    p = np.array([table[n]["p"] for n in names], dtype=float)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


def random_material(rng, family: str | None = None) -> Material:
    """One sequence's surface: a family of ``MATERIAL_FAMILIES`` (drawn by its ``p``
    unless given) with its ranges."""
    family = family or _pick(rng, MATERIAL_FAMILIES)
    f = MATERIAL_FAMILIES[family]
    grey = float(_u(rng, f["grey"]))
    albedo = tuple(float(grey * (1 + t)) for t in rng.uniform(-f["tint"], f["tint"], 3))
    grain, contrast, decay = float(_u(rng, f["grain"])), float(_u(rng, f["aggregate"])), float(_u(rng, AGGREGATE_DECAY))
    octaves = [(grain * AGGREGATE_RATIO ** k, contrast * decay ** k) for k in range(AGGREGATE_OCTAVES)]
    macro = float(_u(rng, f["macro"]))
    octaves += [(p * float(_u(rng, MACRO_PERIOD_SCALE)), macro * float(rng.uniform())) for p in MACRO_PERIODS]
    stone_grey = float(_u(rng, STONE_GREY))
    mat = Material(family=family, albedo=albedo, octaves=tuple(octaves),
                   stone_albedo=tuple(float(stone_grey * (1 + t)) for t in rng.uniform(-STONE_TINT, STONE_TINT, 3)),
                   specular=float(_u(rng, f["specular"])), shininess=float(_u(rng, f["shininess"])))
    if "stones" in f:
        mat.stones = float(_u(rng, f["stones"]))
    if "voids" in f:
        mat.voids = float(_u(rng, f["voids"]))
    if rng.random() < f.get("joints", 0.0):
        mat.joints = tuple(float(_u(rng, JOINTS[k])) for k in ("along", "across", "width", "darkness"))
    if rng.random() < f.get("brushed", 0.0):
        mat.brushed = float(_u(rng, BRUSHED))
    if "patches" in f:
        mat.patches = tuple(float(_u(rng, f["patches"][k])) for k in ("cell", "share", "tone"))
    if "sealant" in f and rng.random() < f["sealant_p"]:
        mat.sealant = float(_u(rng, f["sealant"]))
    if rng.random() < WET["p"]:
        mat.wetness = float(_u(rng, WET["wetness"]))
    return mat


def _markings(rng) -> list:
    out = []
    for _ in range(rng.integers(0, MARKINGS["max"])):
        white = float(_u(rng, MARKINGS["white"]))
        yellow = rng.random() < MARKINGS["yellow_p"]
        colour = (white, white * 0.8, white * 0.2) if yellow else (white, white, white * 0.97)
        dash = float(rng.choice([0.0, rng.uniform(2.0, 6.0)]))
        out.append((float(rng.uniform(-1.6, 1.6)), float(rng.uniform(0.1, 0.2)), dash,
                    float(rng.uniform(2.0, 9.0)), colour, float(_u(rng, MARKINGS["wear"]))))
    return out


def random_broad_appearance(rng, family: str | None = None, sky: str | None = None) -> Appearance:
    """Draw one sequence's ``broad`` look (see the module docstring); ``family`` and
    ``sky`` force a material family / sky instead of drawing them."""
    mat = random_material(rng, family)
    sky = sky or _pick(rng, SKIES)
    s = SKIES[sky]
    sun_el, sun_az = np.deg2rad(_u(rng, s["elevation"])), rng.uniform(0, 2 * np.pi)
    sun_dir = np.array([np.cos(sun_el) * np.sin(sun_az), np.cos(sun_el) * np.cos(sun_az), np.sin(sun_el)])
    sun = float(_u(rng, s["sun"]))
    sun_colour = (1.0, float(_u(rng, s["sun_gb"][0])), float(_u(rng, s["sun_gb"][1])))
    ambient = float(_u(rng, s["ambient"]))
    tint = tuple(float(_u(rng, r)) for r in s["tint"])
    sky_rgb = tuple(float(c * v) for c, v in zip(s["sky"], _u(rng, s["sky_scale"]) * rng.uniform(0.95, 1.05, 3)))
    shadow_amount, edges = 0.0, (0.3, 0.8)
    if rng.random() < s["shadow_p"]:
        shadow_amount = float(_u(rng, SHADOWS["amount"]))
        lo = float(_u(rng, SHADOWS["edge"]))
        edges = (lo, lo + float(_u(rng, SHADOWS["softness"])))
    shadow_period = _log_u(rng, SHADOWS["period"])
    c = CAMERA
    # auto-exposure: the road's mean radiance to the target mid-grey
    coverage = 0.4 if shadow_amount > 0 else 0.0
    radiance = float(np.mean(mat.albedo)) * (1 - 0.45 * mat.wetness) * (
        ambient * np.mean(tint) + sun * np.sin(sun_el) * np.mean(sun_colour) * (1 - shadow_amount * coverage))
    gain = _log_u(rng, c["target"]) / max(radiance, 1e-3)
    temperature, tint_wb = float(_u(rng, c["temperature"])), float(_u(rng, c["tint"]))
    wb = (1 + temperature, 1 + tint_wb, 1 - temperature)  # amber-blue, then green-magenta
    filmic = rng.random() < c["filmic_p"]
    gamma, contrast = float(_u(rng, c["gamma"])), float(_u(rng, c["contrast"]))
    black = float(_u(rng, c["black"])) if rng.random() < c["black_p"] else 0.0
    vignette = float(_u(rng, c["vignette"])) if rng.random() < c["vignette_p"] else 0.0
    noise = _log_u(rng, c["noise"])
    shot = float(_u(rng, c["shot"])) if rng.random() < c["shot_p"] else 0.0
    blur = 0.0 if rng.random() < c["sharp_p"] else float(_u(rng, c["blur"]))
    quality = int(rng.integers(c["jpeg_quality"][0], c["jpeg_quality"][1] + 1))
    right_gain = float(1 + rng.uniform(-c["right_gain"], c["right_gain"]))
    right_wb = tuple(float(1 + v) for v in rng.uniform(-c["right_white_balance"], c["right_white_balance"], 3))
    aggregate = [w for p, w in mat.octaves if p < AGGREGATE_PERIOD]
    return Appearance(
        albedo=mat.albedo, aggregate=float(aggregate[0]) if aggregate else 0.0, grain=float(mat.octaves[0][0]),
        tone_var=float(max(w for _, w in mat.octaves[AGGREGATE_OCTAVES:])),
        sun_dir=sun_dir, sun=sun, ambient=ambient, sky=sky_rgb,
        shadow_amount=shadow_amount, shadow_period=shadow_period,
        gain=float(gain), white_balance=wb, noise_std=noise, blur_sigma=blur, markings=_markings(rng),
        material=mat, sun_colour=sun_colour, ambient_tint=tint, shadow_edges=edges,
        haze_distance=float(_u(rng, s["haze"])), vignette=vignette, tone_curve="filmic" if filmic else "gamma",
        gamma=gamma, contrast=contrast, black_level=black, shot_noise=shot, jpeg_quality=quality,
        right_gain=right_gain, right_white_balance=right_wb,
    )

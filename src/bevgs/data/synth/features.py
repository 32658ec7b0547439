"""Road features: the road's macro-geometry and the damage and furniture laid on its detail
raster (potholes, bumps, speed humps, ruts, manholes, patches, cracks, stains), each drawn
from the sequence's random stream in a fixed order."""

from __future__ import annotations

import numpy as np
import torch

from .scene import DETAIL_RES, RoadScene

#: Road macro-geometry of the ``rest`` model, per sequence (uniform ranges): grade
#: and cross-fall in percent, vertical curvature as the change of grade in percent
#: per metre (0.1 %/m is a crest or sag of 1 km radius).
ROAD_MACRO_GEOMETRY = {"grade_pct": (-2.0, 2.0), "crossfall_pct": (0.5, 2.5), "grade_change_pct_per_m": (-0.06, 0.06)}


def road_macro_geometry(rng) -> tuple[float, float, float]:
    """(cross-fall dZ/dX, grade dZ/dY, curvature c of c Y^2) of one ``rest`` sequence's road."""
    r = ROAD_MACRO_GEOMETRY
    grade = rng.uniform(*r["grade_pct"]) / 100
    crossfall = rng.choice([-1.0, 1.0]) * rng.uniform(*r["crossfall_pct"]) / 100
    curvature = rng.uniform(*r["grade_change_pct_per_m"]) / 100 / 2  # d2Z/dY2 = 2 c
    return float(crossfall), float(grade), float(curvature)


def _disc(scene: RoadScene, cx, cy, r):
    win = scene.window(cx, cy, r, r)
    if win is None:
        return None
    X, Y = scene.raster_xy(*win)
    return win, X - cx, Y - cy


def _smooth01(t):
    t = t.clamp(0, 1)
    return t * t * (3 - 2 * t)


def add_pothole(scene, rng, cx, cy):
    a, b = rng.uniform(0.05, 0.45), rng.uniform(0.05, 0.35)
    depth = rng.uniform(0.01, 0.09) * min(1.0, (a + b) / 0.3)
    ang = rng.uniform(0, np.pi)
    w = _disc(scene, cx, cy, max(a, b) * 1.3)
    if w is None:
        return
    win, dx, dy = w
    u = dx * np.cos(ang) + dy * np.sin(ang)
    v = -dx * np.sin(ang) + dy * np.cos(ang)
    r = torch.sqrt((u / a) ** 2 + (v / b) ** 2)
    rough = scene.noise.sample(0, dx + cx, dy + cy, 0.04 * 64) * 0.12
    inside = 1 - _smooth01((r + rough - 0.75) / 0.3)
    bowl = depth * inside * (0.7 + 0.3 * (1 - r.clamp(0, 1) ** 2))
    scene.height[win] -= bowl
    scene.tone[win] *= 1 - 0.35 * inside
    if rng.random() < 0.4:
        scene.wet[win] = torch.maximum(scene.wet[win], inside * rng.uniform(0.5, 1.0))


def add_bump(scene, rng, cx, cy):
    r, h = rng.uniform(0.15, 0.6), rng.uniform(0.005, 0.05) * rng.choice([1, -1])
    w = _disc(scene, cx, cy, 2.5 * r)
    if w is None:
        return
    win, dx, dy = w
    scene.height[win] += h * torch.exp(-(dx ** 2 + dy ** 2) / (2 * (r / 2) ** 2))


def add_speed_hump(scene, rng, cy):
    length, h = rng.uniform(0.3, 1.0), rng.uniform(0.02, 0.08)
    win = scene.window(scene.x0 + scene.W * DETAIL_RES / 2, cy, 1e3, length / 2)
    if win is None:
        return
    X, Y = scene.raster_xy(*win)
    s = ((Y - cy) / length + 0.5).clamp(0, 1)
    scene.height[win] += h * torch.sin(np.pi * s) ** 2
    stripes = (torch.remainder(X, 0.6) < 0.3).float() * (s > 0.05).float() * (s < 0.95).float()
    scene.paint[win] = torch.maximum(scene.paint[win], stripes * rng.uniform(0.5, 0.9))


def add_ruts(scene, rng, x_centre):
    depth, width, track = rng.uniform(0.004, 0.02), rng.uniform(0.2, 0.4), rng.uniform(1.4, 1.7)
    X, _ = scene.raster_xy()
    for side in (-0.5, 0.5):
        scene.height -= depth * torch.exp(-((X - x_centre - side * track) ** 2) / (2 * (width / 2.5) ** 2))


def add_manhole(scene, rng, cx, cy):
    r, dh = rng.uniform(0.25, 0.4), rng.uniform(-0.02, 0.015)
    w = _disc(scene, cx, cy, r + 0.05)
    if w is None:
        return
    win, dx, dy = w
    rr = torch.sqrt(dx ** 2 + dy ** 2)
    cover = 1 - _smooth01((rr - r) / 0.01)
    ring = torch.exp(-((rr - r) ** 2) / (2 * 0.006 ** 2))
    scene.height[win] += dh * cover - 0.008 * ring
    pattern = 0.85 + 0.15 * torch.sign(torch.sin(dx * 60) * torch.sin(dy * 60))
    scene.tone[win] = scene.tone[win] * (1 - cover) + cover * 0.55 * pattern
    scene.tone[win] *= 1 - 0.6 * ring


def add_patch(scene, rng, cx, cy):
    a, b, dh = rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.5), rng.uniform(-0.008, 0.012)
    ang = rng.uniform(-0.3, 0.3)
    w = _disc(scene, cx, cy, 1.5 * max(a, b))
    if w is None:
        return
    win, dx, dy = w
    u = dx * np.cos(ang) + dy * np.sin(ang)
    v = -dx * np.sin(ang) + dy * np.cos(ang)
    box = (1 - _smooth01((u.abs() - a / 2) / 0.015)) * (1 - _smooth01((v.abs() - b / 2) / 0.015))
    scene.height[win] += dh * box
    scene.tone[win] *= 1 + box * rng.uniform(-0.35, 0.25)


def add_cracks(scene, rng, cx, cy):
    """A patch of alligator cracking: narrow grooves along the zero set of smooth noise."""
    radius = rng.uniform(0.3, 1.2)
    w = _disc(scene, cx, cy, radius)
    if w is None:
        return
    win, dx, dy = w
    cell = rng.uniform(0.08, 0.25)
    n = scene.noise.sample(int(rng.integers(4)), dx + cx, dy + cy, cell * 64)
    width = rng.uniform(0.004, 0.012) / cell  # in noise units: |n| grows ~1/cell per metre
    groove = torch.exp(-(n / width) ** 2) * (1 - _smooth01((torch.sqrt(dx ** 2 + dy ** 2) - radius * 0.7) / (0.3 * radius)))
    scene.height[win] -= rng.uniform(0.003, 0.012) * groove
    scene.tone[win] *= 1 - 0.6 * groove


def add_stain(scene, rng, cx, cy):
    r = rng.uniform(0.1, 0.8)
    w = _disc(scene, cx, cy, r * 1.5)
    if w is None:
        return
    win, dx, dy = w
    blob = 1 - _smooth01((torch.sqrt(dx ** 2 + dy ** 2) / r + scene.noise.sample(1, dx, dy, r * 30) * 0.3 - 0.6) / 0.4)
    if rng.random() < 0.5:
        scene.wet[win] = torch.maximum(scene.wet[win], blob * rng.uniform(0.4, 1.0))
    else:
        scene.tone[win] *= 1 - blob * rng.uniform(0.15, 0.45)


def populate(scene: RoadScene, rng, x_path, y_start: float, y_end: float) -> None:
    """Lay the features on ``scene`` between ``y_start`` and ``y_end`` (m along the road):
    ruts (half the roads), then Poisson counts per metre of each feature near the car's
    path ``x_path(y)``, then speed humps across the road."""
    area = y_end - y_start

    def where():
        y = rng.uniform(y_start, y_end)
        return x_path(y) + rng.uniform(-1.4, 1.4), y

    if rng.random() < 0.5:
        add_ruts(scene, rng, x_path(y_start))
    for adder, per_metre in ((add_pothole, 0.35), (add_bump, 0.2), (add_cracks, 0.15), (add_patch, 0.08),
                             (add_stain, 0.15), (add_manhole, 0.04)):
        for _ in range(rng.poisson(per_metre * area)):
            adder(scene, rng, *where())
    for _ in range(rng.poisson(0.03 * area)):
        add_speed_hump(scene, rng, rng.uniform(y_start, y_end))

"""Synthetic roads written in the exact RSRD layout, with exact ground truth.

Each sequence is a straight stretch of road driven at 2-11 m/s and recorded at
5 Hz by an RSRD-like stereo rig (fx ~ 1000, cx ~ 498, cy ~ 260, baseline
0.1188 m). Two pose models place the cameras (``SynthConfig.pose``):

* ``rest`` (the default): the rig is bolted to a car whose wheels rest on the
  road, as RSRD was recorded. Each date's calibration fixes the camera's mount
  (pitched 16-22 deg down relative to the car body, spread over the dates). Each
  frame the body rests on the least-squares plane of the road under the car's
  footprint (``FOOTPRINT``, so a speed hump or pothole under the car pitches it),
  plus suspension pitch, roll and bounce (``SUSPENSION_SIGMAS``); the camera is
  the nominal height above that plane along the body's up axis, and the INS
  record is the body attitude. The road has a grade, a cross-fall and vertical
  curvature (``ROAD_MACRO_GEOMETRY``), so a graded road shows a ramp in the
  gravity-aligned GT, as it does in RSRD.
* ``free``: the earlier model: camera 1.1 m +- ``height_jitter`` above the road
  (per sequence), pitched within ``pitch_range`` and rolled within +-2 deg
  independently of the road, with per-frame pitch/roll vibration. Kept so that
  the datasets made with it reproduce byte for byte.

INS records are written so that the RSRD pose formula (``frames.ins_pose``)
recovers each frame's exact camera pitch and roll, then (``SynthConfig.ins_noise``,
on by default) the errors of an RTK-grade INS are added to the records' lon, lat,
alt, yaw, pitch and roll (``INS_NOISE_SIGMAS``): each channel drifts as a
first-order Gauss-Markov process with time constant ``INS_NOISE_TAU_S``, so the
error between consecutive frames is a fraction of the absolute one. The errors
come from their own random stream: the images, GT and point clouds are the truth
and do not change with the noise setting. GT is the mean of the true
surface over each 3 cm cell of the frame's vertical frame, sampled 4 x 4 per
cell; the point cloud holds exactly those samples of the valid cells (plus
clutter outside the ROI), so ``preprocess`` rebuilds the GT. Everything is
deterministic from the seed; sequences already written are kept when a run is
resumed.
"""

from __future__ import annotations

import json
import time as _time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ..config import RSRD_IMAGE_HEIGHT, RSRD_IMAGE_WIDTH
from ..fileio import atomic_save_image, atomic_save_pickle, atomic_write_text
from ..frames import (GEOMETRY_GRID, HALF_PI, REF_PLANE_Y, RSRD_DEG2RAD, cam2vert, decompose_xyz, enu_to_lla,
                      ins_angles, ins_angles_for_camera, rot_x, rot_y, rot_z, y_to_elevation)
from .manifest import MANIFEST
from .pcd import write_pcd
from .raycast import render
from .rsrd import RSRDLayout
from .scene import DETAIL_RES, Appearance, RoadScene

FRAME_DT = 0.2  # s, 5 Hz
GT_SUBSAMPLES = 4  # per cell and axis
#: Calibration dates. The ``free`` pose model uses the first two (as it always did);
#: ``rest`` uses all six, with the camera mounts spread over ``pitch_range``.
DATES = ("20230317", "20230408", "20230422", "20230509", "20230524", "20230612")
FREE_POSE_DATES = 2
POSE_MODELS = ("rest", "free")

#: The car's footprint (m, across x along), centred on the camera's ground point:
#: the body rests on the least-squares plane of the road over it, so features
#: shorter than the car average out and larger ones tilt it. Sampled every ~10 cm.
FOOTPRINT = (1.8, 3.0)
FOOTPRINT_SAMPLES = (19, 31)
#: Suspension motion of the body about its rest on the footprint plane, drawn
#: independently per frame (1 sigma): pitch and roll (deg), bounce along the body's
#: up axis (m). The INS measures the pitch and roll (they are in the record); the
#: bounce is what no record nor image shows, the floor of a single-image method.
SUSPENSION_SIGMAS = {"pitch_deg": 0.15, "roll_deg": 0.10, "bounce_m": 0.003}
#: Road macro-geometry of the ``rest`` model, per sequence (uniform ranges): grade
#: and cross-fall in percent, vertical curvature as the change of grade in percent
#: per metre (0.1 %/m is a crest or sag of 1 km radius).
ROAD_MACRO_GEOMETRY = {"grade_pct": (-2.0, 2.0), "crossfall_pct": (0.5, 2.5), "grade_change_pct_per_m": (-0.06, 0.06)}
#: The errors of an RTK-grade INS/GNSS solution (1 sigma), per channel of the written
#: records: position in ENU metres (converted to lon, lat, alt), attitude in the record's
#: degrees. ``SynthConfig.ins_noise`` scales them all (1: this grade; 0: exact records).
INS_NOISE_SIGMAS = {"east_m": 0.01, "north_m": 0.01, "up_m": 0.02, "yaw_deg": 0.1, "pitch_deg": 0.03, "roll_deg": 0.03}
INS_NOISE_CHANNELS = tuple(INS_NOISE_SIGMAS)
#: s, the correlation time of the errors: each channel is a first-order Gauss-Markov process,
#: e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, phi = exp(-dt / tau), e_0 ~ N(0, sigma^2)
INS_NOISE_TAU_S = 10.0
#: The errors of sequence s are drawn from ``numpy.random.default_rng([seed, s, INS_NOISE_STREAM])``,
#: a stream no other draw uses (1 is the GT's and point clouds')
INS_NOISE_STREAM = 2
#: Named levels of ``--ins-noise`` (scale factors of ``INS_NOISE_SIGMAS``)
INS_NOISE_LEVELS = {"rtk": 1.0, "off": 0.0}
INS_NOISE_MAX = 100.0


@dataclass
class SynthConfig:
    sequences: int = 8
    frames: int = 10  # per sequence
    chunk: int = 5  # frames per index chunk; chunks are split between train and test
    test_fraction: float = 0.25
    seed: int = 0
    pcd: bool = True  # write point clouds
    pcd_binary: bool = True
    supersample: int = 1  # rays per pixel and axis
    #: m, the rig's height is ``camera_height`` +- this per sequence; None: 0.02 for
    #: ``free`` (as RSRD's spread), 0 for ``rest`` (the mount fixes it)
    height_jitter: float | None = None
    #: deg down: ``free``: the camera pitch incl. vibration; ``rest``: the mounts' range
    pitch_range: tuple[float, float] = (16.0, 22.0)
    #: "broad" (``looks.random_broad_appearance``: for models meant for other renderers' roads) or a
    #: key of APPEARANCE_RANGES ("rsrd": one RSRD-like camera; "wide": for models meant for other cameras)
    appearance: str = "broad"
    jpeg_quality: int = 95
    pose: str = "rest"  # a pose model of POSE_MODELS
    #: m, the rig's nominal camera height above the road it rests on (RSRD: 1.1 m). The
    #: GT keeps RSRD's reference (elevation = 110 - 100 y cm), so another height
    #: shifts the GT of a flat road by 100 (1.1 - camera_height) cm.
    camera_height: float = REF_PLANE_Y
    suspension: bool = True  # ``rest``: suspension pitch, roll and bounce (off: the body rests exactly)
    #: scale of the INS errors drawn into the written records (``INS_NOISE_SIGMAS``): 1 an
    #: RTK-grade unit, 0 exact records (as the generator wrote them before the option existed);
    #: a name of ``INS_NOISE_LEVELS`` is accepted too
    ins_noise: float = 1.0

    def __post_init__(self):
        if self.pose not in POSE_MODELS:
            raise ValueError(f"unknown pose model {self.pose!r}; expected one of {POSE_MODELS}")
        if self.height_jitter is None:
            self.height_jitter = 0.02 if self.pose == "free" else 0.0
        for name in ("height_jitter", "camera_height"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"SynthConfig.{name} must be finite, got {getattr(self, name)}")
        self.pitch_range = tuple(float(v) for v in self.pitch_range)
        self.ins_noise = parse_ins_noise(self.ins_noise)

    @property
    def dates(self) -> tuple[str, ...]:
        return DATES[:FREE_POSE_DATES] if self.pose == "free" else DATES


#: Settings a manifest written before they existed stands for (the generator then).
LEGACY_SETTINGS = {"pose": "free", "camera_height": REF_PLANE_Y, "suspension": True, "ins_noise": 0.0,
                   "ins_noise_model": None}


def parse_ins_noise(level) -> float:
    """The INS noise scale of ``level``: a name of ``INS_NOISE_LEVELS`` ("rtk", "off") or a
    factor in [0, ``INS_NOISE_MAX``] of the RTK-grade sigmas."""
    if isinstance(level, str):
        name = level.strip().lower()
        if name in INS_NOISE_LEVELS:
            return INS_NOISE_LEVELS[name]
        try:
            level = float(name)
        except ValueError:
            raise ValueError(f"unknown INS noise level {level!r}: expected one of {sorted(INS_NOISE_LEVELS)} "
                             "or a scale factor of the RTK-grade errors") from None
    if isinstance(level, bool) or not isinstance(level, (int, float, np.floating, np.integer)):
        raise ValueError(f"INS noise level must be a name or a number, got {level!r}")
    level = float(level)
    if not (np.isfinite(level) and 0.0 <= level <= INS_NOISE_MAX):
        raise ValueError(f"INS noise scale must be within [0, {INS_NOISE_MAX:g}], got {level}")
    return level


# ------------------------------------------------------------------ calibration


def calibration_for(date_index: int, seed: int, cfg: SynthConfig | None = None) -> dict:
    """An RSRD-like calibration dict (K, B in mm, R/T LiDAR -> left camera, size).

    The LiDAR/INS frame is the car body's (x right, y forward, z up); R fixes the
    camera's mount. ``free`` pose model (or no ``cfg``): mounts pitched 19 +- 1 deg
    down; ``rest``: the dates' mounts are spread over ``cfg.pitch_range`` (one
    stratum of it per date, in a seeded order)."""
    rng = np.random.default_rng([seed, 1000 + date_index])
    f = 1000.0 + rng.uniform(-5, 5)
    K = np.array([[f, 0.0, 498.2 + rng.uniform(-2, 2)], [0.0, f, 259.8 + rng.uniform(-1, 1)], [0.0, 0.0, 1.0]])
    mount_pitch = np.deg2rad(19.0 + rng.uniform(-1, 1))  # camera tilted down w.r.t. the LiDAR
    if cfg is not None and cfg.pose == "rest":
        lo, hi = cfg.pitch_range
        n = len(cfg.dates)
        stratum = np.random.default_rng([seed, 999]).permutation(n)[date_index]
        mount_pitch = np.deg2rad(lo + (hi - lo) * (stratum + rng.uniform(0.1, 0.9)) / n)
    R = rot_x(mount_pitch + HALF_PI) @ rot_y(np.deg2rad(rng.uniform(-0.5, 0.5))) @ rot_z(np.deg2rad(rng.uniform(-1, 1)))
    T = np.array([0.05, -0.28, -0.12]) + rng.uniform(-0.01, 0.01, 3)
    return {"K": K, "B": 118.8 + rng.uniform(-0.1, 0.1), "R": R, "T": T,
            "Width": RSRD_IMAGE_WIDTH, "Height": RSRD_IMAGE_HEIGHT}


# --------------------------------------------------------------------- the road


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


def random_appearance(rng, look: str = "rsrd") -> Appearance:
    """Draw one sequence's materials, lighting and camera response (``look``: a key of
    APPEARANCE_RANGES, or "broad": ``looks.random_broad_appearance``)."""
    if look == "broad":
        from .looks import random_broad_appearance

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


# ------------------------------------------------------------------- sequences


@dataclass
class FramePose:
    time: str
    centre: np.ndarray  # camera centre, road frame
    pitch: float
    roll: float
    yaw: float  # small heading wiggle (rad), the free angle c of M = Rx(a) Ry(b) Rz(c)
    #: m, the camera's height above the road it rests on minus the nominal height
    #: (``rest``: rig spread + suspension bounce; ``free``: above the base plane)
    height_offset: float = 0.0
    #: ``rest``: [3, 3] road frame -> car body (= LiDAR/INS) frame; the INS record is its attitude
    body_from_road: np.ndarray | None = None
    #: ``rest``: (pitch, roll) rad of the suspension's motion of the body about its rest on the
    #: footprint plane; the INS sees it in the body's attitude, one image hardly does
    suspension: tuple[float, float] = (0.0, 0.0)

    def cam_from_road(self) -> np.ndarray:
        return rot_x(self.pitch + HALF_PI) @ rot_y(self.roll) @ rot_z(self.yaw)

    def vert_from_road(self) -> np.ndarray:
        return cam2vert(self.pitch, self.roll) @ self.cam_from_road()


@dataclass
class Sequence:
    name: str
    date_index: int
    scene: RoadScene
    poses: list[FramePose]
    heading: float  # rad, rotation of the road frame about up into ENU
    lla_ref: tuple[float, float, float]  # lon, lat (deg), alt (m) of the road-frame origin
    speed: float


def _time_string(date: str, seconds: float) -> str:
    ms = int(round(seconds * 1000))
    s, ms = divmod(ms, 1000)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{date}{h:02d}{m:02d}{s:02d}.{ms:03d}"


def make_sequence(index: int, cfg: SynthConfig, frames: int | None = None) -> Sequence:
    """Deterministic sequence ``index`` of the dataset with seed ``cfg.seed``."""
    rng = np.random.default_rng([cfg.seed, index])
    gen = torch.Generator().manual_seed(int(rng.integers(2 ** 31)))
    n = frames or cfg.frames
    speed = rng.uniform(2.0, 11.0)
    date_index = index % len(cfg.dates)
    length = speed * FRAME_DT * (n - 1)
    lateral0, sway = rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.25)
    sway_len = rng.uniform(15, 40)
    path = DrivePath(lateral0, sway, sway_len)
    x0, y0 = lateral0 - sway - 2.6, 1.0
    if cfg.pose == "free":
        base = (rng.uniform(-0.02, 0.02), rng.uniform(-0.01, 0.01), rng.uniform(-2e-4, 2e-4))
        y_start, rows = y0, int((length + 8.5) / DETAIL_RES)
    else:
        base = road_macro_geometry(rng)
        y_start = -FOOTPRINT[1]  # the road under the car from the first frame on
        rows = int((y0 + length + 8.5 - y_start) / DETAIL_RES)
    scene = RoadScene(x0, y_start, int((2 * sway + 5.2) / DETAIL_RES), rows, base,
                      random_appearance(rng, cfg.appearance), gen)
    _populate(scene, rng, path.x, y_start, y0 + length + 8.5)
    scene.finalise()
    date = cfg.dates[date_index]
    if cfg.pose == "free":
        poses = _free_poses(scene, rng, cfg, path, speed, n, date)
    else:
        poses = rest_poses(scene, rng, cfg, calibration_for(date_index, cfg.seed, cfg), path, speed, n, date)
    name = f"{date[:4]}-{date[4:6]}-{date[6:]}-seq{index:04d}"
    lla = (121.2 + rng.uniform(-0.1, 0.1), 31.0 + rng.uniform(-0.1, 0.1), rng.uniform(5, 50))
    return Sequence(name, date_index, scene, poses, float(rng.uniform(0, 2 * np.pi)), lla, speed)


@dataclass(frozen=True)
class DrivePath:
    """The car's lateral position x(y) along the road: an offset plus a slow sway."""

    lateral0: float
    sway: float
    sway_len: float

    def x(self, y):
        return self.lateral0 + self.sway * np.sin(2 * np.pi * y / self.sway_len)

    def dx_dy(self, y):
        return 2 * np.pi * self.sway / self.sway_len * np.cos(2 * np.pi * y / self.sway_len)


def road_macro_geometry(rng) -> tuple[float, float, float]:
    """(cross-fall dZ/dX, grade dZ/dY, curvature c of c Y^2) of one ``rest`` sequence's road."""
    r = ROAD_MACRO_GEOMETRY
    grade = rng.uniform(*r["grade_pct"]) / 100
    crossfall = rng.choice([-1.0, 1.0]) * rng.uniform(*r["crossfall_pct"]) / 100
    curvature = rng.uniform(*r["grade_change_pct_per_m"]) / 100 / 2  # d2Z/dY2 = 2 c
    return float(crossfall), float(grade), float(curvature)


def _free_poses(scene: RoadScene, rng, cfg: SynthConfig, path: DrivePath, speed: float, n: int,
                date: str) -> list[FramePose]:
    """The ``free`` pose model: height and attitude drawn independently of the road."""
    h_cam = cfg.camera_height + rng.uniform(-cfg.height_jitter, cfg.height_jitter)
    p_lo, p_hi = np.deg2rad(cfg.pitch_range[0]), np.deg2rad(cfg.pitch_range[1])
    margin = min(np.deg2rad(0.5), (p_hi - p_lo) / 4)
    pitch0, roll0 = rng.uniform(p_lo + margin, p_hi - margin), np.deg2rad(rng.uniform(-1.6, 1.6))
    start = rng.uniform(0, 3600 * 8)
    poses = []
    for k in range(n):
        y = k * speed * FRAME_DT + rng.normal(0, 0.01)
        x = path.x(y)
        base = float(scene.base_height(torch.tensor(x), torch.tensor(y)))
        z = base + h_cam + rng.normal(0, 0.003)
        pitch = float(np.clip(pitch0 + rng.normal(0, np.deg2rad(0.35)), p_lo, p_hi))
        roll = float(np.clip(roll0 + rng.normal(0, np.deg2rad(0.25)), np.deg2rad(-2), np.deg2rad(2)))
        yaw = float(-np.arctan(path.dx_dy(y)))
        poses.append(FramePose(_time_string(date, start + k * FRAME_DT), np.array([x, y, z]), pitch, roll, yaw,
                               height_offset=z - base - cfg.camera_height))
    return poses


def footprint_plane(scene: RoadScene, x: float, y: float, heading: float):
    """The road plane the car rests on: the least-squares plane of the true surface
    over the footprint (``FOOTPRINT``) centred on the ground point (x, y), aligned
    with ``heading`` (rad from the road's +Y towards +X).

    Returns (ground [3]: the plane's point at (x, y); road_from_plane [3, 3]: columns
    right, forward (the heading in the plane) and up (the plane's normal))."""
    (w, l), (nw, nl) = FOOTPRINT, FOOTPRINT_SAMPLES
    T, S = np.meshgrid(np.linspace(-l / 2, l / 2, nl), np.linspace(-w / 2, w / 2, nw), indexing="ij")
    fwd = np.array([np.sin(heading), np.cos(heading), 0.0])
    right = np.array([np.cos(heading), -np.sin(heading), 0.0])
    dX, dY = S * right[0] + T * fwd[0], S * right[1] + T * fwd[1]
    Z, _, _ = scene.surface(torch.as_tensor(x + dX, dtype=torch.float32), torch.as_tensor(y + dY, dtype=torch.float32))
    A = np.stack([np.ones(dX.size), dX.ravel(), dY.ravel()], axis=1)
    (z0, gx, gy), *_ = np.linalg.lstsq(A, Z.double().numpy().ravel(), rcond=None)
    up = np.array([-gx, -gy, 1.0]) / np.sqrt(1.0 + gx * gx + gy * gy)
    forward = fwd - (fwd @ up) * up
    forward /= np.linalg.norm(forward)
    return np.array([x, y, z0]), np.stack([np.cross(forward, up), forward, up], axis=1)


def rest_poses(scene: RoadScene, rng, cfg: SynthConfig, calib: dict, path: DrivePath, speed: float, n: int,
               date: str) -> list[FramePose]:
    """The ``rest`` pose model: each frame the car body rests on its footprint plane,
    moved by the suspension (``SUSPENSION_SIGMAS``, unless ``cfg.suspension`` is off);
    the camera is mounted on it by the calibration's R, ``cfg.camera_height`` (+- the
    rig spread ``height_jitter``) above the plane along the body's up axis."""
    h_rig = cfg.camera_height + (rng.uniform(-cfg.height_jitter, cfg.height_jitter) if cfg.height_jitter > 0 else 0.0)
    start = rng.uniform(0, 3600 * 8)
    sig = SUSPENSION_SIGMAS
    poses = []
    for k in range(n):
        y = k * speed * FRAME_DT + rng.normal(0, 0.01)
        x = path.x(y)
        d_pitch, d_roll = np.deg2rad(rng.normal(0, sig["pitch_deg"])), np.deg2rad(rng.normal(0, sig["roll_deg"]))
        bounce = rng.normal(0, sig["bounce_m"])
        if not cfg.suspension:
            d_pitch = d_roll = bounce = 0.0
        ground, road_from_plane = footprint_plane(scene, x, y, float(np.arctan(path.dx_dy(y))))
        road_from_body = road_from_plane @ rot_x(d_pitch) @ rot_y(d_roll)
        centre = ground + (h_rig + bounce) * road_from_body[:, 2]
        a, roll, yaw = decompose_xyz(np.asarray(calib["R"]) @ road_from_body.T)  # cam_from_road
        poses.append(FramePose(_time_string(date, start + k * FRAME_DT), centre, a - HALF_PI, roll, yaw,
                               height_offset=h_rig + bounce - cfg.camera_height, body_from_road=road_from_body.T,
                               suspension=(float(d_pitch), float(d_roll))))
    return poses


def camera_height_offsets(cfg: SynthConfig) -> dict[str, float]:
    """{frame time: how far (cm) the camera is above its nominal height over the road}
    for every frame of the dataset ``cfg`` describes (the generator's own numbers).

    One image does not show this offset (the road's texture scale is random), yet
    it enters every cell of the frame's GT elevation (as minus itself): it bounds
    how well any single-image method can do on the data (``studies/geometry_floor.py``).
    ``free``: the camera's height above the road's base plane minus the nominal;
    ``rest``: the rig spread plus the suspension bounce."""
    return {t: h for t, (h, _, _) in suspension_motion(cfg).items()}


def suspension_motion(cfg: SynthConfig) -> dict[str, tuple[float, float, float]]:
    """{frame time: (height offset cm, suspension pitch rad, suspension roll rad)} for every
    frame of the dataset ``cfg`` describes (the generator's own numbers; the angles are zero
    for ``free``). The car plane assumes the road parallel to the body: the suspension's
    pitch and roll tilt it by that much about the ground point under the camera."""
    out = {}
    for i in range(cfg.sequences):
        for p in make_sequence(i, cfg).poses:
            out[p.time] = (100.0 * p.height_offset, *p.suspension)
    return out


def _populate(scene: RoadScene, rng, x_path, y_start: float, y_end: float) -> None:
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


# ------------------------------------------------------- ground truth and LiDAR


def surface_in_vertical(scene: RoadScene, pose: FramePose, x: np.ndarray, z: np.ndarray, iters: int = 4):
    """Vertical-frame y of the surface under vertical-frame (x, z) points: intersect
    the vertical-frame y axis through each point with the height field."""
    V = torch.as_tensor(pose.vert_from_road(), dtype=torch.float64)
    C = torch.as_tensor(pose.centre, dtype=torch.float64)
    xt = torch.as_tensor(x, dtype=torch.float64)
    zt = torch.as_tensor(z, dtype=torch.float64)
    y = torch.full_like(xt, REF_PLANE_Y)
    ax, ay, az = V[0], V[1], V[2]  # road-frame directions of the vertical axes (rows of V)
    for _ in range(iters):
        P = C + xt[..., None] * ax + y[..., None] * ay + zt[..., None] * az
        S, _, _ = scene.surface(P[..., 0].float(), P[..., 1].float())
        y = y - (P[..., 2] - S.double()) / ay[2]  # ay points down: dZ/dy = ay[2] < 0
    return y.numpy()


def lidar_mask(rng, shape=GEOMETRY_GRID.shape) -> np.ndarray:
    """A LiDAR-like validity mask: dense near, gappy far away and at the lateral edges."""
    nz, nx = shape
    dist = 1.0 - np.arange(nz)[:, None] / (nz - 1)  # 1 at the far edge (row 0), 0 near
    coarse = torch.as_tensor(rng.normal(size=(1, 1, nz // 8 + 2, nx // 8 + 2)))
    blobs = torch.nn.functional.interpolate(coarse, size=(nz, nx), mode="bicubic", align_corners=True)[0, 0].numpy()
    keep = blobs > (dist ** 2 * 2.2 - 1.2)
    edge = rng.uniform(0, 4, size=(nz, 1)) + 3 * dist * rng.uniform(0, 1, size=(nz, 1))
    cols = np.arange(nx)[None]
    keep &= (cols >= edge.astype(int)) & (cols < nx - (edge * rng.uniform(0.5, 1.5)).astype(int))
    return keep


def frame_ground_truth(scene: RoadScene, pose: FramePose, rng):
    """(ele_gt [164, 64] float32 cm, ele_mask [164, 64] bool, samples [N, 3] vertical frame).

    ``samples`` are the 4 x 4 surface points per valid cell whose mean is the GT."""
    g = GEOMETRY_GRID
    s = GT_SUBSAMPLES
    offs = (np.arange(s) + 0.5) / s * g.cell
    xs = (g.x_min + np.arange(g.nx)[:, None] * g.cell + offs[None]).reshape(-1)  # [nx*s]
    zs = (g.z_max - np.arange(g.nz)[:, None] * g.cell - offs[None]).reshape(-1)  # [nz*s], far first
    Z, X = np.meshgrid(zs, xs, indexing="ij")
    Y = surface_in_vertical(scene, pose, X, Z)
    cell_mean = Y.reshape(g.nz, s, g.nx, s).mean(axis=(1, 3))
    elevation = y_to_elevation(cell_mean).astype(np.float32)
    mask = lidar_mask(rng) & (elevation > -20) & (elevation < 20)
    keep = np.repeat(np.repeat(mask, s, axis=0), s, axis=1)
    samples = np.stack([X[keep], Y[keep], Z[keep]], axis=1)
    return np.where(mask, elevation, 0.0).astype(np.float32), mask, samples


def clutter_points(rng, n: int = 4000) -> np.ndarray:
    """Vertical-frame points the GT recipe must discard: road outside the ROI and
    overhanging objects (y < 0.5) above it."""
    far = np.stack([rng.uniform(-4, 4, n), rng.uniform(1.08, 1.12, n), rng.uniform(7.2, 20, n)], 1)
    side = np.stack([rng.uniform(1.0, 4, n // 4), rng.uniform(1.05, 1.15, n // 4), rng.uniform(2, 7, n // 4)], 1)
    above = np.stack([rng.uniform(-1, 0.9, n // 8), rng.uniform(-0.5, 0.45, n // 8), rng.uniform(2.2, 7, n // 8)], 1)
    return np.concatenate([far, side, above])


# ----------------------------------------------------------------------- writing


def ins_record(seq: Sequence, pose: FramePose, calib: dict, error=None) -> dict:
    """The RSRD index record of one frame (INS attitude in the LiDAR frame, LLA of the INS).

    ``error``: None, the exact record; else the INS errors of the frame, a mapping of
    ``INS_NOISE_CHANNELS`` (a row of ``ins_errors``): the position error (ENU metres) moves
    the point whose lon, lat and alt are written, the attitude errors (deg) add to the
    record's yaw, pitch and roll."""
    R_l2c = calib["R"]
    if pose.body_from_road is not None:  # rest: the INS measures the body's attitude
        yaw, pitch, roll = ins_angles(rot_z(seq.heading) @ pose.body_from_road.T)  # R_cur2enu
    else:
        yaw, pitch, roll = ins_angles_for_camera(pose.pitch, pose.roll, pose.yaw - seq.heading, R_l2c)
    enu_from_road = rot_z(seq.heading)
    lidar_road = pose.centre + pose.cam_from_road().T @ np.asarray(calib["T"])
    enu = enu_from_road @ lidar_road
    if error is not None:
        enu = enu + np.array([error["east_m"], error["north_m"], error["up_m"]], dtype=np.float64)
        yaw = float((yaw + error["yaw_deg"]) % (2 * np.pi / RSRD_DEG2RAD))  # the range ``ins_angles`` writes
        pitch, roll = float(pitch + error["pitch_deg"]), float(roll + error["roll_deg"])
    lon, lat, alt = enu_to_lla(enu, *seq.lla_ref)
    vel = enu_from_road @ np.array([0.0, seq.speed, 0.0])
    return {"time": pose.time, "lon": lon, "lat": lat, "alt": alt * 1000.0, "vel_e": float(vel[0] * 1000),
            "vel_n": float(vel[1] * 1000), "yaw": yaw, "roll": roll, "pitch": pitch,
            "path": f"dense/{seq.name}"}


def gauss_markov(rng, n: int, sigma, tau: float, dt: float) -> np.ndarray:
    """[n, len(sigma)] first-order Gauss-Markov series, one column per channel:
    e_0 ~ N(0, sigma^2), e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, phi = exp(-dt / tau),
    so every e_k has standard deviation sigma and the lag-1 correlation is phi. The first
    m rows do not depend on n (a longer series extends a shorter one)."""
    sigma = np.asarray(sigma, dtype=np.float64)
    w = rng.standard_normal((n, sigma.size))
    phi = np.exp(-dt / tau)
    drive = np.sqrt(1.0 - phi * phi)
    e = np.empty((n, sigma.size))
    for k in range(n):
        e[k] = w[k] if k == 0 else phi * e[k - 1] + drive * w[k]
    return e * sigma


def ins_errors(cfg: SynthConfig, index: int, n: int | None = None) -> np.ndarray | None:
    """[n, 6] INS errors of the frames of sequence ``index`` (columns ``INS_NOISE_CHANNELS``:
    ENU metres, then yaw, pitch, roll in degrees; n: ``cfg.frames``), or None when
    ``cfg.ins_noise`` is 0. Drawn from the sequence's own stream (``INS_NOISE_STREAM``), so
    they change nothing else the generator draws; a scale factor scales the same draws."""
    if cfg.ins_noise == 0:
        return None
    rng = np.random.default_rng([cfg.seed, index, INS_NOISE_STREAM])
    sigma = [cfg.ins_noise * INS_NOISE_SIGMAS[c] for c in INS_NOISE_CHANNELS]
    return gauss_markov(rng, n or cfg.frames, sigma, INS_NOISE_TAU_S, FRAME_DT)


def ins_noise_model(cfg: SynthConfig) -> dict | None:
    """The INS error model of ``cfg`` as the manifest records it (None: exact records)."""
    if cfg.ins_noise == 0:
        return None
    return {"grade": "rtk" if cfg.ins_noise == 1 else f"rtk x {cfg.ins_noise:g}",
            "fields": ["lon", "lat", "alt", "yaw", "pitch", "roll"],
            "sigma": {c: cfg.ins_noise * v for c, v in INS_NOISE_SIGMAS.items()},
            "process": "first-order Gauss-Markov per channel: e_k = phi e_(k-1) + sqrt(1 - phi^2) sigma w_k, "
                       "phi = exp(-dt / tau), e_0 ~ N(0, sigma^2)",
            "tau_s": INS_NOISE_TAU_S, "dt_s": FRAME_DT,
            "stream": f"numpy.random.default_rng([seed, sequence, {INS_NOISE_STREAM}])"}


def sequence_records(seq: Sequence, index: int, cfg: SynthConfig, calib: dict | None = None,
                     noise: bool = True) -> list[dict]:
    """The index records of every frame of sequence ``index`` (``seq = make_sequence(index, cfg)``):
    as ``write_dataset`` writes them (``noise``), or exact (the generator's truth)."""
    calib = calib if calib is not None else calibration_for(seq.date_index, cfg.seed, cfg)
    errors = ins_errors(cfg, index, len(seq.poses)) if noise else None
    return [ins_record(seq, pose, calib, None if errors is None else dict(zip(INS_NOISE_CHANNELS, errors[k])))
            for k, pose in enumerate(seq.poses)]


def render_frame(seq: Sequence, pose: FramePose, calib: dict, cfg: SynthConfig, gen: torch.Generator):
    """(left, right) uint8 images of one frame."""
    R = pose.cam_from_road()
    exposure = 1.0 + float(torch.randn((), generator=gen)) * 0.03
    w, h = RSRD_IMAGE_WIDTH, RSRD_IMAGE_HEIGHT
    B = calib["B"] / 1000.0
    left = render(seq.scene, calib["K"], R, pose.centre, w, h, cfg.supersample, exposure, gen)
    right_centre = pose.centre + R.T @ np.array([B, 0.0, 0.0])
    right = render(seq.scene, calib["K"], R, right_centre, w, h, cfg.supersample, exposure, gen, camera="right")
    return left, right


def vertical_to_lidar(points_vert: np.ndarray, pose: FramePose, calib: dict) -> np.ndarray:
    p_cam = points_vert @ np.linalg.inv(cam2vert(pose.pitch, pose.roll)).T
    return (p_cam - np.asarray(calib["T"])) @ np.asarray(calib["R"])  # R^T (p - T), row form


def chunk_splits(n_chunks_total: int, cfg: SynthConfig) -> list[str]:
    """Train/test assignment of every chunk of the dataset (deterministic, at least one test chunk)."""
    rng = np.random.default_rng([cfg.seed, 77])
    n_test = max(1, int(round(cfg.test_fraction * n_chunks_total))) if n_chunks_total > 1 else 0
    order = rng.permutation(n_chunks_total)
    test = set(order[:n_test].tolist())
    return ["test" if i in test else "train" for i in range(n_chunks_total)]


def manifest_settings(cfg: SynthConfig) -> dict:
    """The settings that decide a dataset's content, as ``synth.json`` records them."""
    settings = {k: v for k, v in asdict(cfg).items() if k != "sequences"}
    settings["pitch_range"] = list(settings["pitch_range"])
    settings["ins_noise_model"] = ins_noise_model(cfg)
    return settings


def config_from_manifest(d: dict, sequences: int) -> SynthConfig:
    """The SynthConfig of a ``synth.json`` (settings it predates take their legacy values)."""
    d = {**LEGACY_SETTINGS, **d}
    d["pitch_range"] = tuple(d["pitch_range"])
    d.pop("ins_noise_model")  # follows from ins_noise (``_check_manifest`` holds them together)
    return SynthConfig(sequences=sequences, **d)


def _check_manifest(out, cfg: SynthConfig) -> None:
    """Write ``out/synth.json`` (the settings that decide the data), or check it on resume."""
    settings = manifest_settings(cfg)
    path = out / MANIFEST
    if path.exists():
        old = {**LEGACY_SETTINGS, **json.loads(path.read_text())}
        diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
        if diff:
            k = "pose" if "pose" in diff else next(iter(diff))  # the pose model decides the others' defaults
            was, now = diff[k]
            raise ValueError(f"{out} was generated with other settings ({k}: {was!r} there, {now!r} now); "
                             "use another output directory, or the same settings to resume")
    else:
        atomic_write_text(path, json.dumps(settings, indent=2) + "\n")


def write_dataset(out, cfg: SynthConfig, progress=None, workers: int = 1) -> dict:
    """Write ``cfg.sequences`` sequences to ``out`` in RSRD layout; returns statistics.

    A sequence whose index chunks already exist is skipped (resume); ``out/synth.json``
    records the generator settings, and a resume with other settings is refused
    (it would mix two datasets). ``progress`` is called with (frames_done,
    frames_total, seconds) after each frame (after each sequence with ``workers`` > 1).
    ``workers`` > 1 renders that many sequences at once in separate processes, each
    with its share of the CPU threads; every sequence is seeded by its index alone, so
    the bytes do not depend on ``workers``."""
    from pathlib import Path

    out = Path(out)
    _check_manifest(out, cfg)
    for i, date in enumerate(cfg.dates):
        path = RSRDLayout(out).calib_path(date)
        if not path.exists():
            atomic_save_pickle(path, calibration_for(i, cfg.seed, cfg))
    chunks_per_seq = -(-cfg.frames // cfg.chunk)
    splits = chunk_splits(cfg.sequences * chunks_per_seq, cfg)
    total = cfg.sequences * cfg.frames
    done, rendered, t_start = 0, 0, _time.perf_counter()
    todo = []
    for s in range(cfg.sequences):
        seq_splits = splits[s * chunks_per_seq:(s + 1) * chunks_per_seq]
        index_paths = [RSRDLayout(out).filenames / sp / f"seq{s:04d}_chunk{c:02d}.pkl"
                       for c, sp in enumerate(seq_splits)]
        if all(p.exists() for p in index_paths):
            done += cfg.frames
        else:
            todo.append((s, seq_splits, index_paths))

    def tick(n):
        nonlocal done, rendered
        done, rendered = done + n, rendered + n
        if progress:
            progress(done, total, _time.perf_counter() - t_start)

    if workers > 1 and len(todo) > 1:
        _write_parallel(out, cfg, todo, workers, tick)
    else:
        for s, seq_splits, index_paths in todo:
            for _ in _write_sequence(out, s, cfg, seq_splits, index_paths):
                tick(1)
    return {"sequences": cfg.sequences, "frames": total, "rendered": rendered,
            "seconds": _time.perf_counter() - t_start,
            "train_chunks": splits.count("train"), "test_chunks": splits.count("test")}


def _write_parallel(out, cfg: SynthConfig, todo, workers: int, tick) -> None:
    """Render the sequences of ``todo`` in ``workers`` spawned processes."""
    import concurrent.futures as cf
    import multiprocessing as mp
    import os

    threads = max(1, (os.cpu_count() or 1) // workers)
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                                initializer=torch.set_num_threads, initargs=(threads,)) as pool:
        jobs = [pool.submit(_write_sequence_job, out, s, cfg, sp, ip) for s, sp, ip in todo]
        try:
            for job in cf.as_completed(jobs):
                tick(job.result())
        except BaseException:
            for job in jobs:
                job.cancel()
            raise


def _write_sequence_job(out, s: int, cfg: SynthConfig, seq_splits, index_paths) -> int:
    """One sequence, whole, in a worker process; returns its frame count."""
    return sum(1 for _ in _write_sequence(out, s, cfg, seq_splits, index_paths))


def _write_sequence(out, s: int, cfg: SynthConfig, seq_splits, index_paths):
    """Write one sequence, yielding after each frame."""
    seq = make_sequence(s, cfg)
    calib = calibration_for(seq.date_index, cfg.seed, cfg)
    rng = np.random.default_rng([cfg.seed, s, 1])
    gen = torch.Generator().manual_seed(cfg.seed * 100003 + s)
    layout = RSRDLayout(out)
    errors = ins_errors(cfg, s, len(seq.poses))  # None: exact records
    records = []
    for k, pose in enumerate(seq.poses):
        split = seq_splits[k // cfg.chunk]
        left, right = render_frame(seq, pose, calib, cfg, gen)
        quality = seq.scene.look.jpeg_quality or cfg.jpeg_quality  # the broad look draws its own
        for side, image in (("left", left), ("right", right)):  # images of every split live under train/
            atomic_save_image(layout.image_path("train", seq.name, pose.time, side), image, quality)
        gt, mask, samples = frame_ground_truth(seq.scene, pose, rng)
        atomic_save_pickle(layout.gt_path(split, pose.time), [gt, mask])
        if cfg.pcd:
            pts = np.concatenate([samples, clutter_points(rng)])
            write_pcd(layout.pcd_path("train", seq.name, pose.time), vertical_to_lidar(pts, pose, calib),
                      cfg.pcd_binary)
        error = None if errors is None else dict(zip(INS_NOISE_CHANNELS, errors[k]))
        records.append(ins_record(seq, pose, calib, error))
        yield k
    # index chunks last: their presence marks the sequence as complete
    for c, path in enumerate(index_paths):
        atomic_save_pickle(path, records[c * cfg.chunk:(c + 1) * cfg.chunk])

"""The generator's settings (``SynthConfig``) and what they fix before any drive: the
frame rate, the calibration dates, the pose models, the INS noise levels and each date's
calibration of the rig."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...frames import HALF_PI, REF_PLANE_Y, rot_x, rot_y, rot_z
from ...rig import RSRD_RIG
from ...validate import number
from .looks import CAMERAS
from .scene import TEXTURE_FILTERS

FRAME_DT = 0.2  # s, 5 Hz
#: Calibration dates. The ``free`` pose model uses the first two (as it always did);
#: ``rest`` uses all six, with the camera mounts spread over ``pitch_range``.
DATES = ("20230317", "20230408", "20230422", "20230509", "20230524", "20230612")
FREE_POSE_DATES = 2
POSE_MODELS = ("rest", "free")
#: Named levels of ``--ins-noise`` (scale factors of ``truth.INS_NOISE_SIGMAS``)
INS_NOISE_LEVELS = {"rtk": 1.0, "off": 0.0}
INS_NOISE_MAX = 100.0
#: The focal length (px at RSRD's 960 px width) the calibrations are drawn about by default
#: (RSRD's is 1004.8); ``SynthConfig.focal_length`` sets another camera's.
FOCAL_LENGTH_PX = 1000.0


@dataclass
class SynthConfig:
    """The settings of a synthetic dataset; all but ``sequences`` decide its content (and
    ``synth.json`` records them), so a resume must repeat them."""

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
    #: scale of the INS errors drawn into the written records (``truth.INS_NOISE_SIGMAS``): 1 an
    #: RTK-grade unit, 0 exact records (as the generator wrote them before the option existed);
    #: a name of ``INS_NOISE_LEVELS`` is accepted too
    ins_noise: float = 1.0
    #: the ``broad`` look's texture filter (``scene.TEXTURE_FILTERS``): "prefilter", each noise
    #: octave averaged over the pixel footprint (what a camera records), or "fade" (the data
    #: written before the option: octaves faded out where the footprint reaches their period)
    texture_filter: str = "prefilter"
    #: px: the cameras' focal length, drawn within +- 5 of it per calibration date (default
    #: ``FOCAL_LENGTH_PX``; another value gives another camera, with ``pitch_range`` its mount)
    focal_length: float = FOCAL_LENGTH_PX
    #: the sequences' camera (``looks.CAMERAS``): "drawn", as each look draws it, or "clean": the
    #: same draws through a camera with little read noise, no shot noise, no blur and JPEG 97
    camera: str = "drawn"

    def __post_init__(self):
        if self.pose not in POSE_MODELS:
            raise ValueError(f"unknown pose model {self.pose!r}; expected one of {POSE_MODELS}")
        if self.camera not in CAMERAS:
            raise ValueError(f"unknown camera {self.camera!r}; expected one of {CAMERAS}")
        if self.texture_filter not in TEXTURE_FILTERS:
            raise ValueError(f"unknown texture filter {self.texture_filter!r}; expected one of {TEXTURE_FILTERS}")
        if self.height_jitter is None:
            self.height_jitter = 0.02 if self.pose == "free" else 0.0
        for name in ("height_jitter", "camera_height"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"SynthConfig.{name} must be finite, got {getattr(self, name)}")
        self.pitch_range = tuple(float(v) for v in self.pitch_range)
        self.focal_length = number(self.focal_length, "focal_length", "SynthConfig", "focal_px", error=ValueError)
        self.ins_noise = parse_ins_noise(self.ins_noise)

    @property
    def dates(self) -> tuple[str, ...]:
        """The calibration dates of the pose model, one calibration each."""
        return DATES[:FREE_POSE_DATES] if self.pose == "free" else DATES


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


def calibration_for(date_index: int, seed: int, cfg: SynthConfig | None = None) -> dict:
    """An RSRD-like calibration dict (K, B in mm, R/T LiDAR -> left camera, size).

    The rig is ``RSRD_RIG``'s frame size and baseline (+- 0.1 mm); the focal length and
    principal point are drawn near its own (f 1000 +- 5 for 1004.8, cx 498.2 +- 2, cy
    259.8 +- 1 for 259.5 px), the centres the generator always drew around, so that the
    datasets of a seed keep their bytes; ``cfg.focal_length`` moves the focal length's centre
    (the draws stay the same). The LiDAR/INS frame is the car body's (x right,
    y forward, z up); R fixes the camera's mount. ``free`` pose model (or no ``cfg``):
    mounts pitched 19 +- 1 deg down; ``rest``: the dates' mounts are spread over
    ``cfg.pitch_range`` (one stratum of it per date, in a seeded order)."""
    rng = np.random.default_rng([seed, 1000 + date_index])
    f = (cfg.focal_length if cfg is not None else FOCAL_LENGTH_PX) + rng.uniform(-5, 5)
    K = np.array([[f, 0.0, 498.2 + rng.uniform(-2, 2)], [0.0, f, 259.8 + rng.uniform(-1, 1)], [0.0, 0.0, 1.0]])
    mount_pitch = np.deg2rad(19.0 + rng.uniform(-1, 1))  # camera tilted down w.r.t. the LiDAR
    if cfg is not None and cfg.pose == "rest":
        lo, hi = cfg.pitch_range
        n = len(cfg.dates)
        stratum = np.random.default_rng([seed, 999]).permutation(n)[date_index]
        mount_pitch = np.deg2rad(lo + (hi - lo) * (stratum + rng.uniform(0.1, 0.9)) / n)
    R = rot_x(mount_pitch + HALF_PI) @ rot_y(np.deg2rad(rng.uniform(-0.5, 0.5))) @ rot_z(np.deg2rad(rng.uniform(-1, 1)))
    T = np.array([0.05, -0.28, -0.12]) + rng.uniform(-0.01, 0.01, 3)
    return {"K": K, "B": 1000.0 * RSRD_RIG.baseline + rng.uniform(-0.1, 0.1), "R": R, "T": T,
            "Width": RSRD_RIG.width, "Height": RSRD_RIG.height}

"""Typed configuration with named presets.

Two presets:

* ``paper`` - the paper's exact sizes: 528x960 input, C = 128, 64x164x20 geometry
  voxels, 256x656 texture grid, 512x1312 Gaussians, batch 8, 50 epochs.
* ``cpu``   - a reduced model that trains in minutes on 2 CPU cores: the input is
  down-scaled by 2 (264x480), C = 32, 10 height anchors, the texture grid is twice
  the geometry grid (128x328, 1.5 cm cells) and the Gaussian grid is 256x656 (7.5 mm
  apart). The geometry output is always the full [164, 64] map at 3 cm, so metrics
  are comparable. Gaussians are 4 mm instead of 2 mm so that the coarser Gaussian
  grid still covers the road without holes, as 2 mm does at 3.75 mm spacing. They are
  rendered antialiased (``render.rasterize(antialiased=True)``: +0.3 dB on the right view
  at the same budget); the paper preset keeps the paper's classic rendering.

Every run writes its config as ``config.json`` beside its outputs, and everything
that reads a run reloads it from there (``load_config``). Changes to a preset (the
command line's options) go through one function, ``apply_overrides``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from .frames import GEOMETRY_GRID
from .validate import InputError, Range, describe, known_keys, load_json_text, number, suggestion

#: RSRD half-resolution frames (px); named apart so that no tuple order can be mistaken.
RSRD_IMAGE_WIDTH = 960
RSRD_IMAGE_HEIGHT = 540
#: Images are cropped to their top 528 rows (K unchanged; docs/frames.md).
RSRD_CROP_ROWS = 528


@dataclass
class DataConfig:
    crop_rows: int = RSRD_CROP_ROWS  # rows kept from the top of the 960x540 image
    image_scale: float = 1.0  # resize factor after the crop; K is scaled to match
    with_next: bool = False  # also return the next frame of the chunk and its pose
    with_prev: bool = False  # also return the previous frame of the chunk and its pose
    skip_bad: bool = False  # skip unreadable samples (counted and reported) instead of failing
    augment: bool = False  # photometric augmentation of training samples (by the trainers; never in evaluation)

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the network input."""
        return (round(self.crop_rows * self.image_scale), round(RSRD_IMAGE_WIDTH * self.image_scale))


#: Plane priors of the geometry branch (``bevgs.model.geometry``): the car plane from the
#: calibration and INS, or none (the paper's exact head).
GEOMETRY_PRIORS = ("car-plane", "none")


@dataclass
class ModelConfig:
    channels: int = 128  # C: feature channels of both encoders
    n_anchors: int = 20  # N_z: height anchors per geometry cell
    geometry_backbone: str = "tf_efficientnet_lite0"  # timm name of E_g
    # timm name of E_t: a second, separate EfficientNet-Lite0 whose ImageNet weights load offline;
    # "mobilenetv3_large_100" (the paper's) when its timm weights are in the user's cache.
    texture_backbone: str = "tf_efficientnet_lite0"
    # E_t starts from ImageNet weights when they can be had; texture training sets this
    # false (and says so) when they cannot be had offline, so the run records which it used.
    texture_pretrained: bool = True
    # Colour skip of the texture branch (model/texture.py): "colour" - every Gaussian starts from
    # the input image's RGB where it projects (as SH DC), and D_t, which also reads a small RGB
    # patch per texture cell, predicts a residual; "none" - the paper's exact branch (and what
    # configs written before the skip existed mean: their weights have no skip inputs).
    texture_skip: str = "none"
    texture_patch: int = 3  # side (px) of the RGB patch the colour skip samples per texture cell
    pretrained: bool = True  # load ImageNet weights where they are available offline
    offset_bins: int = 40  # N_b: classes of the offset head H_off
    offset_range_cm: float = 10.0  # H_off and H_ref span [-r, r] cm
    # the ``uncertainty`` output is the offset bins' std times this: 1 is the bins' own spread;
    # ``bevgs calibrate`` fits it on training frames so that it is the errors' rms
    spread_scale: float = 1.0
    # P of H = P + H_ref + H_off: "none" (the paper; what configs written before the prior mean)
    # or "car-plane" (the presets)
    geometry_prior: str = "none"
    texture_factor: int = 4  # texture grid cells per geometry cell, per axis
    gaussian_upsample: int = 2  # Gaussian grid cells per texture cell, per axis
    sh_degree: int = 1  # L: spherical-harmonics degree of the Gaussian colours
    gaussian_scale: float = 0.002  # m, isotropic scale of every grid Gaussian
    gaussian_opacity: float = 1.0
    # render with the antialiasing opacity compensation (render.rasterize(antialiased=True)):
    # False is the paper's classic 3DGS rendering and what configs written before it mean
    gaussian_antialiased: bool = False

    @property
    def texture_grid_shape(self) -> tuple[int, int]:
        return GEOMETRY_GRID.refined(self.texture_factor).shape

    @property
    def gaussian_grid(self):
        """The grid the Gaussians lie on (``frames.Grid``): the geometry grid refined
        ``texture_factor * gaussian_upsample`` times per axis."""
        return GEOMETRY_GRID.refined(self.texture_factor * self.gaussian_upsample)

    @property
    def gaussian_grid_shape(self) -> tuple[int, int]:
        return self.gaussian_grid.shape


@dataclass
class TrainConfig:
    epochs: int = 50
    batch_size: int = 8
    lr: float = 5e-4  # maximum learning rate
    lr_final_ratio: float = 1.0 / 20.0  # linear decay to lr * ratio
    weight_decay: float = 1e-2
    grad_clip: float = 1.0  # max gradient norm, 0 disables
    seed: int = 0
    amp: bool = False  # mixed precision (CUDA only)
    num_workers: int = 0
    l1_weight: float = 0.5  # lambda of the colour loss
    # weight of the offset bins' cross-entropy on the GT (calibrates the uncertainty); 0 is the
    # paper's loss and what configs written before it mean
    bin_weight: float = 0.0
    # weight of the shape term (losses.shape_loss: the error less its plane); 0 is the paper's
    # loss and what configs written before it mean
    shape_weight: float = 0.0
    # relief weighting of the shape term (losses.shape_loss: cells weigh 1 + w |GT relief| / cm);
    # 0 is the unweighted term and what configs written before it mean
    relief_weight: float = 0.0
    # geometry training: each frame's mount is turned by the tilt the drive's other poses show
    # (bevgs.plane.track), the prior the model is then evaluated with (``--plane track``);
    # False is the car plane of the frame's own INS record and what configs written before it mean
    track_plane: bool = False
    # texture training: the right view's render is mapped onto its target by the closed-form
    # per-channel gain and offset (bevgs.model.exposure) before the colour loss, so the texture
    # branch is not taught the other camera's exposure
    exposure_fit: bool = True


@dataclass
class PlaneConfig:
    """The priors of the planes a model's car-plane prior is built from (``bevgs.plane``),
    fitted to the synthetic generator's training frames (its ``rest`` pose: the suspension's
    pitch and bounce). Saved with the model (its config's ``plane`` section; a model saved
    before it existed has these defaults) and refitted on a user's own frames by ``bevgs
    calibrate`` (``bevgs.plane.fit``: the fields marked *refitted*; the others are kept).

    * ``pitch_prior_cm_per_m`` (*refitted*): spread of the car plane's tilt against the road,
      the sd of the z-tilt of GT - car plane over the training frames (0.39 cm/m over 642
      frames). The prior of the lane markings' tilt (``LanePitch.shrunk``) and of the track
      fit's tilt.
    * ``se_floor_cm_per_m`` (*refitted*): error of a lane tilt beyond its own standard error,
      added to it in quadrature where the tilt is shrunk (the estimate's errors are correlated
      along a line; the markings and the GT's plane do not measure quite the same tilt). Fitted
      on the 73 usable frames of every 8th training frame so that the least-squares gain of the
      GT's tilt on the shrunk one is 1.
    * ``offset_prior_cm``: spread of the car plane's offset at the camera's foot (the bounce).
    * ``track_point_noise_cm``: error of one track point's elevation (the bounce, 0.3 cm, and
      the footprint plane's smoothing of the road under the car).
    * ``track_behind_m``: track points used at most this far behind the camera (3, 5 and 8 m
      tried on the training frames; 5 was best: farther back the road's grade has changed).
    * ``noise_pseudo_points``: the track fit's noise is the rms of its residuals shrunk
      towards ``track_point_noise_cm`` with this many pseudo-points (1, 3, 10 and 100 tried).
    * ``track_sd_scale``, ``track_sd_scale_past`` (*refitted*): spread of the moved car plane's
      error along the path over the track fit's own sd (its points' errors are correlated),
      with the frames before and after a frame and (``track-past``) before it alone: the rms
      of the error's least-squares offset and slope along the path over the rms of
      ``TrackPlane.sd_map`` at scale 1 without the roll, over every 4th training frame.
    * ``roll_prior_cm_per_m`` (*refitted*): sd of that error's slope across the road, which
      one line of track points cannot see.
    """

    pitch_prior_cm_per_m: float = 0.39
    se_floor_cm_per_m: float = 0.34
    offset_prior_cm: float = 0.3
    track_point_noise_cm: float = 0.4
    track_behind_m: float = 5.0
    noise_pseudo_points: int = 3
    track_sd_scale: float = 1.84
    track_sd_scale_past: float = 1.38
    roll_prior_cm_per_m: float = 0.37


@dataclass
class Config:
    preset: str = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    plane: PlaneConfig = field(default_factory=PlaneConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def save(self, path: str | Path) -> None:
        from .fileio import atomic_write_text

        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")


def paper_preset() -> Config:
    return Config(preset="paper", model=ModelConfig(geometry_prior="car-plane", texture_skip="colour"),
                  train=TrainConfig(bin_weight=0.1, shape_weight=1.0))


def cpu_preset() -> Config:
    return Config(
        preset="cpu",
        data=DataConfig(image_scale=0.5),
        # texture grid 2x the geometry grid (1.5 cm cells), Gaussians 7.5 mm apart and 4 mm
        # (0.533 x their spacing, as at the paper preset)
        model=ModelConfig(channels=32, n_anchors=10, texture_factor=2, gaussian_scale=0.004,
                          geometry_prior="car-plane", texture_skip="colour", gaussian_antialiased=True),
        train=TrainConfig(epochs=12, batch_size=4, lr=1e-3, bin_weight=0.1, shape_weight=1.0),
    )


PRESETS = {"paper": paper_preset, "cpu": cpu_preset}


def get_preset(name: str) -> Config:
    try:
        return PRESETS[name]()
    except (KeyError, TypeError):
        raise InputError(f"unknown preset {describe(name)}{suggestion(name, PRESETS)}; expected one of "
                         f"{sorted(PRESETS)}") from None


#: Fields that must be at least 1 when they are overridden.
POSITIVE_FIELDS = {("train", "epochs"), ("train", "batch_size"), ("model", "channels"), ("model", "texture_factor"),
                   ("model", "gaussian_upsample")}
SECTIONS = ("data", "model", "train", "plane")
#: The dataclass of each section.
SECTION_CLASSES = {"data": DataConfig, "model": ModelConfig, "train": TrainConfig, "plane": PlaneConfig}


def _r(lo, hi, what="", unit="", open_lo=False):
    return Range(lo, hi, unit, what, open_lo=open_lo)


#: The accepted values of every numeric field, declared once: a config read from a file (a
#: run's config.json, a model file's or an ONNX graph's metadata) and every override are
#: checked against them (``check_field``), so that ``channels: 1e9`` or ``offset_bins: -5``
#: is a message naming the file and the field, not a failed allocation.
FIELD_LIMITS = {
    ("data", "crop_rows"): _r(32, RSRD_IMAGE_HEIGHT, "rows kept from the top of the 960 x 540 image"),
    ("data", "image_scale"): _r(0.03, 1.0, "resize factor of the crop"),
    ("model", "channels"): _r(1, 1024, "feature channels C"),
    ("model", "n_anchors"): _r(1, 200, "height anchors per cell"),
    ("model", "texture_patch"): _r(1, 15, "side of the colour skip's RGB patch (px, odd)"),
    ("model", "offset_bins"): _r(2, 1000, "classes of the offset head"),
    ("model", "offset_range_cm"): _r(0.0, 100.0, "half-span of the offset bins", "cm", open_lo=True),
    ("model", "spread_scale"): _r(0.0, 100.0, "uncertainty scale", open_lo=True),
    ("model", "texture_factor"): _r(1, 8, "texture cells per geometry cell and axis"),
    ("model", "gaussian_upsample"): _r(1, 4, "Gaussian cells per texture cell and axis"),
    ("model", "sh_degree"): _r(0, 3, "spherical-harmonics degree"),
    ("model", "gaussian_scale"): _r(0.0, 0.1, "isotropic Gaussian scale", "m", open_lo=True),
    ("model", "gaussian_opacity"): _r(0.0, 1.0, "opacity", open_lo=True),
    ("train", "epochs"): _r(1, 100_000),
    ("train", "batch_size"): _r(1, 4096),
    ("train", "lr"): _r(0.0, 10.0, "learning rate", open_lo=True),
    ("train", "lr_final_ratio"): _r(0.0, 1.0),
    ("train", "weight_decay"): _r(0.0, 10.0),
    ("train", "grad_clip"): _r(0.0, 1e6, "0 disables"),
    ("train", "seed"): _r(0, 2 ** 63 - 1),
    ("train", "num_workers"): _r(0, 256),
    ("train", "l1_weight"): _r(0.0, 1.0),
    ("train", "bin_weight"): _r(0.0, 100.0),
    ("train", "shape_weight"): _r(0.0, 100.0),
    ("train", "relief_weight"): _r(0.0, 100.0),
    ("plane", "pitch_prior_cm_per_m"): _r(0.0, 100.0, "spread of the car plane's tilt", "cm/m", open_lo=True),
    ("plane", "se_floor_cm_per_m"): _r(0.0, 100.0, "lane tilt error beyond its standard error", "cm/m"),
    ("plane", "offset_prior_cm"): _r(0.0, 100.0, "spread of the car plane's offset", "cm", open_lo=True),
    ("plane", "track_point_noise_cm"): _r(0.0, 100.0, "error of a track point", "cm", open_lo=True),
    ("plane", "track_behind_m"): _r(0.0, 1000.0, "reach of the track behind the camera", "m"),
    ("plane", "noise_pseudo_points"): _r(0, 10_000, "pseudo-points of the track fit's noise"),
    ("plane", "track_sd_scale"): _r(0.0, 100.0, "track plane sd scale", open_lo=True),
    ("plane", "track_sd_scale_past"): _r(0.0, 100.0, "track plane sd scale, earlier frames alone", open_lo=True),
    ("plane", "roll_prior_cm_per_m"): _r(0.0, 100.0, "sd of the plane's slope across the road", "cm/m"),
}
#: The accepted values of the fields that name a choice.
FIELD_CHOICES = {
    ("model", "texture_skip"): ("colour", "none"),
    ("model", "geometry_prior"): GEOMETRY_PRIORS,
}
#: Longest string field (a timm model name).
MAX_NAME = 200


class ConfigError(InputError):
    """A config (a file's or an override) with an unknown key or a value outside its range."""


def _field_types(cls) -> dict[str, str]:
    return {f.name: str(f.type) for f in dataclasses.fields(cls)}


def check_field(section: str, name: str, value, source, typ: str | None = None):
    """``value`` of ``section.name`` checked against its type and ``FIELD_LIMITS`` /
    ``FIELD_CHOICES``; returns it (an integral float of an int field as an int)."""
    cls = SECTION_CLASSES[section]
    typ = typ or _field_types(cls)[name]
    where = f"{source}: '{section}.{name}'"
    if typ == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {describe(value)}: expected true or false")
        return value
    if typ == "str":
        choices = FIELD_CHOICES.get((section, name))
        if not isinstance(value, str) or len(value) > MAX_NAME or (choices and value not in choices):
            raise ConfigError(f"{where} = {describe(value)}: expected "
                              + (f"one of {list(choices)}" if choices else f"a name of at most {MAX_NAME} characters"))
        return value
    rng = FIELD_LIMITS.get((section, name))
    v = number(value, f"{section}.{name}", source, rng, integer=typ == "int", error=ConfigError)
    if (section, name) == ("model", "texture_patch") and v % 2 == 0:
        raise ConfigError(f"{where} = {v}: expected an odd number (the patch is centred on its pixel)")
    return v


def field_type(section: str, name: str) -> str:
    """The type ``section.name`` is declared with ("int", "float", "bool", "str"); the command
    line's ``commands._types.arg_field`` parses an option by it."""
    cls = SECTION_CLASSES[section]
    return _field_types(cls)[name]


def apply_overrides(cfg: Config, overrides: dict | None) -> Config:
    """Set the given fields of ``cfg`` in place and return it: the one way a preset or a
    run's config is changed (by the command line, by ``bevgs ablate``, on resume).

    ``overrides`` is ``{"data" | "model" | "train": {field: value}}``; a value of None
    means "not given" and leaves the field as it is. Unknown sections and fields are
    refused, and so are counts below 1 and values outside ``FIELD_LIMITS``.
    """
    for section, values in (overrides or {}).items():
        if section not in SECTIONS:
            raise ConfigError(f"unknown config section {section!r}{suggestion(section, SECTIONS)}; "
                              f"expected one of {SECTIONS}")
        sub = getattr(cfg, section)
        names = {f.name for f in dataclasses.fields(sub)}
        for name, value in values.items():
            if name not in names:
                raise ConfigError(f"unknown {section} field {name!r}{suggestion(name, names)}; "
                                  f"expected one of {sorted(names)}")
            if value is None:
                continue
            if (section, name) in POSITIVE_FIELDS and isinstance(value, (int, float)) and value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be positive")
            setattr(sub, name, check_field(section, name, value, f"--{name.replace('_', '-')}"))
    return cfg


def config_from_dict(d: dict, source: str = "config") -> Config:
    """Rebuild a Config, refusing unknown keys (a typo must not be silently ignored: the
    nearest known key is suggested), an unknown preset and values outside ``FIELD_LIMITS``.
    Keys left out take their defaults (configs written before a field existed)."""

    def build(cls, values, where, section=None):
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: {where} must be a mapping, got {describe(values)}")
        names = _field_types(cls)
        known_keys(values, names, f"{source}: {where}", error=ConfigError)
        if section is None:
            return cls(**values)
        return cls(**{k: check_field(section, k, v, source, names[k]) for k, v in values.items()})

    if not isinstance(d, dict):
        raise ConfigError(f"{source}: the config is {describe(d)}, expected a mapping")
    d = dict(d)
    sub = {k: d.pop(k, {}) for k in SECTIONS}
    known_keys(d, [f.name for f in dataclasses.fields(Config)] + list(SECTIONS), f"{source}: the top level",
               error=ConfigError)
    preset = d.get("preset", "paper")
    if not isinstance(preset, str) or preset not in PRESETS:
        raise ConfigError(f"{source}: 'preset' = {describe(preset)}{suggestion(preset, PRESETS)}: expected one of "
                          f"the presets {sorted(PRESETS)}")
    cfg = build(Config, d, "the top level")
    cfg.data = build(DataConfig, sub["data"], "'data'", "data")
    cfg.model = build(ModelConfig, sub["model"], "'model'", "model")
    cfg.train = build(TrainConfig, sub["train"], "'train'", "train")
    cfg.plane = build(PlaneConfig, sub["plane"], "'plane'", "plane")
    return cfg


def load_config(path: str | Path) -> Config:
    """Load ``config.json`` (or the one inside a run directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"no config found at {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except (UnicodeDecodeError, OSError) as e:
        raise ConfigError(f"{path}: not a readable config ({type(e).__name__}); expected JSON") from None
    return config_from_dict(load_json_text(text, path, error=ConfigError), source=str(path))

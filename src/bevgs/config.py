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
    # (bevgs.model.track_plane), the prior the model is then evaluated with (``--track-plane``);
    # False is the car plane of the frame's own INS record and what configs written before it mean
    track_plane: bool = False
    # texture training: the right view's render is mapped onto its target by the closed-form
    # per-channel gain and offset (bevgs.model.exposure) before the colour loss, so the texture
    # branch is not taught the other camera's exposure
    exposure_fit: bool = True


@dataclass
class Config:
    preset: str = "paper"
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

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
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; expected one of {sorted(PRESETS)}") from None


#: Fields that must be at least 1 when they are overridden.
POSITIVE_FIELDS = {("train", "epochs"), ("train", "batch_size"), ("model", "channels"), ("model", "texture_factor"),
                   ("model", "gaussian_upsample")}
SECTIONS = ("data", "model", "train")


def apply_overrides(cfg: Config, overrides: dict | None) -> Config:
    """Set the given fields of ``cfg`` in place and return it: the one way a preset or a
    run's config is changed (by the command line, by ``bevgs ablate``, on resume).

    ``overrides`` is ``{"data" | "model" | "train": {field: value}}``; a value of None
    means "not given" and leaves the field as it is. Unknown sections and fields are
    refused, and so are counts below 1.
    """
    for section, values in (overrides or {}).items():
        if section not in SECTIONS:
            raise ValueError(f"unknown config section {section!r}; expected one of {SECTIONS}")
        sub = getattr(cfg, section)
        names = {f.name for f in dataclasses.fields(sub)}
        for name, value in values.items():
            if name not in names:
                raise ValueError(f"unknown {section} field {name!r}; expected one of {sorted(names)}")
            if value is None:
                continue
            if (section, name) in POSITIVE_FIELDS and value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be positive")
            setattr(sub, name, value)
    return cfg


def config_from_dict(d: dict, source: str = "config") -> Config:
    """Rebuild a Config, refusing unknown keys (a typo must not be silently ignored)."""

    def build(cls, values, where):
        if not isinstance(values, dict):
            raise ValueError(f"{source}: {where} must be a mapping, got {type(values).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - names
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {sorted(unknown)} in {where}; expected {sorted(names)}")
        return cls(**values)

    d = dict(d)
    sub = {k: d.pop(k, {}) for k in ("data", "model", "train")}
    cfg = build(Config, d, "the top level")
    cfg.data = build(DataConfig, sub["data"], "'data'")
    cfg.model = build(ModelConfig, sub["model"], "'model'")
    cfg.train = build(TrainConfig, sub["train"], "'train'")
    return cfg


def load_config(path: str | Path) -> Config:
    """Load ``config.json`` (or the one inside a run directory)."""
    path = Path(path)
    if path.is_dir():
        path = path / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"no config found at {path}")
    try:
        d = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from None
    return config_from_dict(d, source=str(path))

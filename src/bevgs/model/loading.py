"""Loading a model: the one way every command, evaluation and trainer gets one.

A model comes from one of four sources, told apart in one place (``model_source``):

* nothing (None): the model shipped inside the package (``model_file.shipped_model_path``);
* a ``.safetensors`` model file (the format of ``bevgs export``, ``model_file``);
* a training run directory or checkpoint file (``checkpoint``): a geometry run, or a
  texture run, which holds the whole model (frozen geometry included);
* an ``.onnx`` predictor (``bevgs export --format onnx``), run by onnxruntime
  (``bevgs.deploy``): only where the caller says it can take one (``onnx_ok``), as it
  gives the predictor's outputs and nothing of the networks inside.

Every weight comes from the file, so the networks are built without ImageNet weights
(``weights_config``); the loaded config itself is left as it was trained, so what an
evaluation saves beside its report is the run's own config.

    loaded = load_model("runs/tex")            # or None, or "model.safetensors"
    loaded.model(image, K, R_vert2cam)         # in eval mode, on the device
    loaded.config, loaded.branch, loaded.arch, loaded.meta
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from torch import nn

from ..config import Config, ModelConfig
from .bevgs import BEVGS
from .checkpoint import CheckpointError, copy_weights, init_from_checkpoint, load_checkpoint
from .model_file import ModelFileError, read_model_file, shipped_model_path
from .registry import build_geometry_model

#: Where a model can come from (``model_source``).
SOURCES = ("shipped", "model file", "checkpoint", "onnx model")


def model_source(ckpt: str | Path | None) -> str:
    """Which of ``SOURCES`` ``ckpt`` (a ``--ckpt`` value) names."""
    if ckpt is None:
        return "shipped"
    if str(ckpt).endswith(".onnx"):
        return "onnx model"
    return "model file" if str(ckpt).endswith(".safetensors") else "checkpoint"


def weights_config(cfg: Config) -> ModelConfig:
    """``cfg.model`` for building a network whose weights are then loaded: no ImageNet
    weights are fetched. A copy: ``cfg`` is not changed."""
    return dataclasses.replace(cfg.model, pretrained=False)


def build_full_model(cfg: Config, texture_arch: str = "bevgs", geometry_arch: str = "bevgs") -> BEVGS:
    """An untrained BEVGS of ``cfg``'s shapes, to load weights into."""
    mc = weights_config(cfg)
    geometry = build_geometry_model(geometry_arch, mc, cfg.data.input_size)
    return BEVGS(mc, cfg.data.input_size, geometry=geometry, texture_arch=texture_arch)


@dataclass
class LoadedModel:
    """A model with where it came from."""

    model: nn.Module  # in eval mode, on the device asked for
    config: Config  # the config it was trained with
    source: str  # "shipped", "model file", "texture run" or "geometry run"
    path: str  # the file read: the .safetensors file or the checkpoint .pt
    given: str | None  # what was asked for (a run directory, a file; None: the shipped model)
    branch: str  # "texture" (a full model: geometry + texture) or "geometry"
    arch: str  # the texture architecture of a full model, the geometry architecture otherwise
    meta: dict = field(default_factory=dict)  # the training meta (checkpoint ``meta``, model file ``train_meta``)
    epoch: int | None = None
    step: int | None = None
    train_time_s: float | None = None
    info: dict = field(default_factory=dict)  # a model file's metadata (name, metrics, reference, ...)

    def describe(self) -> dict:
        """What ``summary.json`` files record of the model."""
        if self.source in ("shipped", "model file", "onnx model"):
            return {"source": self.source, "path": self.path, "name": self.info.get("name")}
        return {"source": self.source, "path": str(self.given)}


def load_model(ckpt: str | Path | None = None, expected_preset: str | None = None, device="cpu",
               branch: str | None = None, onnx_ok: bool = False) -> LoadedModel:
    """Load the model ``ckpt`` names (see the module docstring).

    ``expected_preset`` refuses a model of another preset; ``branch`` ("geometry" or
    "texture") refuses a model of the other kind (model files always hold full models);
    an ``.onnx`` file is refused unless ``onnx_ok``.
    Raises ModelFileError / CheckpointError / OnnxModelError / FileNotFoundError with the reason.
    """
    if branch not in (None, "geometry", "texture"):
        raise ValueError(f"unknown branch {branch!r}; expected 'geometry' or 'texture'")
    source = model_source(ckpt)
    if source == "onnx model":
        return _load_onnx(Path(ckpt), expected_preset, branch, onnx_ok)
    if source != "checkpoint":
        if branch == "geometry":
            raise ModelFileError(f"{ckpt or shipped_model_path()}: a model file holds a full model; "
                                 "a geometry run or checkpoint was asked for")
        path = Path(ckpt) if ckpt is not None else shipped_model_path()
        if ckpt is None and not path.is_file():
            raise ModelFileError(f"no --ckpt given and no shipped model in this installation ({path} is missing)")
        state, cfg, info = read_model_file(path, expected_preset)
        texture_arch = info.get("texture_arch") or "bevgs"
        model = build_full_model(cfg, texture_arch)
        try:
            missing, unexpected = model.load_state_dict(state, strict=False)
        except RuntimeError as e:  # a tensor of another shape
            raise ModelFileError(f"{path.with_suffix('.safetensors')}: weights do not fit the model of its config "
                                 f"({str(e).splitlines()[-1][:300]})") from None
        if missing or unexpected:
            raise ModelFileError(f"{path.with_suffix('.safetensors')}: weights do not fit the model of its config "
                                 f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
        return LoadedModel(model.to(device).eval(), cfg, source, str(path), None if ckpt is None else str(ckpt),
                           "texture", texture_arch, {"texture_arch": texture_arch, **info.get("train_meta", {})},
                           info=info)
    ck = load_checkpoint(ckpt, expected_preset=expected_preset, branch=branch, map_location="cpu")
    cfg, meta = ck["config"], ck.get("meta", {})
    kind = ck.get("branch")
    if kind == "texture":
        arch = meta.get("texture_arch", "bevgs")
        model = build_full_model(cfg, arch, meta.get("geometry_arch", "bevgs"))
    elif kind == "geometry":
        arch = meta.get("arch", "bevgs")
        model = build_geometry_model(arch, weights_config(cfg), cfg.data.input_size,
                                     **(meta.get("arch_options", {}) if arch == "multiview" else {}))
    else:
        raise CheckpointError(f"{ck['path']}: unknown branch {kind!r}")
    try:
        model.load_state_dict(ck["model"])
    except (RuntimeError, TypeError) as e:  # another architecture or grid
        raise CheckpointError(f"{ck['path']}: its weights do not fit the model of its config "
                              f"({str(e).splitlines()[-1][:300]})") from None
    return LoadedModel(model.to(device).eval(), cfg, f"{kind} run", ck["path"], str(ckpt), kind, arch, meta,
                       ck.get("epoch"), ck.get("step"), ck.get("train_time_s"))


def _load_onnx(path: Path, expected_preset: str | None, branch: str | None, onnx_ok: bool) -> LoadedModel:
    if not onnx_ok:
        raise ModelFileError(f"{path}: an ONNX predictor gives elevation, uncertainty and SH only, and runs in "
                             "'bevgs reconstruct'; this command needs the model's networks: give its "
                             ".safetensors model file or its training run")
    from ..deploy import OnnxModel

    m = OnnxModel(path)
    if expected_preset and m.config.preset != expected_preset:
        raise ModelFileError(f"{path}: the model is for the '{m.config.preset}' preset, not '{expected_preset}'")
    if branch and m.branch != branch:
        raise ModelFileError(f"{path}: a {m.branch} model; a {branch} model was asked for")
    arch = m.meta.get("texture_arch") or m.meta.get("source", {}).get("arch") or "bevgs"
    return LoadedModel(m, m.config, "onnx model", str(path), str(path), m.branch, arch, m.meta.get("source", {}),
                       info={"name": path.stem, **m.meta})


#: What a model file's config and a new run's must agree on for the run to start from its
#: weights: what gives a tensor its meaning though not its shape.
INIT_MUST_MATCH = {"geometry": ("geometry_prior", "geometry_backbone", "n_anchors", "offset_bins",
                                "offset_range_cm"),
                   "texture": ("texture_backbone", "texture_skip", "texture_patch", "sh_degree")}


def init_branch(model: nn.Module, init: str | Path, branch: str, cfg: Config, arch: str) -> str:
    """Fine-tuning: copy into ``model`` the weights of ``init`` for ``branch`` ("geometry":
    ``model`` is a geometry model; "texture": ``model`` is a full model, whose texture branch
    alone is copied), and return the file read. ``init`` is a run or checkpoint of that
    branch, of ``cfg``'s preset and of architecture ``arch``, or a full model: a model file,
    or ``shipped`` for the shipped one, whose branch is taken (geometry: its bevgs geometry
    branch). Raises CheckpointError / ModelFileError saying what does not fit."""
    prefix = "texture." if branch == "texture" else ""
    key = "texture_arch" if branch == "texture" else "arch"
    if str(init) != "shipped" and model_source(init) == "checkpoint":
        return init_from_checkpoint(model, init, branch, cfg.preset, prefix=prefix,
                                    meta_must_match={key: arch})["path"]
    full = load_model(None if str(init) == "shipped" else init, expected_preset=cfg.preset, branch="texture")
    given = "the shipped model" if str(init) == "shipped" else full.path
    own_arch = full.arch if branch == "texture" else "bevgs"
    if own_arch != arch:
        raise ModelFileError(f"{given}: its {branch} branch is {own_arch!r}; this run trains {arch!r}")
    for name in INIT_MUST_MATCH[branch]:
        theirs, ours = getattr(full.config.model, name), getattr(cfg.model, name)
        if theirs != ours:
            raise ModelFileError(f"{given}: model.{name} is {theirs!r}, this run's is {ours!r}; "
                                 "its weights would mean something else here")
    state = full.model.state_dict() if branch == "texture" else full.model.geometry.state_dict()
    copy_weights(model, state, full.path, prefix)
    return full.path

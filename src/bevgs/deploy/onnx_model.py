"""An exported ONNX predictor, run by onnxruntime (no bevgs network is built).

``OnnxModel(path)`` reads the graph and the metadata ``bevgs export --format onnx``
embedded in it (``ONNX_FORMAT``: the config, the inputs and outputs, the parity measured
at export). ``run`` takes and gives numpy arrays: what a vehicle's process calls.
Called like a bevgs model, with torch tensors (``model(image, K, R_vert2cam, R_l2c=...)``),
it returns the dict the bevgs pipeline reads (elevation, uncertainty and, for a full
model, the ``GridGaussians``), so ``bevgs reconstruct --ckpt M.onnx`` runs unchanged.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..config import Config, config_from_dict
from ..frames import LEVEL_CAR_FROM_VERTICAL
from ..validate import InputError, load_json_text

#: The ``metadata_props`` key and format tag of the metadata bevgs embeds in its ONNX files.
METADATA_KEY = "bevgs"
ONNX_FORMAT = "bevgs-onnx-1"
#: Graph inputs: always these three; ``R_l2c`` too for a model with the car-plane prior.
BASE_INPUTS = ("image", "K", "R_vert2cam")
#: Graph inputs a feed may leave out (zeros then): a car-plane model's prior offset (cm), which
#: ``bevgs.plane.track`` measures. Graphs exported before it was added lack it.
OPTIONAL_INPUTS = ("prior_offset_cm",)


class OnnxModelError(InputError):
    """An ONNX file that is missing, unreadable or not a bevgs predictor."""


def _session(path: Path, threads: int | None, spinning: bool = False):
    try:
        import onnxruntime as ort
    except ImportError:
        raise OnnxModelError(f"{path}: running an ONNX model needs onnxruntime "
                             "(pip install onnxruntime, or bevgs[onnx])") from None
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads or os.cpu_count() or 1)
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime's InvalidGraph, InvalidProtobuf, NoSuchFile, ...
        raise OnnxModelError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {str(e)[:300]})") from None


def read_metadata(session, path: Path) -> dict:
    """The bevgs metadata embedded in an ONNX file (refuses a file without it)."""
    props = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in props:
        raise OnnxModelError(f"{path}: an ONNX model without bevgs metadata; export it with "
                             "'bevgs export RUN --format onnx'")
    meta = load_json_text(props[METADATA_KEY], f"{path} (its bevgs metadata)", error=OnnxModelError)
    if not isinstance(meta, dict) or meta.get("format") != ONNX_FORMAT:
        raise OnnxModelError(f"{path}: bevgs metadata of format {meta.get('format') if isinstance(meta, dict) else None!r}, "
                             f"expected {ONNX_FORMAT!r}")
    return meta


class OnnxModel:
    """A bevgs predictor exported to ONNX, on onnxruntime's CPU provider.

    ``threads``: onnxruntime's intra-op threads (default: every core). ``spinning``: let
    idle threads spin between operators, onnxruntime's own default (off here: on 2 cores
    shared with other work, spinning took 1.27x the wall time, ``bench/model.py``).
    """

    def __init__(self, path: str | Path, threads: int | None = None, spinning: bool = False):
        self.path = Path(path)
        if not self.path.is_file():
            raise OnnxModelError(f"{self.path}: ONNX model not found")
        self.session = _session(self.path, threads, spinning)
        self.meta = read_metadata(self.session, self.path)
        try:
            self.config: Config = config_from_dict(self.meta["config"], source=f"{self.path} metadata")
        except (KeyError, TypeError, ValueError) as e:
            raise OnnxModelError(f"{self.path}: unusable config in its metadata ({str(e)[:400]})") from None
        self.input_names = tuple(i.name for i in self.session.get_inputs())
        self.output_names = tuple(o.name for o in self.session.get_outputs())
        if self.input_names[:3] != BASE_INPUTS:
            raise OnnxModelError(f"{self.path}: graph inputs {list(self.input_names)}, expected {list(BASE_INPUTS)} first")
        # what ``bevgs.model.inputs`` reads from a batch: always, and where the batch has it
        self.extra_inputs = tuple(n for n in self.input_names[3:] if n not in OPTIONAL_INPUTS)
        self.optional_inputs = tuple(n for n in self.input_names[3:] if n in OPTIONAL_INPUTS)
        self.branch = "texture" if "sh" in self.output_names else "geometry"
        self.image_size = tuple(self.config.data.input_size)

    def eval(self):
        """A no-op, as for a torch module (the graph is exported in eval mode)."""
        return self

    def run(self, image: np.ndarray, K: np.ndarray, R_vert2cam: np.ndarray,
            R_l2c: np.ndarray | None = None, prior_offset_cm: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """image [B, 3, H, W] float32 in [0, 1] at the model's input size, K [B, 3, 3] of that
        image, R_vert2cam [B, 3, 3], R_l2c [B, 3, 3] (optional: a level car without it),
        prior_offset_cm [B] cm (optional: 0; a graph without that input refuses one) ->
        {"elevation" [B, 164, 64] cm, "uncertainty" [B, 164, 64] cm, "sh" [B, N, K, 3]}."""
        image = np.ascontiguousarray(image, dtype=np.float32)
        if image.ndim != 4 or image.shape[1] != 3 or tuple(image.shape[-2:]) != self.image_size:
            raise ValueError(f"{self.path.name} takes images [B, 3, {self.image_size[0]}, {self.image_size[1]}], "
                             f"got {list(image.shape)}")
        B = image.shape[0]
        feeds = {"image": image, "K": _matrices(K, B, "K"), "R_vert2cam": _matrices(R_vert2cam, B, "R_vert2cam")}
        if "R_l2c" in self.extra_inputs:
            feeds["R_l2c"] = (_matrices(R_l2c, B, "R_l2c") if R_l2c is not None
                              else (feeds["R_vert2cam"].astype(np.float64) @ LEVEL_CAR_FROM_VERTICAL).astype(np.float32))
        if "prior_offset_cm" in self.optional_inputs:
            feeds["prior_offset_cm"] = (np.zeros(B, np.float32) if prior_offset_cm is None
                                        else _per_image(prior_offset_cm, B, "prior_offset_cm"))
        elif prior_offset_cm is not None:
            raise ValueError(f"{self.path.name} takes no prior_offset_cm (exported before the graph had that input; "
                             "export the model again)")
        return dict(zip(self.output_names, self.session.run(None, feeds)))

    def __call__(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None) -> dict:
        """The bevgs pipeline's call: torch tensors in, torch tensors (and GridGaussians) out."""
        import torch

        from ..render import GridGaussians

        arr = lambda t: None if t is None else t.detach().cpu().numpy()  # noqa: E731
        out = {k: torch.from_numpy(v) for k, v in self.run(arr(image), arr(K), arr(R_vert2cam), arr(R_l2c),
                                                                     arr(prior_offset_cm)).items()}
        if "sh" in out:
            mc = self.config.model
            out["gaussians"] = GridGaussians.from_elevation(out["elevation"], out["sh"], grid=mc.gaussian_grid,
                                                            scale=mc.gaussian_scale, opacity=mc.gaussian_opacity,
                                                            antialiased=mc.gaussian_antialiased)
        return out


def _matrices(m, batch: int, name: str) -> np.ndarray:
    m = np.asarray(m, dtype=np.float32)
    if m.shape != (batch, 3, 3):
        raise ValueError(f"{name} must be [{batch}, 3, 3] (one per image), got {list(m.shape)}")
    return np.ascontiguousarray(m)


def _per_image(v, batch: int, name: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float32)
    if v.shape != (batch,):
        raise ValueError(f"{name} must be [{batch}] (one per image), got {list(v.shape)}")
    return np.ascontiguousarray(v)

"""The whole predictor (geometry + texture) as one ONNX graph.

``export_onnx(loaded, "M.onnx")`` traces the model with PyTorch's TorchScript-based ONNX
exporter (which needs no other package), embeds bevgs's metadata (the config, the
inputs and outputs, the source model), and then checks the file: onnxruntime runs it on
a fixed input beside PyTorch and the largest differences are recorded in the metadata
and returned. An opset or operator the exporter cannot handle is an ``OnnxExportError``
that names it.
"""

from __future__ import annotations

import io
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..fileio import atomic_write_bytes
from ..frames import LEVEL_CAR_FROM_VERTICAL, REF_PLANE_Y, rot_x
from .onnx_model import BASE_INPUTS, METADATA_KEY, ONNX_FORMAT, OPTIONAL_INPUTS, OnnxModel

#: The opset written by default; grid_sample (the view transform) needs 16 or later.
DEFAULT_OPSET = 17
MIN_OPSET = 16
#: Check input of the prior offset (cm): not zero, so that the parity covers that input.
CHECK_PRIOR_OFFSET_CM = 0.8
#: Parity of the exported graph against PyTorch on the check input (what the export refuses beyond).
PARITY_TOLERANCE = {"elevation": 1e-3, "uncertainty": 1e-3, "sh": 1e-4}


class OnnxExportError(ValueError):
    """The model cannot be written to ONNX as asked (the message says what failed and why)."""


class PredictorGraph(nn.Module):
    """What the ONNX graph computes: a bevgs model's outputs as a tuple, in ``output_names``'s order."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.extra_inputs = tuple(getattr(model, "extra_inputs", ()))
        unknown = set(self.extra_inputs) - {"R_l2c"}
        if unknown:
            raise OnnxExportError(f"the model reads {sorted(unknown)}, which an ONNX predictor cannot take "
                                  "(a baseline that reads the GT is not a predictor)")
        # the optional inputs a graph can take (``OPTIONAL_INPUTS``); a feed without them gives zeros
        self.optional_inputs = tuple(k for k in getattr(model, "optional_inputs", ()) if k in OPTIONAL_INPUTS)
        self.full = hasattr(model, "texture")
        self.output_names = ("elevation", "uncertainty") + (("sh",) if self.full else ())

    @property
    def input_names(self) -> tuple[str, ...]:
        return BASE_INPUTS + self.extra_inputs + self.optional_inputs

    def forward(self, image, K, R_vert2cam, *more):
        out = self.model(image, K, R_vert2cam, **dict(zip(self.extra_inputs + self.optional_inputs, more)))
        return tuple(out[k].float() for k in self.output_names)


def check_inputs(image_size: tuple[int, int], batch: int = 1, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed input for the parity check: a seeded smooth random image, the RSRD-like camera
    of the render tests (``render.testing.rsrd_camera``) at the network's size, and a car
    tilted 0.3 deg against the INS and a prior offset of ``CHECK_PRIOR_OFFSET_CM`` (so the
    prior is not the reference plane)."""
    from ..render.testing import rsrd_camera

    H, W = image_size
    g = torch.Generator().manual_seed(seed)
    image = torch.nn.functional.interpolate(torch.rand(batch, 3, H // 8, W // 8, generator=g), size=(H, W),
                                            mode="bilinear", align_corners=False)
    image = (image + 0.05 * torch.rand(batch, 3, H, W, generator=g)).clamp(0, 1)
    cam = rsrd_camera(W / 960)
    R_l2c = cam.R_vert2cam @ rot_x(math.radians(0.3)) @ LEVEL_CAR_FROM_VERTICAL
    as_batch = lambda m: torch.tensor(m, dtype=torch.float32).expand(batch, 3, 3).contiguous()  # noqa: E731
    return {"image": image, "K": as_batch(cam.K), "R_vert2cam": as_batch(cam.R_vert2cam), "R_l2c": as_batch(R_l2c),
            "prior_offset_cm": torch.full((batch,), CHECK_PRIOR_OFFSET_CM)}


def _trace(graph: PredictorGraph, inputs: dict, opset: int) -> bytes:
    from torch.onnx import errors
    from torch.onnx._constants import ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET as max_opset

    if not MIN_OPSET <= opset <= max_opset:
        hint = (f"the view transform's grid_sample needs opset {MIN_OPSET} or later" if opset < MIN_OPSET
                else f"this PyTorch's exporter writes up to opset {max_opset}")
        raise OnnxExportError(f"cannot export to ONNX opset {opset}: {hint}; use --opset {MIN_OPSET}-{max_opset} "
                              f"(default {DEFAULT_OPSET})")
    names = graph.input_names
    dynamic = {n: {0: "batch"} for n in names + graph.output_names}
    buf = io.BytesIO()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)  # the shape checks, constant while tracing
            # the TorchScript-based exporter on purpose: it needs no package beyond onnx
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(graph, tuple(inputs[n] for n in names), buf, input_names=list(names),
                              output_names=list(graph.output_names), opset_version=opset, dynamic_axes=dynamic,
                              do_constant_folding=True, dynamo=False)
    except errors.OnnxExporterError as e:  # UnsupportedOperatorError and the rest: the exporter's own words
        raise OnnxExportError(f"cannot export to ONNX opset {opset}: {str(e).splitlines()[0][:400]}") from None
    return buf.getvalue()


def _with_metadata(onnx_bytes: bytes, meta: dict) -> bytes:
    try:
        import onnx
    except ImportError:
        raise OnnxExportError("writing an ONNX model needs the onnx package (pip install onnx onnxruntime, "
                              "or bevgs[onnx])") from None

    model = onnx.load_from_string(onnx_bytes)
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = METADATA_KEY, json.dumps(meta)
    model.producer_name = "bevgs"
    return model.SerializeToString()


def parity(graph: PredictorGraph, onnx_model: OnnxModel, inputs: dict) -> dict[str, float]:
    """Largest absolute difference per output, onnxruntime against PyTorch, on ``inputs``."""
    names = graph.input_names
    with torch.no_grad():
        ref = dict(zip(graph.output_names, graph(*(inputs[n] for n in names))))
    got = onnx_model.run(*(inputs[n].numpy() for n in names))
    return {k: float(np.abs(got[k] - ref[k].numpy()).max()) for k in graph.output_names}


def export_onnx(model: nn.Module, config, path: str | Path, opset: int = DEFAULT_OPSET, source: dict | None = None,
                check: bool = True) -> dict:
    """Write ``model`` (a full model or a geometry model, in eval mode) as the ONNX predictor
    ``path``; returns the metadata written (with ``parity`` when ``check``). Refuses a graph
    whose outputs differ from PyTorch's by more than ``PARITY_TOLERANCE``."""
    path = Path(path)
    if path.suffix != ".onnx":
        raise OnnxExportError(f"{path}: the output of an ONNX export must end in .onnx")
    graph = PredictorGraph(model.cpu()).eval()
    inputs = check_inputs(tuple(config.data.input_size))
    meta = {"format": ONNX_FORMAT, "config": config.to_dict(), "branch": "texture" if graph.full else "geometry",
            "texture_arch": getattr(model, "texture_arch", None), "inputs": list(graph.input_names),
            "outputs": list(graph.output_names), "opset": opset, "torch": torch.__version__,
            "camera_height_m": REF_PLANE_Y, "source": source or {},
            "units": {"image": "[B, 3, H, W] float32 RGB in [0, 1]", "K": "[B, 3, 3] of that image",
                      "R_vert2cam": "[B, 3, 3]", "R_l2c": "[B, 3, 3] (the calibration's)",
                      "prior_offset_cm": "[B] cm, raises the car-plane prior (the track plane's offset; 0 if unknown)",
                      "elevation": "[B, 164, 64] cm", "uncertainty": "[B, 164, 64] cm",
                      "sh": "[B, N, (L+1)^2, 3] on the Gaussian grid"}}
    data = _with_metadata(_trace(graph, inputs, opset), meta)
    atomic_write_bytes(path, data)
    graph.eval()  # the exporter restores the mode it found; make sure of it
    if check:
        meta["parity"] = parity(graph, OnnxModel(path), inputs)
        bad = {k: v for k, v in meta["parity"].items() if not v <= PARITY_TOLERANCE[k]}
        if bad:
            path.unlink()
            raise OnnxExportError(f"{path}: onnxruntime's outputs differ from PyTorch's by {bad} (tolerances "
                                  f"{PARITY_TOLERANCE}); the file was removed")
        atomic_write_bytes(path, _with_metadata(data, meta))
    return meta

"""The learned relief read-out: a small BEV network that weighs and sharpens the two shapes of
the road on the views' surface plane.

Without learning (``SweepPlaneGeometry``, ``readout="relief"``) the shape of the road about the
views' surface plane is the mean of two shapes: the mono net's (its prediction less its own
least-squares plane) and the views' (the relief ``sweep.align_relief`` measures, less its own
plane). Both are smooth copies of the road's shape, and each is good in other places. On the
tuning split (``data/tx_tune``, 30 frames, ``right``) the least-squares shares of the two run
from 0.26 / 0.95 (network / views) on the cells whose relief sd is under 1.4 cm to 0.74 / 0.32
at 5.3-6.2 cm (``docs/results.md``): one share for all cells, as the mean is, fits neither, and
the shares' sum above 1 where the views measure well is the regularised relief's shrinkage.

``ReliefHead`` reads per cell the ``FEATURES`` (both shapes, the log of both spreads, whether a
view measured the cell) and returns a correction to the mean and the log of a Laplace scale of
the error, relative to the network's spread::

    shape = detrend(0.5 (mono_shape + views_shape) + delta)       detrend: less its plane
    elevation = plane + shape
    uncertainty = sqrt(plane_sd^2 + 2 b^2),  b = mono_sd exp(log_b)

The plane stays the views' (the head corrects shapes only). The last layer starts at zero, so
an untrained head is the mean exactly. Its weights are a ``.safetensors`` file beside a
``.json`` (``save_relief_head``, ``load_relief_head``); ``bevgs train relief-head`` trains one
(``bevgs.train.relief_head``), and ``shipped_relief_head_path`` is the one shipped.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn

from ..fileio import atomic_open, atomic_write_text
from ..frames import GEOMETRY_GRID
from ..sweep.relief import detrended
from ..validate import MAX_SMALL_FILE, InputError, describe, load_json_text
from .model_file import ASSETS

FORMAT = "bevgs-relief-head-1"
#: The per-cell inputs, in channel order.
FEATURES = ("mono_shape_cm", "views_shape_cm", "log_views_sd", "views_measured", "log_mono_sd")
#: The views' relief sd (cm) that stands in for a cell no view measured, in ``log_views_sd``.
UNMEASURED_SD_CM = 50.0
#: Channels and the dilations of the residual blocks (3 x 3 convolutions): a receptive field of
#: about 1 m (33 cells), the size of the largest potholes and humps.
WIDTH = 32
DILATIONS = (1, 2, 4, 8, 1)
SHIPPED_NAME = "bevgs_relief_head"


class ReliefHeadError(InputError):
    """A relief-head file that is missing, unreadable or of another format."""


def shipped_relief_head_path() -> Path:
    return ASSETS / f"{SHIPPED_NAME}.safetensors"


def detrend(shape: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] ``shape`` less its least-squares plane over the whole grid (``sweep.relief.detrended``,
    every cell weighed alike; differentiable)."""
    return detrended(shape, torch.ones_like(shape), grid)


def relief_features(mono_shape, views_shape, views_sd, mono_sd) -> torch.Tensor:
    """[B, len(FEATURES), nz, nx] float32 from the [B, nz, nx] cm maps: the network's shape and
    the views' (both less their own plane), the views' relief sd (inf where none measured) and
    the network's spread."""
    measured = torch.isfinite(views_sd)
    sd = torch.where(measured, views_sd.clamp_min(1e-3), torch.full_like(views_sd, UNMEASURED_SD_CM))
    views = torch.where(measured, views_shape, torch.zeros_like(views_shape))
    return torch.stack([mono_shape, views, sd.log(), measured.to(mono_shape.dtype),
                        mono_sd.clamp_min(1e-3).log()], 1).float()


class _Block(nn.Module):
    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.body = nn.Sequential(nn.GELU(), nn.Conv2d(width, width, 3, padding=dilation, dilation=dilation),
                                  nn.GELU(), nn.Conv2d(width, width, 1))

    def forward(self, h):
        return h + self.body(h)


class ReliefHead(nn.Module):
    """The network of the module docstring: ``forward(features)`` -> (shape [B, nz, nx] cm,
    Laplace scale b [B, nz, nx] cm)."""

    def __init__(self, width: int = WIDTH, dilations=DILATIONS):
        super().__init__()
        self.width, self.dilations = int(width), tuple(int(d) for d in dilations)
        self.inp = nn.Conv2d(len(FEATURES), self.width, 3, padding=1)
        self.blocks = nn.Sequential(*[_Block(self.width, d) for d in self.dilations])
        self.out = nn.Conv2d(self.width, 2, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def options(self) -> dict:
        return {"width": self.width, "dilations": list(self.dilations)}

    def forward(self, features: torch.Tensor):
        o = self.out(self.blocks(self.inp(features)))
        mean = 0.5 * (features[:, 0] + features[:, 1])
        shape = detrend(mean + o[:, 0])
        b = torch.exp(o[:, 1].clamp(-8.0, 8.0) + features[:, 4])
        return shape, b

    def read_out(self, mono_shape, views_shape, views_sd, mono_sd):
        """(shape, b) [B, nz, nx] of the cm maps (``relief_features``'s arguments)."""
        return self(relief_features(mono_shape, views_shape, views_sd, mono_sd))


def save_relief_head(head: ReliefHead, path, meta: dict | None = None) -> Path:
    """Write ``head``'s weights (float32) to ``path`` (.safetensors) and its options and
    ``meta`` to the .json beside it, atomically."""
    from safetensors.torch import save

    path = Path(path).with_suffix(".safetensors")
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().float().contiguous().cpu() for k, v in head.state_dict().items()}
    with atomic_open(path, "wb") as f:
        f.write(save(state, metadata={"format": FORMAT}))
    info = {"format": FORMAT, "features": list(FEATURES), **head.options(), **(meta or {})}
    atomic_write_text(path.with_suffix(".json"), json.dumps(info, indent=2) + "\n")
    return path


def load_relief_head(path=None) -> tuple[ReliefHead, dict]:
    """(head in eval mode, its .json) from ``path`` (a .safetensors file; None: the shipped one)."""
    from safetensors.torch import load_file

    path = Path(path).with_suffix(".safetensors") if path is not None else shipped_relief_head_path()
    meta_path = path.with_suffix(".json")
    if not path.is_file():
        raise ReliefHeadError(f"{path}: relief-head weights not found")
    if not meta_path.is_file():
        raise ReliefHeadError(f"{meta_path}: the relief head's metadata not found (it lies beside the weights)")
    try:
        if meta_path.stat().st_size > MAX_SMALL_FILE:
            raise ReliefHeadError(f"{meta_path}: {meta_path.stat().st_size} bytes, more than a relief head's "
                                  f"metadata ({MAX_SMALL_FILE})")
        text = meta_path.read_text(encoding="utf-8")
    except (ValueError, OSError) as e:  # UnicodeDecodeError
        raise ReliefHeadError(f"{meta_path}: the relief head's metadata is not valid JSON ({str(e)[:200]})") from None
    meta = load_json_text(text, meta_path, error=ReliefHeadError)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise ReliefHeadError(f"{meta_path}: not a relief-head file (expected format {FORMAT!r}, got "
                              f"{describe(meta.get('format')) if isinstance(meta, dict) else describe(meta)})")
    if list(meta.get("features", [])) != list(FEATURES):
        raise ReliefHeadError(f"{meta_path}: the head reads features {meta.get('features')}, this version makes "
                              f"{list(FEATURES)}")
    try:
        head = ReliefHead(int(meta["width"]), tuple(meta["dilations"]))
        state = load_file(str(path))
    except Exception as e:  # KeyError, TypeError, SafetensorError, OSError
        raise ReliefHeadError(f"{path}: not a readable relief head ({type(e).__name__}: {e})") from None
    try:
        head.load_state_dict(state)
    except RuntimeError as e:
        raise ReliefHeadError(f"{path}: weights do not fit the head of its .json ({e})") from None
    return head.eval(), meta


__all__ = ["ReliefHead", "ReliefHeadError", "FEATURES", "detrend", "relief_features", "save_relief_head",
           "load_relief_head", "shipped_relief_head_path"]

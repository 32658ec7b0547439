"""Which tilt a model's mount is given in an evaluation (``bevgs eval --lane-pitch`` or
``--track-plane``), and the check that the model takes a mount at all."""

from __future__ import annotations

from torch.utils.data import Dataset

from ..model.inputs import require_mount
from .lane import LanePitchSamples
from .track import TrackPlaneSamples

#: ``tilt`` values of the evaluations: where each frame's tilt comes from, and the key of
#: ``metrics.json`` that records what was given.
TILT_SOURCES = {"lanes": "lane_pitch", "track": "track_plane", "track-past": "track_plane"}


def tilted_samples(tilt: str, dataset: Dataset, data_root, split: str, cfg, model, name: str,
                   height: float | None = None):
    """``dataset`` with each frame's tilt from ``tilt`` (a key of ``TILT_SOURCES``) given to
    the mount of ``model`` (``name``: what to call it in an error); ``height``: the nominal
    camera height of the track's fit. Refused for a model that takes no mount."""
    if tilt not in TILT_SOURCES:
        raise ValueError(f"unknown tilt source {tilt!r}; expected one of {sorted(TILT_SOURCES)}")
    require_mount(model, "--lane-pitch" if tilt == "lanes" else "--track-plane", name)
    if tilt == "lanes":
        return LanePitchSamples(dataset, data_root, split, cfg)
    return TrackPlaneSamples(dataset, data_root, split, cfg, height, causal=tilt == "track-past")

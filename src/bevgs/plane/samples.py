"""A split with each frame's plane given to a model's mount (``--plane lanes|track|track-past``
of ``bevgs eval``, ``bevgs calibrate`` and, for ``track``, ``bevgs train geometry``).

``plane_samples`` picks the wrapper of ``bevgs.plane.PLANES``' name: the lane markings' tilt
(``lane_samples``) or the drive's other poses (``track_samples``); the car plane needs none.
The caller checks that the model takes a mount (``bevgs.model.inputs.require_mount``): this
package knows no model.
"""

from __future__ import annotations

from torch.utils.data import Dataset

from . import PLANE_RECORDS
from .lane_samples import LanePitchSamples
from .mounts import TurnedMountSamples
from .track_samples import TrackPlaneSamples


def plane_samples(plane: str, dataset: Dataset, data_root, split: str, cfg,
                  height: float | None = None) -> TurnedMountSamples:
    """``dataset`` (frames of ``split`` under ``data_root``, as ``cfg`` reads them) with each
    frame's mount turned by ``plane`` (a key of ``PLANE_RECORDS``), with the priors of
    ``cfg.plane``; ``height``: the nominal camera height of the track's fit (default: the
    dataset's)."""
    if plane not in PLANE_RECORDS:
        raise ValueError(f"the plane {plane!r} turns no mount; expected one of {sorted(PLANE_RECORDS)}")
    if plane == "lanes":
        return LanePitchSamples(dataset, data_root, split, cfg)
    return TrackPlaneSamples(dataset, data_root, split, cfg, height, causal=plane == "track-past")

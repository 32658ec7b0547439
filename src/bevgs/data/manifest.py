"""A dataset's settings manifest (``synth.json``), as its readers see it.

The generator writes ``synth.json`` beside the RSRD layout; evaluation, training and
the planes read the nominal camera height from it here, without importing the generator.
"""

from __future__ import annotations

import json
from pathlib import Path

from ..frames import REF_PLANE_Y
from ..validate import number

#: The settings manifest's file name, at a dataset's root.
MANIFEST = "synth.json"
#: The manifest's record of the vertical frame its GT is binned in: "record", each frame's INS
#: record's (as RSRD's GT; the generator since 2026-12-21), or "exact" (exact records: the
#: same). A manifest without it that draws INS errors predates the change: its GT is in the
#: camera's true vertical frame ("true"), which no reader of the records can know.
GT_FRAME = "gt_vertical_frame"


def gt_vertical_frame(settings: dict) -> str:
    """The ``GT_FRAME`` of a manifest's settings, its legacy value where it predates it."""
    if GT_FRAME in settings:
        return settings[GT_FRAME]
    return "true" if settings.get("ins_noise", 0.0) else "exact"


def stale_gt_warning(root) -> str | None:
    """Why the GT of the synthetic dataset at ``root`` does not match its records, or None: a
    set made with INS errors before the GT followed the records' vertical frame scores every
    prediction against a frame tilted by the records' attitude error (0.03 deg: about 0.1-0.3 cm
    over the grid)."""
    path = Path(root) / MANIFEST
    try:
        settings = json.loads(path.read_text()) if path.is_file() else None
    except (OSError, ValueError):
        return None  # nominal_camera_height reports an unreadable manifest
    if not isinstance(settings, dict) or gt_vertical_frame(settings) != "true":
        return None
    return (f"{path}: this synthetic dataset's GT is in the cameras' true vertical frame, not in the one its "
            "INS records give (as RSRD's GT is); every error it reports includes the records' attitude error. "
            "Write it again with 'bevgs synth' (same settings, another directory)")


def nominal_camera_height(root) -> float:
    """The rig's nominal camera height (m) of the dataset at ``root``: its ``synth.json``'s
    ``camera_height`` for a synthetic set, else RSRD's 1.1 m (``REF_PLANE_Y``)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        return REF_PLANE_Y
    try:
        h = json.loads(path.read_text()).get("camera_height", REF_PLANE_Y)
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: unreadable settings manifest ({e})") from e
    return number(h, "camera_height", path, "camera_height_m")

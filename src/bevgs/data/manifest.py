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

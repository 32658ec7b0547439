"""Evaluation with the paper's protocol: one loop over a split (``loop``), the geometry
report (``geometry``), the full model's novel views on top of it (``full``), the files
both write (``report``), the fixed reference set every model file records
(``reference``), and the split with each frame's road tilt given to the model's mount
(``tilt`` chooses: from the lane markings, ``lane``, or the drive's other poses, ``track``;
``mounts`` is what the two share).

May import: bevgs, bevgs.config, bevgs.data, bevgs.device, bevgs.fileio, bevgs.frames, bevgs.losses, bevgs.metrics, bevgs.model
"""

from .full import run_full_eval
from .geometry import run_geometry_eval
from .loop import Predictions, evaluate

__all__ = ["run_full_eval", "run_geometry_eval", "Predictions", "evaluate"]

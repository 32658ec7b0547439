"""Evaluation with the paper's protocol: one loop over a split (``loop``), the geometry
report (``geometry``), the full model's novel views on top of it (``full``), the files
both write (``report``), the fixed reference set every model file records
(``reference``), the scale of a model's spread fitted on its training frames
(``spread``), and each frame fused with its drive's later frames (``later``). The splits with each frame's road plane given to the model's mount are
``bevgs.plane``'s.

May import: bevgs, bevgs.config, bevgs.data, bevgs.device, bevgs.fileio, bevgs.frames, bevgs.losses, bevgs.mapping, bevgs.metrics, bevgs.model, bevgs.plane
"""

from .full import run_full_eval
from .geometry import run_geometry_eval
from .loop import Predictions, evaluate

__all__ = ["run_full_eval", "run_geometry_eval", "Predictions", "evaluate"]

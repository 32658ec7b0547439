"""Evaluation with the paper's protocol: one loop over a split (``loop``), the geometry
report (``geometry``), the full model's novel views on top of it (``full``), the files
both write (``report``), the fixed reference set every model file records
(``reference``), and the split with each frame's lane tilt given to the model (``lane``)."""

from .full import run_full_eval
from .geometry import run_geometry_eval
from .loop import Predictions, evaluate

__all__ = ["run_full_eval", "run_geometry_eval", "Predictions", "evaluate"]

"""Data: the RSRD layout reader, point clouds, GT building, and the synthetic road generator.

May import: bevgs.config, bevgs.figures, bevgs.fileio, bevgs.frames, bevgs.validate
"""

from .rsrd import (Calibration, DatasetError, RSRDDataset, RSRDLayout, load_calibration, load_gt,
                   load_index)

__all__ = ["Calibration", "DatasetError", "RSRDDataset", "RSRDLayout", "load_calibration", "load_gt",
           "load_index"]

"""The paper's metrics: geometry (AAE, RMSE, >5mm, distance-wise AAE) and novel views
(PSNR, SSIM, LPIPS over the splatted region); docs/formulas.md.

May import: nothing
"""

from .geometry import (N_SEGMENTS, SEGMENT_ROWS, GeometryMetrics, UncertaintyCalibration, plane_diagnostics,
                       sample_geometry_errors, segment_slices, spearman_rho)
from .image import LPIPSMetric, NovelViewMetrics, masked_psnr, masked_ssim_metric

__all__ = ["N_SEGMENTS", "SEGMENT_ROWS", "GeometryMetrics", "UncertaintyCalibration", "spearman_rho",
           "plane_diagnostics", "sample_geometry_errors",
           "segment_slices", "LPIPSMetric", "NovelViewMetrics", "masked_psnr", "masked_ssim_metric"]

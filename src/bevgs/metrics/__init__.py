"""The paper's metrics: geometry (AAE, RMSE, >5mm, distance-wise AAE) and novel views
(PSNR, SSIM, LPIPS over the splatted region); docs/formulas.md."""

from .geometry import (N_SEGMENTS, SEGMENT_ROWS, GeometryMetrics, plane_diagnostics, sample_geometry_errors,
                       segment_slices)
from .image import LPIPSMetric, NovelViewMetrics, masked_psnr, masked_ssim_metric

__all__ = ["N_SEGMENTS", "SEGMENT_ROWS", "GeometryMetrics", "plane_diagnostics", "sample_geometry_errors",
           "segment_slices", "LPIPSMetric", "NovelViewMetrics", "masked_psnr", "masked_ssim_metric"]

"""The BEV plane sweep: the road's height measured from other views of it, without learning.

For every cell of a BEV grid and every one of D height hypotheses around a prior surface
(the car plane, or a track plane), the 3D point is projected into the reference (left) view
and into each source view, both are sampled there, and the two are scored by ZNCC over a
window of cells::

    prior [B, nz, nx] cm + offsets [D] cm --bilinear, x fine--> BEV points [B, D, nz f, nx f, 3]
        --R_vert2cam, K--> reference samples [B, C, D, nz f, nx f]
        --(R, T) of each source, its K--> source samples [B, C, D, nz f, nx f]
        --ZNCC over a window of w x w cells (box sums)--> score [B, S, D, nz, nx], valid

What is here, and what each reads:

* ``volume``: ``cost_volume``, the sweep itself. One function of (reference image or
  features, source images or features, relative poses, hypotheses) -> score, apart from
  whatever aggregates it, so the same sweep serves the no-learning baseline and a network.
  ``_reference`` holds its plain, loop-by-cell version; the tests hold the two together
  (values and gradients).
* ``select``: what the no-learning baseline makes of a score volume: sources combined
  where they see a cell (weighted by texture energy), the volume's best plane, and per cell
  winner-take-all, a parabola through the best hypothesis and its neighbours, a confidence
  and an uncertainty in cm.
* ``direct``: the frame's road plane aligned directly (Gauss-Newton on the photometric
  error of the plane-induced warp, every reference pixel that sees the grid), with a
  covariance: far more precise than the score volume's best plane where the texture is
  fine or faint.
* ``scale``: a source that sees the road finer than the reference (the next frame) blurred
  to the reference's scale before ``direct`` compares them.
* ``relief``: the road's shape about that plane, heights on a coarse grid of nodes aligned
  the same way with a smoothness prior.
* ``prefilter``: the high-pass the baseline matches on (vignetting and shading are fixed in
  the image, not on the road).
* ``pose``: the temporal sources' relative pose refined from the images (a rotation
  correction maximising the agreement of the road warped through the prior surface), so
  that INS attitude noise does not turn into height error.
* ``sources``: the views a frame has (``right``, ``prev``, ``next``) as poses relative to
  the reference camera, with the checks that give a clear error on bad input.

The package imports ``bevgs.frames`` (grids, the elevation <-> y convention), torch and
NumPy, and nothing else of bevgs: the prior surface and the hypotheses are inputs, so that
``bevgs.model`` (the car plane, the geometry head's offset bins, the ``SweepRoad`` baseline)
can build on the sweep without an import cycle.

May import: bevgs.frames
"""

from .direct import DirectPlane, align_plane, align_views, grey
from .planes import combine_planes, plane_fit, plane_map, plane_sd_map
from .relief import Relief, align_relief, align_relief_views
from .pose import PoseRefinement, refine_rotation
from .prefilter import DEFAULT_HIGHPASS_SIGMA_PX, highpass
from .select import DEFAULT_TEMPERATURE, PlaneFit, SweepEstimate, combine_sources, fit_plane, select_heights
from .sources import MAX_SOURCE_DISTANCE_M, SOURCES, TEMPORAL, check_same_size, parse_sources, stereo_pose
from .volume import DEFAULT_FINE, DEFAULT_WINDOW, CostVolume, check_window, cost_volume, fine_grid, fine_prior

__all__ = ["align_relief_views", "align_views", "combine_planes", "Relief", "align_relief", "DirectPlane", "align_plane", "grey", "plane_fit", "plane_map", "plane_sd_map", "CostVolume", "cost_volume", "check_window", "fine_grid", "fine_prior", "DEFAULT_FINE", "DEFAULT_WINDOW",
           "SweepEstimate", "combine_sources", "select_heights", "DEFAULT_TEMPERATURE", "PlaneFit", "fit_plane",
           "highpass", "DEFAULT_HIGHPASS_SIGMA_PX", "PoseRefinement",
           "refine_rotation", "SOURCES", "TEMPORAL", "MAX_SOURCE_DISTANCE_M", "parse_sources", "stereo_pose",
           "check_same_size"]

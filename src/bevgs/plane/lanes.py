"""The road's pitch against the car plane, read from lane markings in one image.

Most of a car-plane model's error is each frame's plane: the suspension pitches the body
(and the camera) against the road by a tenth of a degree or two, which the INS records in
the body's attitude although the road did not move (see ``studies/geometry_floor.py``). Where
two or more straight lane markings are in view, the image shows that pitch. Warped to a
bird's-eye view through the car plane, a road whose elevation above the plane grows by
``tilt`` cm per m of distance scales each point's lateral position by 1 + tilt z / (100 h),
h the camera's height over the plane, so the markings splay: their slopes dx/dz grow with
their lateral position x,

    slope_i = yaw + x_i tilt / (100 h).

``lane_pitch`` finds the markings, fits straight lines to them, regresses their slopes on
their positions (weighted by each slope's standard error) and returns the tilt with its
standard error. ``LanePitch.shrunk`` is its posterior mean under a zero-mean Gaussian prior
of spread ``PlaneConfig.pitch_prior_cm_per_m`` (how far the suspension pitches the car plane
off the road; by default that of the synthetic data's ``rest`` pose), with the error the
standard error does not count (``PlaneConfig.se_floor_cm_per_m``) added to it, and
``LanePitch.correction`` the elevation map (cm) to add to a car-plane model's prediction;
``LanePitch.mount`` turns the calibration's mount instead, so that a car-plane model's prior
itself carries the tilt.

The search, step by step (the constants below):

1. the left image (grey) warped through the car plane to a bird's-eye view, 1 cm across
   and 3 cm along, x in [-2.5, 2.5] m, z in [2.2, 8.5] m;
2. in each 6 cm band along z, bright stripes 10-20 cm wide: a box filter against its
   flanks, above 5 robust sigmas, and the centre of each;
3. straight lines through the centres: RANSAC, then least squares trimmed twice at 3
   robust sigmas; a line spans at least 3 m with 20 centres, leaves at most 2 cm of
   residual and lies 40 cm or more from the lines found before it.

It needs the image at about the full crop's resolution (528 x 960 in RSRD's layout): at
half of it the estimates are much noisier. ``studies/lane_pitch.py`` measures it against the
GT's tilt and what it does to a model's AAE; ``bevgs calibrate`` refits the two priors on a
dataset's own frames (``bevgs.plane.fit``).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from scipy.ndimage import maximum_filter1d, uniform_filter1d

from ..config import PlaneConfig
from ..frames import GEOMETRY_GRID, REF_PLANE_Y, Grid
from .car import car_plane_normal, project_points, tilted_mount

#: The bird's-eye view's sample positions (m): across and along the road.
BEV_X = np.arange(-2.5, 2.5, 0.01)
BEV_Z = np.arange(2.2, 8.5, 0.03)
#: View rows per band, and the box filters (samples) of a stripe and of it with its flanks.
BAND_ROWS, STRIPE, FLANK = 2, 11, 51
#: A stripe's response must exceed this many robust sigmas of the band's, and this value.
STRIPE_SIGMAS, STRIPE_MIN_RESPONSE = 5.0, 0.06
#: A line: RANSAC inlier distance (m), shortest span (m), fewest centres, largest residual
#: sd (m), least distance from another line (m, at ``Z_REF``), steepest slope.
INLIER_M, MIN_SPAN_M, MIN_POINTS, MAX_SD_M, MIN_SEPARATION_M, MAX_SLOPE = 0.04, 3.0, 20, 0.02, 0.4, 0.15
#: Where the lines' lateral positions are read (m along z).
Z_REF = 5.0
#: A tilt is used (``LanePitch.usable``) when its standard error is below the first and its
#: size below the second (cm/m): larger ones are false lines more often than pitch.
USABLE_SE_CM_PER_M, USABLE_ABS_CM_PER_M = 0.25, 1.2


@dataclass(frozen=True)
class Line:
    """x = a + b z in the bird's-eye view (m)."""

    a: float
    b: float
    se_b: float  # standard error of the slope b

    @property
    def x_ref(self) -> float:
        return self.a + Z_REF * self.b


@dataclass(frozen=True)
class LanePitch:
    """What the markings of one image say: ``tilt`` (cm/m, the road's elevation above the
    car plane grows by this per m of distance) and its standard error, or None for both
    when fewer than two lines were found."""

    tilt_cm_per_m: float | None
    se_cm_per_m: float | None
    lines: tuple[Line, ...]

    @property
    def found(self) -> bool:
        return self.tilt_cm_per_m is not None

    @property
    def usable(self) -> bool:
        """Found, with a standard error below ``USABLE_SE_CM_PER_M`` and a size below
        ``USABLE_ABS_CM_PER_M``."""
        return (self.found and self.se_cm_per_m < USABLE_SE_CM_PER_M
                and abs(self.tilt_cm_per_m) < USABLE_ABS_CM_PER_M)

    def to_dict(self, plane: PlaneConfig | None = None) -> dict:
        """What was found and given, with the priors of ``plane`` (default: ``PlaneConfig()``)."""
        plane = plane or PlaneConfig()
        return {"tilt_cm_per_m": self.tilt_cm_per_m, "se_cm_per_m": self.se_cm_per_m, "lines": len(self.lines),
                "usable": self.usable, "prior_cm_per_m": plane.pitch_prior_cm_per_m,
                "applied_cm_per_m": self.shrunk(plane) if self.usable else 0.0}

    def shrunk(self, plane: PlaneConfig | None = None) -> float:
        """The tilt's posterior mean under a N(0, prior^2) prior (``plane.pitch_prior_cm_per_m``),
        its error being the standard error and ``plane.se_floor_cm_per_m`` in quadrature: 0 when
        nothing was found."""
        if not self.found:
            return 0.0
        plane = plane or PlaneConfig()
        p2 = plane.pitch_prior_cm_per_m ** 2
        return self.tilt_cm_per_m * p2 / (p2 + self.se_cm_per_m ** 2 + plane.se_floor_cm_per_m ** 2)

    def correction(self, grid: Grid = GEOMETRY_GRID, plane: PlaneConfig | None = None) -> np.ndarray:
        """[nz, nx] cm to add to a car-plane model's elevation map: shrunk tilt x z."""
        z = np.asarray(grid.centres()[1], dtype=np.float64)
        return self.shrunk(plane) * z

    def mount(self, R_l2c: torch.Tensor, plane: PlaneConfig | None = None) -> torch.Tensor:
        """``R_l2c`` [3, 3] turned about the camera's x axis so that the car plane it gives
        rises by the shrunk tilt per m of distance (to 2e-3 cm over the grid at 0.5 cm/m):
        the mount to give a car-plane model, whose prior, anchors and Gaussians then follow."""
        return tilted_mount(R_l2c, self.shrunk(plane))


def birds_eye_grey(image: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor, R_l2c: torch.Tensor,
                   height: float = REF_PLANE_Y) -> np.ndarray:
    """[len(BEV_Z), len(BEV_X)] grey levels of ``image`` [3, H, W] warped through the car plane
    (``height`` below the camera along the car's up axis); NaN where the view leaves the image."""
    n = car_plane_normal(R_l2c[None].float(), R_vert2cam[None].float())[0]
    Z, X = torch.meshgrid(torch.as_tensor(BEV_Z, dtype=torch.float32), torch.as_tensor(BEV_X, dtype=torch.float32),
                          indexing="ij")
    Y = -(height + n[0] * X + n[2] * Z) / n[1]
    uv, _ = project_points(torch.stack([X, Y, Z], -1).reshape(1, -1, 3), K[None].float(), R_vert2cam[None].float())
    grey = image.float().mean(0, keepdim=True)[None]
    H, W = grey.shape[-2:]
    grid = torch.stack([(2 * uv[..., 0] + 1) / W - 1, (2 * uv[..., 1] + 1) / H - 1], -1)
    inside = (grid.abs() <= 1).all(-1)[0]
    out = F.grid_sample(grey, grid[:, None], align_corners=False)[0, 0, 0]
    out[~inside] = float("nan")
    return out.reshape(len(BEV_Z), len(BEV_X)).numpy()


def _band_profile(band: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(profile across the road, where the view saw it) of a band, or None if mostly unseen."""
    if np.isnan(band).mean() > 0.5:
        return None
    with warnings.catch_warnings():  # a column the view leaves in every row: NaN, filled below
        warnings.simplefilter("ignore", RuntimeWarning)
        profile = np.nanmean(band, 0)
    seen = ~np.isnan(profile)
    return np.where(seen, profile, np.nanmedian(profile)), seen


def stripe_points(bev: np.ndarray) -> np.ndarray:
    """[P, 2] (z, x) centres of bright stripes, one per stripe and band of ``BAND_ROWS`` rows."""
    points, half = [], STRIPE // 2 + 1
    dz = BEV_Z[1] - BEV_Z[0]
    for i in range(0, len(BEV_Z) - BAND_ROWS + 1, BAND_ROWS):
        got = _band_profile(bev[i:i + BAND_ROWS])
        if got is None:
            continue
        profile, seen = got
        inner = uniform_filter1d(profile, STRIPE)
        flanks = (uniform_filter1d(profile, FLANK) * FLANK - inner * STRIPE) / (FLANK - STRIPE)
        r = np.where(seen, inner - flanks, 0.0)
        noise = 1.4826 * np.median(np.abs(r[seen] - np.median(r[seen])))
        threshold = max(STRIPE_MIN_RESPONSE, STRIPE_SIGMAS * noise)
        z = BEV_Z[i] + 0.5 * (BAND_ROWS - 1) * dz
        peak = (r > threshold) & (r >= maximum_filter1d(r, 4 * half + 1))
        peak[:FLANK // 2] = peak[len(r) - FLANK // 2:] = False
        at = np.nonzero(peak)[0][:, None] + np.arange(-half, half + 1)  # each peak's window
        w = np.clip(r[at], 0, None)
        points.extend((z, float(x)) for x in (BEV_X[at] * w).sum(1) / w.sum(1))
    return np.array(points, dtype=np.float64).reshape(-1, 2)


def _trimmed_fit(q: np.ndarray) -> tuple[float, float, np.ndarray]:
    """(a, b, the points kept) of x = a + b z, trimmed twice at 3 robust sigmas."""
    for _ in range(2):
        A = np.stack([np.ones(len(q)), q[:, 0]], 1)
        (a, b), *_ = np.linalg.lstsq(A, q[:, 1], rcond=None)
        res = q[:, 1] - A @ (a, b)
        q = q[np.abs(res) < 3 * max(1.4826 * np.median(np.abs(res)), 0.003)]
        if len(q) < 2:
            return float(a), float(b), q
    A = np.stack([np.ones(len(q)), q[:, 0]], 1)
    (a, b), *_ = np.linalg.lstsq(A, q[:, 1], rcond=None)
    return float(a), float(b), q


def _ransac(points: np.ndarray, rng, tries: int) -> np.ndarray | None:
    """The inlier mask of the best line through two of ``points``, or None."""
    best = None
    for _ in range(tries):
        i, j = rng.choice(len(points), 2, replace=False)
        dz = points[j, 0] - points[i, 0]
        if abs(dz) < 1.0:
            continue
        b = (points[j, 1] - points[i, 1]) / dz
        if abs(b) > MAX_SLOPE:
            continue
        inliers = np.abs(points[:, 1] - (points[i, 1] + b * (points[:, 0] - points[i, 0]))) < INLIER_M
        if best is None or inliers.sum() > best.sum():
            best = inliers
    return best


def fit_lines(points: np.ndarray, max_lines: int = 8, tries: int = 300, seed: int = 0) -> list[Line]:
    """Straight lines through ``points`` [P, 2] (z, x), the one with most centres first."""
    rng = np.random.default_rng(seed)
    lines, rest = [], points
    for _ in range(max_lines):
        if len(rest) < 8:
            break
        best = _ransac(rest, rng, tries)
        if best is None or best.sum() < 8:
            break
        q, rest = rest[best], rest[~best]
        if np.ptp(q[:, 0]) < MIN_SPAN_M:
            continue
        a, b, q = _trimmed_fit(q)
        if len(q) < MIN_POINTS or np.ptp(q[:, 0]) < MIN_SPAN_M:
            continue
        sd = float(np.std(q[:, 1] - (a + b * q[:, 0])))
        if sd > MAX_SD_M:
            continue
        line = Line(a, b, max(sd, 0.003) / (np.sqrt(len(q)) * q[:, 0].std()))
        if all(abs(line.x_ref - other.x_ref) > MIN_SEPARATION_M for other in lines):
            lines.append(line)
    return lines


def tilt_from_lines(lines: list[Line], height: float = REF_PLANE_Y) -> tuple[float, float] | None:
    """(tilt, se) in cm/m from slope_i = yaw + x_i tilt / (100 h), weighted least squares;
    None with fewer than two lines."""
    if len(lines) < 2:
        return None
    A = np.stack([np.ones(len(lines)), [ln.x_ref for ln in lines]], 1)
    w = np.array([1.0 / ln.se_b ** 2 for ln in lines])
    cov = np.linalg.inv(A.T @ (w[:, None] * A))
    coef = cov @ A.T @ (w * np.array([ln.b for ln in lines]))
    return float(100 * height * coef[1]), float(100 * height * np.sqrt(cov[1, 1]))


def lane_pitch(image: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor, R_l2c: torch.Tensor,
               height: float = REF_PLANE_Y) -> LanePitch:
    """The road's tilt against the car plane from the lane markings of ``image`` [3, H, W]
    (RGB in [0, 1], K its intrinsics; see the module docstring)."""
    lines = fit_lines(stripe_points(birds_eye_grey(image, K, R_vert2cam, R_l2c, height)))
    got = tilt_from_lines(lines, height)
    return LanePitch(*(got if got else (None, None)), tuple(lines))

"""The road's plane aligned directly: Gauss-Newton on the photometric error of the warp the
plane induces between the reference (left) view and the source views.

The score volume of the sweep (``volume``) samples each BEV cell at a few points and scores
windows of cells; over a whole plane its objective is flat where the road's texture is
fine or faint (``docs/results.md``). Here every pixel of the reference image that sees the
grid counts instead. A plane of the vertical frame,

    elevation (cm) = a + b x + c z       (x, z in m; y = REF_PLANE_Y - elevation / 100, y down)

gives each reference pixel's ray its road point (a ray-plane intersection), which each
source camera (p_src = R p + T) sees at one position. The residual is the source image
sampled there less the reference pixel; the three coefficients minimise its robust (Huber)
sum by Gauss-Newton, coarse to fine over an image pyramid (2x2 means), from a prior plane
(the car plane). The images are grey and high-passed (``prefilter``), so a source's other
exposure and the vignetting do not count.

Its covariance is the Gauss-Newton one, the residuals' variance times the inverse normal
matrix, times ``SD_SCALE`` squared: neighbouring pixels' residuals are not independent
(blur, JPEG, the texture's own scale), so the plain formula is far too confident;
``SD_SCALE`` is measured on a tuning split (see its comment). A frame falls back, and says
why, where too few pixels are seen by a source, the normal matrix is singular or the plane
leaves ``MAX_SHIFT_CM`` of its prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, REF_PLANE_Y

#: Pyramid levels (downsampling factors) of the coarse-to-fine alignment, coarse first.
LEVELS = (4, 2, 1)
#: Gauss-Newton iterations per level at most; a level stops when no coefficient moves by
#: more than ``TOLERANCE`` (cm, cm per m).
ITERATIONS = 8
TOLERANCE = 1e-3
#: Huber threshold in robust sds of the residuals (shadows' edges that move, specular spots).
HUBER = 2.0
#: Fewer reference pixels than this seen by the sources at full resolution: no plane.
MIN_PIXELS = 2000
#: A plane farther than this from its prior (cm, anywhere on the grid) is a failed alignment.
MAX_SHIFT_CM = 15.0
#: Factor of the Gauss-Newton sd that makes it an sd of the plane's error. Measured on the
#: tuning split (``data/tx_tune``, seed 9001, 30 frames, ``right``): the rms of the error's
#: Mahalanobis norm per coefficient under the plain covariance.
SD_SCALE = 20.0


@dataclass
class DirectPlane:
    """The aligned plane of each frame; all float64."""

    coef: torch.Tensor  # [B, 3] (a, b, c): elevation a + b x + c z (cm; x, z in m); the prior's where not found
    cov: torch.Tensor  # [B, 3, 3] its covariance (``SD_SCALE`` applied); inf on the diagonal where not found
    residual_sd: torch.Tensor  # [B] robust sd of the final residuals (high-passed grey levels, 0-1 images)
    pixels: torch.Tensor  # [B] reference pixels used at full resolution
    found: torch.Tensor  # [B] bool
    reasons: list  # [B] None, or why the frame has no plane

    def sd_cm(self, grid=GEOMETRY_GRID) -> torch.Tensor:
        """[B, nz, nx] the plane's sd per cell of ``grid`` (inf where not found)."""
        sd = plane_sd_map(torch.where(self.found[:, None, None], self.cov, 0.0), grid)
        return torch.where(self.found[:, None, None], sd, torch.full_like(sd, float("inf")))


def plane_map(coef: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] a + b x + c z of coef [B, 3] over ``grid``'s cell centres."""
    x, z = (torch.as_tensor(v, dtype=coef.dtype, device=coef.device) for v in grid.centres())
    return coef[:, 0, None, None] + coef[:, 1, None, None] * x + coef[:, 2, None, None] * z


def plane_sd_map(cov: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] the sd per cell of ``grid`` of a plane of covariance cov [B, 3, 3]."""
    x, z = (torch.as_tensor(v, dtype=cov.dtype, device=cov.device) for v in grid.centres())
    J = torch.stack([torch.ones_like(x), x, z], -1)
    return torch.einsum("hwi,bij,hwj->bhw", J, cov, J).clamp_min(0).sqrt()


def grey(image: torch.Tensor) -> torch.Tensor:
    """[B, C, H, W] -> [B, 1, H, W] float64, the channels' mean."""
    return image.double().mean(1, keepdim=True)


def level_intrinsics(K: torch.Tensor, s: int) -> torch.Tensor:
    """K [3, 3] of the image averaged over s x s blocks (pixel centres at integers)."""
    Ks = K.double().clone()
    Ks[0, 0], Ks[0, 1], Ks[1, 1] = K[0, 0] / s, K[0, 1] / s, K[1, 1] / s
    Ks[0, 2] = (K[0, 2] + 0.5) / s - 0.5
    Ks[1, 2] = (K[1, 2] + 0.5) / s - 0.5
    return Ks


def road_points(coef: torch.Tensor, rays_vert: torch.Tensor) -> torch.Tensor:
    """Vertical-frame rays [N, 3] (from the camera) -> their points [N, 3] on the plane
    ``coef`` (a, b, c); rays that meet it behind the camera or not at all give NaN."""
    p0 = REF_PLANE_Y - coef[0] / 100.0
    denom = rays_vert[:, 1] + coef[1] / 100.0 * rays_vert[:, 0] + coef[2] / 100.0 * rays_vert[:, 2]
    t = p0 / denom
    t = torch.where((denom > 1e-9) & (t > 0), t, torch.full_like(t, float("nan")))
    return t[:, None] * rays_vert


def project(points_vert: torch.Tensor, R_vert2cam: torch.Tensor, R: torch.Tensor, T: torch.Tensor,
            K: torch.Tensor) -> torch.Tensor:
    """Vertical-frame points [N, 3] -> pixel positions [N, 2] in the source camera
    (p_src = R (R_vert2cam p) + T, seen through K); NaN behind it."""
    p = points_vert @ (R @ R_vert2cam).T + T
    uvw = p @ K.T
    z = uvw[:, 2:3]
    return torch.where(z > 1e-6, uvw[:, :2] / z, torch.full_like(uvw[:, :2], float("nan")))


def sample(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """[1, 1, H, W] at pixel positions [N, 2] (bilinear, zeros outside) -> [N]."""
    H, W = image.shape[-2:]
    g = torch.stack([uv[:, 0] / (W - 1) * 2 - 1, uv[:, 1] / (H - 1) * 2 - 1], -1).view(1, 1, -1, 2)
    return F.grid_sample(image, g.to(image.dtype), align_corners=True, padding_mode="zeros")[0, 0, 0]


def _pixel_rays(H: int, W: int, K: torch.Tensor, R_vert2cam: torch.Tensor) -> torch.Tensor:
    """[H W, 3] vertical-frame rays of every pixel of an H x W image through K."""
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=K.device),
                          torch.arange(W, dtype=torch.float64, device=K.device), indexing="ij")
    pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W, dtype=torch.float64, device=K.device)], 1)
    return pix @ torch.linalg.inv(K).T @ R_vert2cam  # (R_vert2cam^T r)^T = r^T R_vert2cam


def _in_grid(points: torch.Tensor, grid) -> torch.Tensor:
    return ((points[:, 0] > grid.x_min) & (points[:, 0] < grid.x_max)
            & (points[:, 2] > grid.z_min) & (points[:, 2] < grid.z_max))


class _Level:
    """One pyramid level of one frame: the reference pixels that see the grid and the sources."""

    def __init__(self, reference, sources, K, R_vert2cam, poses, coef, s: int, grid):
        pool = (lambda im: F.avg_pool2d(im, s)) if s > 1 else (lambda im: im)
        ref = pool(reference)
        self.K = level_intrinsics(K, s)
        self.R_vert2cam = R_vert2cam
        rays = _pixel_rays(*ref.shape[-2:], self.K, R_vert2cam)
        roi = _in_grid(road_points(coef, rays), grid)
        roi &= torch.isfinite(rays).all(1)
        self.rays = rays[roi]
        self.values = ref.reshape(-1)[roi]
        self.sources = [pool(im) for im in sources]
        self.poses = poses

    def residuals(self, coef):
        """(residuals [M], Jacobian [M, 3]) over the sources, where each sees the point."""
        res, jac = [], []
        points = road_points(coef, self.rays)
        moved = [road_points(coef + d, self.rays) for d in torch.eye(3, dtype=torch.float64, device=coef.device) * 1e-3]
        half = torch.tensor([[0.5, 0.0], [0.0, 0.5]], dtype=torch.float64, device=coef.device)
        for image, (R, T) in zip(self.sources, self.poses):
            H, W = image.shape[-2:]
            uv = project(points, self.R_vert2cam, R, T, self.K)
            inside = (torch.isfinite(uv).all(1) & (uv[:, 0] > 1) & (uv[:, 0] < W - 2)
                      & (uv[:, 1] > 1) & (uv[:, 1] < H - 2))
            uv = torch.where(inside[:, None], uv, torch.zeros_like(uv))
            grad = torch.stack([sample(image, uv + half[k]) - sample(image, uv - half[k]) for k in range(2)], 1)
            duv = torch.stack([(project(p, self.R_vert2cam, R, T, self.K) - uv) / 1e-3 for p in moved], 2)
            J = (grad[:, :, None] * duv).sum(1)  # [N, 3]
            r = sample(image, uv) - self.values
            keep = inside & torch.isfinite(J).all(1)
            res.append(r[keep])
            jac.append(J[keep])
        return torch.cat(res), torch.cat(jac)


def _step(r: torch.Tensor, J: torch.Tensor, huber: float):
    """(Gauss-Newton step [3], normal matrix [3, 3], robust sd, Huber weights) of one iteration
    (a NaN step where the normal matrix is singular)."""
    sd = 1.4826 * r.abs().median().clamp_min(1e-12)
    w = torch.clamp(huber * sd / r.abs().clamp_min(1e-12), max=1.0)
    N = (J * w[:, None]).T @ J
    g = (J * w[:, None]).T @ r
    step, info = torch.linalg.solve_ex(N, -g)
    return (step if int(info) == 0 else torch.full_like(step, float("nan"))), N, sd, w


def _constrained(N: torch.Tensor, sd: torch.Tensor, grid) -> bool:
    """Whether the Gauss-Newton sd of the plane (``SD_SCALE`` applied) stays under
    ``MAX_SHIFT_CM`` at the grid's corners: residuals that do not move with the plane (no
    parallax, a blank road) leave it unconstrained."""
    inv, info = torch.linalg.inv_ex(N)
    if int(info) != 0 or not bool(torch.isfinite(inv).all()):
        return False
    corners = torch.tensor([[1.0, x, z] for x in (grid.x_min, grid.x_max) for z in (grid.z_min, grid.z_max)],
                           dtype=N.dtype, device=N.device)
    var = (SD_SCALE * float(sd)) ** 2 * torch.einsum("ki,ij,kj->k", corners, inv, corners)
    return bool(torch.isfinite(var).all()) and float(var.clamp_min(0).sqrt().max()) < MAX_SHIFT_CM


def align_plane(reference: torch.Tensor, sources: list, K: torch.Tensor, R_vert2cam: torch.Tensor,
                R: torch.Tensor, T: torch.Tensor, present: torch.Tensor, prior: torch.Tensor,
                levels=LEVELS, iterations: int = ITERATIONS, huber: float = HUBER, grid=GEOMETRY_GRID) -> DirectPlane:
    """The plane of each frame (see the module docstring). ``reference`` [B, C, H, W] and
    ``sources`` (S of them, each [B, C, H, W]): the images as matched (high-passed); K,
    R_vert2cam [B, 3, 3] the reference camera's (the sources share K); R [B, S, 3, 3], T
    [B, S, 3] each source's pose (p_src = R p + T); ``present`` [B, S] bool, the sources each
    frame has; ``prior`` [B, 3] the plane to start from (a, b, c)."""
    B = reference.shape[0]
    coefs, covs, sds, pixels, found, reasons = [], [], [], [], [], []
    for i in range(B):
        use = [s for s in range(len(sources)) if bool(present[i, s])]
        out = _align_one(grey(reference[i:i + 1]), [grey(sources[s][i:i + 1]) for s in use], K[i].double(),
                         R_vert2cam[i].double(), [(R[i, s].double(), T[i, s].double()) for s in use],
                         prior[i].double(), levels, iterations, huber, grid) if use else \
            (None, None, 0.0, 0, "no source view")
        coef, cov, sd, n, reason = out
        ok = reason is None
        coefs.append(coef if ok else prior[i].double())
        covs.append(cov if ok else torch.diag(torch.full((3,), float("inf"), dtype=torch.float64)))
        sds.append(float(sd))
        pixels.append(int(n))
        found.append(ok)
        reasons.append(reason)
    dev = reference.device
    return DirectPlane(torch.stack(coefs).to(dev), torch.stack(covs).to(dev),
                       torch.tensor(sds, dtype=torch.float64, device=dev), torch.tensor(pixels, device=dev),
                       torch.tensor(found, device=dev), reasons)


def _align_one(reference, sources, K, R_vert2cam, poses, prior, levels, iterations, huber, grid):
    """(coef, cov, residual sd, pixels, None) of one frame, or (.., reason) where it fails."""
    coef = prior.clone()
    N = sd = None
    n = 0
    for s in levels:
        level = _Level(reference, sources, K, R_vert2cam, poses, coef, s, grid)
        for _ in range(iterations):
            r, J = level.residuals(coef)
            n = r.numel()
            if n < max(MIN_PIXELS // (s * s), 10):
                return None, None, 0.0, n * s * s, (f"the source views see {n * s * s} pixels of the grid at full "
                                                    f"resolution (fewer than {MIN_PIXELS})")
            step, N, sd, _ = _step(r, J, huber)
            if not _constrained(N, sd, grid):
                return None, None, 0.0, n, ("the views do not constrain the plane (no parallax, or no texture to "
                                            "align)")
            coef = coef + step
            if float(step.abs().max()) < TOLERANCE:
                break
    shift = _max_shift(coef - prior, grid)
    if shift > MAX_SHIFT_CM:
        return None, None, 0.0, n, f"the aligned plane is {shift:.1f} cm from its prior (more than {MAX_SHIFT_CM:g})"
    cov = (SD_SCALE ** 2) * float(sd) ** 2 * torch.linalg.inv(N)
    return coef, cov, float(sd), n, None


def _max_shift(delta: torch.Tensor, grid) -> float:
    """Largest |a + b x + c z| of ``delta`` over the grid's corners (cm)."""
    return max(abs(float(delta[0] + delta[1] * x + delta[2] * z))
               for x in (grid.x_min, grid.x_max) for z in (grid.z_min, grid.z_max))

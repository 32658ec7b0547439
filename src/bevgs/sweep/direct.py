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
``SD_SCALE`` is chosen on a tuning split (see its comment). A frame falls back, and says
why, where too few pixels are seen by a source, the views do not constrain the plane (no
parallax, no texture) or the plane leaves ``MAX_SHIFT_CM`` of its prior. For a temporal
source the camera's height, heading and lateral position relative to its pose are aligned
with the plane (``free_pose``), each held to what the INS records can be off by
(``free_pose.POSE_PRIOR_SD``), on a wider stretch of road than the grid (``free_pose.pose_roi``), and
``align_views`` aligns each source alone and combines the planes. A
source that sees the road finer than the reference (the next frame, nearer) is blurred to the
reference's scale first (``SCALE_MATCH_CHOICES``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, REF_PLANE_Y, backproject, scale_intrinsics
from .free_pose import POSE_PARAMETERS, heading_turn, pose_prior, pose_roi
from .planes import combine_planes, plane_sd_map
from .scale import SCALE_MATCH_CHOICES, SCALE_MATCH_PROBE, SCALE_MATCH_TOLERANCE, Blurs, footprint_ratio, scale_blurs

#: Pyramid levels (downsampling factors) of the coarse-to-fine alignment, coarse first. The
#: full resolution adds nothing measurable on the tuning split (0.585 against 0.590 cm AAE of
#: the plane, 30 frames) at four times the pixels.
LEVELS = (4, 2)
#: Gauss-Newton iterations per level at most; a level stops when no coefficient moves by
#: more than ``TOLERANCE`` (cm, cm per m).
ITERATIONS = 8
TOLERANCE = 5e-3
#: Huber threshold in robust sds of the residuals (shadows' edges that move, specular spots).
HUBER = 2.0
#: Factor of a temporal source's plane sd beyond ``SD_SCALE``: on the tuning split the rms of
#: the error's Mahalanobis norm per coefficient is 31 for ``prev`` and ``next`` (their height
#: aligned) against 19.6 for ``right``: what is left of the INS's errors is not in the
#: covariance. Measured with the pose free; with it held (``free_pose.POSE_PRIOR_SD``) 1.6 still suits the
#: temporal views alone on the tuning split (2.2: ``prev`` 1.049 cm, ``next`` 0.652, against
#: 1.010 / 0.606), while ``right,prev,next`` would take more (0.3686 / 0.3634 / 0.3625 cm at
#: 1.6 / 2.2 / 3.0).
TEMPORAL_SD_FACTOR = 1.6
#: The factor instead where the frame's stereo partner measured its plane too: the temporal
#: plane's leftover pose error, small against the mono plane's, is large against the stereo
#: one's. On the tuning split, with the pose aligned on ``free_pose.pose_roi``: ``right,prev`` 0.373 /
#: 0.368 / 0.365 cm and ``right,prev,next`` 0.366 / 0.362 / 0.359 at 1.6 / 2.2 / 3.0, while a
#: temporal view alone takes 1.6 (``prev`` 0.635 / 0.633 / 0.637 / 0.663 / 0.731 at 1.0 / 1.3 /
#: 1.6 / 2.2 / 3.0; ``next`` 0.511 / 0.509 / 0.513 / 0.530 / 0.570).
TEMPORAL_SD_FACTOR_BESIDE_STEREO = 3.0
#: Fewer reference pixels than this seen by the sources at full resolution: no plane.
MIN_PIXELS = 2000
#: A plane farther than this from its prior (cm, anywhere on the grid) is a failed alignment.
MAX_SHIFT_CM = 15.0
#: Factor of the Gauss-Newton sd that makes it an sd of the plane's error, chosen on the
#: tuning split (``data/tx_tune``, seed 9001, 30 frames, ``right``, ``LEVELS``): the factor
#: whose covariance, weighed against the shipped model's plane (``model.sweep_plane``), gives
#: the smallest plane error (0.295 cm mean over the grid, against 0.322 at 20 and 0.398 for
#: the direct plane alone). The rms of the error's Mahalanobis norm per coefficient there
#: would ask for 19.6: the sd is optimistic by 19.6 / 12 = 1.6 there.
SD_SCALE = 12.0


@dataclass
class DirectPlane:
    """The aligned plane of each frame; all float64."""

    coef: torch.Tensor  # [B, 3] (a, b, c): elevation a + b x + c z (cm; x, z in m); the prior's where not found
    cov: torch.Tensor  # [B, 3, 3] its covariance (``SD_SCALE`` applied); inf on the diagonal where not found
    residual_sd: torch.Tensor  # [B] robust sd of the final residuals (high-passed grey levels, 0-1 images)
    pixels: torch.Tensor  # [B] reference pixels used, counted at the resolution of the images given
    found: torch.Tensor  # [B] bool
    reasons: list  # [B] None, or why the frame has no plane
    pose: torch.Tensor  # [B, S, 3] each free source's height (cm), heading (mrad), lateral (cm) corrections; NaN elsewhere

    def sd_cm(self, grid=GEOMETRY_GRID) -> torch.Tensor:
        """[B, nz, nx] the plane's sd per cell of ``grid`` (inf where not found)."""
        sd = plane_sd_map(torch.where(self.found[:, None, None], self.cov, 0.0), grid)
        return torch.where(self.found[:, None, None], sd, torch.full_like(sd, float("inf")))


def grey(image: torch.Tensor) -> torch.Tensor:
    """[B, C, H, W] -> [B, 1, H, W] float64, the channels' mean."""
    return image.mean(1, keepdim=True).double()


def level_intrinsics(K: torch.Tensor, s: int) -> torch.Tensor:
    """K [3, 3] of the image averaged over s x s blocks: ``frames.scale_intrinsics`` by 1 / s."""
    return torch.as_tensor(scale_intrinsics(K.detach().cpu().numpy(), 1.0 / s), dtype=torch.float64, device=K.device)


def road_points(coef: torch.Tensor, rays_vert: torch.Tensor) -> torch.Tensor:
    """Vertical-frame rays [N, 3] (from the camera) -> their points [N, 3] on the plane
    ``coef`` (a, b, c); rays that meet it behind the camera or not at all give NaN."""
    p0 = REF_PLANE_Y - coef[0] / 100.0
    denom = rays_vert[:, 1] + coef[1] / 100.0 * rays_vert[:, 0] + coef[2] / 100.0 * rays_vert[:, 2]
    t = p0 / denom
    t = torch.where((denom > 1e-9) & (t > 0), t, torch.full_like(t, float("nan")))
    return t[:, None] * rays_vert


def sample(image: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """[1, C, H, W] at pixel positions [N, 2] (bilinear, zeros outside) -> [C, N]."""
    H, W = image.shape[-2:]
    g = torch.stack([uv[:, 0] / (W - 1) * 2 - 1, uv[:, 1] / (H - 1) * 2 - 1], -1).view(1, 1, -1, 2)
    return F.grid_sample(image, g.to(image.dtype), align_corners=True, padding_mode="zeros")[0, :, 0]


def _rays_at(uv: torch.Tensor, K: torch.Tensor, R_vert2cam: torch.Tensor) -> torch.Tensor:
    """[N, 3] vertical-frame rays of pixel positions uv [N, 2] through K."""
    rays = backproject(K.detach().cpu().numpy(), uv.detach().cpu().numpy())
    return torch.as_tensor(rays, dtype=torch.float64, device=K.device) @ R_vert2cam


def choose_scale_match(rho, reference, source: Blurs, uv, seen, choices=SCALE_MATCH_CHOICES) -> float:
    """The k of ``choices`` whose blurs of the source at uv [N, 2] (where ``seen``) correlate
    best with the reference pixels [N]; 0 where too few pixels are seen."""
    if int(seen.sum()) < 100:
        return 0.0
    best, best_corr = 0.0, -2.0
    for k in choices:
        b = _sample_levels([(pick, source[j]) for j, pick in _level_masks(scale_blurs(rho[seen], k))],
                           uv[seen])[0]
        corr = float(torch.corrcoef(torch.stack([reference[seen], b]))[0, 1])
        if corr > best_corr:
            best, best_corr = k, corr
    return best


def _in_grid(points: torch.Tensor, grid) -> torch.Tensor:
    return ((points[:, 0] > grid.x_min) & (points[:, 0] < grid.x_max)
            & (points[:, 2] > grid.z_min) & (points[:, 2] < grid.z_max))


class PixelLevel:
    """One pyramid level of one frame: the reference pixels that see the grid, and per source
    the image with its gradients and the pixels' rays in that camera."""

    def __init__(self, reference, sources, K, R_vert2cam, poses, coef, s: int, grid, free=None,
                 scale_match=None, theta=None):
        """``coef``: the plane the pixels and each view's footprints are found on; ``theta``
        (default: ``coef`` and no corrections) the plane and each free view's corrections as
        ``view_terms`` takes them, at which each view's scale matching is chosen.
        ``scale_match``: the k of each source's scale matching (see ``SCALE_MATCH_CHOICES``),
        one for all, or None to choose it per source from the images; ``scale_matches`` holds
        what each took."""
        pool = (lambda im: F.avg_pool2d(im, s)) if s > 1 else (lambda im: im)
        ref = pool(reference)
        self.scale = s
        self.K = level_intrinsics(K, s)
        self.R_vert2cam = R_vert2cam
        H, W = ref.shape[-2:]
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64, device=K.device),
                              torch.arange(W, dtype=torch.float64, device=K.device), indexing="ij")
        uv = torch.stack([u.reshape(-1), v.reshape(-1)], 1)
        rays = _rays_at(uv, self.K, R_vert2cam)
        roi = _in_grid(road_points(coef, rays), grid) & torch.isfinite(rays).all(1)
        self.rays = rays[roi]  # vertical frame
        self._uv = uv[roi]
        self.values = ref.reshape(-1)[roi]
        self.views, self.scale_matches = [], []
        free = [False] * len(sources) if free is None else list(free)
        self.n_free = POSE_PARAMETERS * sum(free)
        up = torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64, device=K.device)
        side = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64, device=K.device)
        if theta is None:
            theta = torch.cat([coef, coef.new_zeros(self.n_free)])
        t = None  # each pixel's road point at theta, found once a view's scale matching is chosen
        j = 3
        for image, (R, T), f in zip(sources, poses, free):
            M = self.K @ R @ R_vert2cam  # vertical frame -> the source's pixels (homogeneous)
            c = self.K @ T
            src = Blurs(pool(image))
            e, col = (M @ up / 100.0, M @ side / 100.0), j if f else None
            fixed = self.rays @ M.T if col is None else None  # a fixed view's t-independent part, once
            k, src_level = 0.0, torch.zeros(self.rays.shape[0], dtype=torch.long, device=K.device)
            if scale_match != 0 and self._finer(coef, M, c, every=SCALE_MATCH_PROBE):
                rho = self._footprints(coef, M, c)
                k = scale_match
                if k is None:
                    t = _ray_depth(theta[:3], self.rays)[0] if t is None else t
                    A, _, cc = self._camera(M, c, e, col, theta, fixed)
                    seen, uv_src, _ = _projected(t, A, cc, src.image.shape[-2:])
                    k = choose_scale_match(rho, self.values, src, uv_src, seen)
                src_level = scale_blurs(rho, k)
            stacks = [(pick, _with_gradients(src[level])) for level, pick in _level_masks(src_level)]
            # a free source's camera may sit v cm higher, be turned by psi about the vertical (its
            # heading) and sit u cm further right than its pose says
            self.views.append((stacks, M, c, e, col, src.image.shape[-2:], fixed))
            self.scale_matches.append(float(k))
            j += POSE_PARAMETERS * int(f)

    def _footprints(self, coef, M, c, every: int = 1) -> torch.Tensor:
        """[N / every] ``footprint_ratio`` of every ``every``-th pixel."""
        rays, uv = self.rays[::every], self._uv[::every]
        near = [_rays_at(uv + torch.tensor(d, dtype=uv.dtype, device=uv.device), self.K, self.R_vert2cam)
                for d in ((1.0, 0.0), (0.0, 1.0))]
        return footprint_ratio(*(road_points(coef, r) for r in (rays, *near)), M, c)

    def _finer(self, coef, M, c, every: int) -> bool:
        """Whether the source is finer than the reference (rho below 1 by more than
        ``SCALE_MATCH_TOLERANCE``) anywhere among every ``every``-th pixel."""
        rho = self._footprints(coef, M, c, every)
        return bool(rho.numel()) and float(torch.nan_to_num(1.0 - rho, nan=0.0).max()) >= SCALE_MATCH_TOLERANCE

    def _camera(self, M, c, e, col, theta, fixed=None):
        """(A [N, 3], d A / d heading or None, c [3]) of one view: its homogeneous pixels of
        the point t ray are t A + c, with a free view's corrections in ``theta`` applied
        (``fixed``: A of a view with none, if known)."""
        if col is None:
            return (self.rays @ M.T if fixed is None else fixed), None, c
        Ry, dRy = heading_turn(theta[col + 1] / 1000.0)
        return self.rays @ (M @ Ry).T, self.rays @ (M @ dRy).T / 1000.0, c - theta[col] * e[0] - theta[col + 2] * e[1]

    def view_terms(self, t: torch.Tensor, theta: torch.Tensor):
        """Per source view, at each pixel's road point ``t`` times its ray (t [N]; NaN: none):
        (seen [N] bool, residual [N], d residual / d t [N], d residual / d (height, heading,
        lateral) [N, 3] of a free view or None, its first column in ``theta``). ``theta`` holds each free
        view's corrections after the plane's three coefficients (see ``residuals``)."""
        out = []
        for stacks, M, c, e, col, (H, W), fixed in self.views:
            A, dA, c = self._camera(M, c, e, col, theta, fixed)
            seen, uv, uvw = _projected(t, A, c, (H, W))
            w = uvw[:, 2]
            w2 = (w ** 2)[:, None]
            val = _sample_levels(stacks, uv)  # [3, N]: the image and its x, y gradients

            def through(duv):  # d residual / d (something) from d uv / d (it) [N, 2]
                return val[1] * duv[:, 0] + val[2] * duv[:, 1]

            dr_dt = through((A[:, :2] * c[2] - c[:2] * A[:, 2:3]) / w2)
            pose = None
            if col is not None:
                duv_dv, duv_du = (-(d[:2] * w[:, None] - uvw[:, :2] * d[2]) / w2 for d in e)  # c = K T - v e - u e'
                duv_dpsi = t[:, None] * (dA[:, :2] * w[:, None] - uvw[:, :2] * dA[:, 2:3]) / w2
                pose = torch.stack([through(duv_dv), through(duv_dpsi), through(duv_du)], 1)
            out.append((seen, val[0] - self.values, dr_dt, pose, col))
        return out

    def residuals(self, theta):
        """(residuals [M], Jacobian [M, 3 + 3 per free source]) over the sources, where each sees
        the point; theta = (a, b, c, then each free source's height (cm), heading (mrad), lateral (cm)
        corrections). The Jacobian is analytic, held to central differences of the residuals
        by the tests."""
        t, dt = _ray_depth(theta[:3], self.rays)
        res, jac = [], []
        for seen, r, dr_dt, pose, col in self.view_terms(t, theta):
            plane = dr_dt[:, None] * dt
            if self.n_free:
                J = torch.zeros(t.shape[0], 3 + self.n_free, dtype=t.dtype, device=t.device)
                J[:, :3] = plane
                if pose is not None:
                    J[:, col:col + POSE_PARAMETERS] = pose
            else:
                J = plane
            keep = seen & torch.isfinite(J).all(1)
            res.append(r[keep])
            jac.append(J[keep])
        return torch.cat(res), torch.cat(jac)


def _projected(t: torch.Tensor, A: torch.Tensor, c: torch.Tensor, shape):
    """(seen [N] bool, uv [N, 2] (zeros where not seen), uvw [N, 3]) of the points t A + c
    (homogeneous pixels) in an image of ``shape`` (H, W), a pixel's margin kept for the
    gradients."""
    H, W = shape
    uvw = t[:, None] * A + c
    w = uvw[:, 2]
    uv = uvw[:, :2] / w[:, None]
    seen = (torch.isfinite(uv).all(1) & (w > 1e-6) & (uv[:, 0] > 1) & (uv[:, 0] < W - 2)
            & (uv[:, 1] > 1) & (uv[:, 1] < H - 2))
    return seen, torch.where(seen[:, None], uv, torch.zeros_like(uv)), uvw


def _level_masks(levels: torch.Tensor) -> list:
    """[(level, pixels [N] bool)] of each blur level among ``levels`` [N]."""
    return [(j, levels == j) for j in levels.unique().tolist()]


def _sample_levels(stacks: list, uv: torch.Tensor) -> torch.Tensor:
    """[C, N]: each pixel's image (and gradients) sampled from the blur level it takes
    (stacks: (pixels [N] bool, [1, C, H, W]) per level)."""
    if len(stacks) == 1:
        return sample(stacks[0][1], uv)
    val = uv.new_zeros(stacks[0][1].shape[1], uv.shape[0])
    for pick, stack in stacks:
        val[:, pick] = sample(stack, uv[pick])
    return val


def _ray_depth(coef: torch.Tensor, rays_vert: torch.Tensor):
    """(t [N], dt/dcoef [N, 3]) of ``road_points``: the point is t times the ray."""
    p0 = REF_PLANE_Y - coef[0] / 100.0
    den = rays_vert[:, 1] + coef[1] / 100.0 * rays_vert[:, 0] + coef[2] / 100.0 * rays_vert[:, 2]
    t = p0 / den
    dt = torch.stack([-1.0 / (100.0 * den), -t * rays_vert[:, 0] / (100.0 * den), -t * rays_vert[:, 2] / (100.0 * den)],
                     1)
    bad = ~((den > 1e-9) & (t > 0))
    return torch.where(bad, torch.full_like(t, float("nan")), t), dt


def _with_gradients(image: torch.Tensor) -> torch.Tensor:
    """[1, 1, H, W] -> [1, 3, H, W]: the image and its central differences along x and y."""
    gx = torch.zeros_like(image)
    gy = torch.zeros_like(image)
    gx[..., 1:-1] = 0.5 * (image[..., 2:] - image[..., :-2])
    gy[..., 1:-1, :] = 0.5 * (image[..., 2:, :] - image[..., :-2, :])
    return torch.cat([image, gx, gy], 1)


def _step(r: torch.Tensor, J: torch.Tensor, huber: float, theta: torch.Tensor | None = None):
    """(Gauss-Newton step [P], normal matrix [P, P], robust sd, Huber weights) of one iteration
    (a NaN step where the normal matrix is singular), P = 3 + the free views' corrections; with
    ``theta`` (the parameters now) those corrections are held towards 0 by their prior
    (``pose_prior``) in the residuals' units."""
    sd = 1.4826 * r.abs().median().clamp_min(1e-12)
    w = torch.clamp(huber * sd / r.abs().clamp_min(1e-12), max=1.0)
    N = (J * w[:, None]).T @ J
    g = (J * w[:, None]).T @ r
    if theta is not None and theta.numel() > 3:
        prior = (SD_SCALE * sd) ** 2 * pose_prior(theta.numel() - 3).to(N)
        N = N + torch.diag(prior)
        g = g + prior * theta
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
    var = (SD_SCALE * float(sd)) ** 2 * torch.einsum("ki,ij,kj->k", corners, inv[:3, :3], corners)
    return bool(torch.isfinite(var).all()) and float(var.clamp_min(0).sqrt().max()) < MAX_SHIFT_CM


def align_plane(reference: torch.Tensor, sources: list, K: torch.Tensor, R_vert2cam: torch.Tensor,
                R: torch.Tensor, T: torch.Tensor, present: torch.Tensor, prior: torch.Tensor,
                levels=LEVELS, iterations: int = ITERATIONS, huber: float = HUBER, grid=GEOMETRY_GRID,
                free_pose=None) -> DirectPlane:
    """The plane of each frame (see the module docstring). ``reference`` [B, C, H, W] and
    ``sources`` (S of them, each [B, C, H, W]): the images as matched (high-passed); K,
    R_vert2cam [B, 3, 3] the reference camera's (the sources share K); R [B, S, 3, 3], T
    [B, S, 3] each source's pose (p_src = R p + T); ``present`` [B, S] bool, the sources each
    frame has; ``prior`` [B, 3] the plane to start from (a, b, c). ``free_pose`` (S bools,
    default none): the sources whose camera height, heading and lateral position are aligned
    too, each held by its prior (a temporal source's INS record drifts by millimetres and
    hundredths of a degree of heading between frames, which would move the plane by
    centimetres);
    ``DirectPlane.pose`` holds what was found."""
    B, S = reference.shape[0], len(sources)
    free = [False] * S if free_pose is None else [bool(f) for f in free_pose]
    coefs, covs, sds, pixels, found, reasons, verticals = [], [], [], [], [], [], []
    for i in range(B):
        use = [s for s in range(S) if bool(present[i, s])]
        args = (grey(reference[i:i + 1]), [grey(sources[s][i:i + 1]) for s in use], K[i].double(),
                R_vert2cam[i].double(), [(R[i, s].double(), T[i, s].double()) for s in use], prior[i].double(),
                levels, iterations, huber, grid, [free[s] for s in use])
        out = _align_one(*args) if use else (None, None, 0.0, 0, None, "no source view")
        if out[-1] is not None and use and any(free[s] for s in use):
            out = _align_one(*args, held=False)  # held by its prior the pose failed: free, as a second try
        coef, cov, sd, n, vert, reason = out
        ok = reason is None
        coefs.append(coef if ok else prior[i].double())
        covs.append(cov if ok else torch.diag(torch.full((3,), float("inf"), dtype=torch.float64)))
        sds.append(float(sd))
        pixels.append(int(n))
        found.append(ok)
        reasons.append(reason)
        v = torch.full((S, POSE_PARAMETERS), float("nan"), dtype=torch.float64)
        if ok:
            for k, s in enumerate([s for s in use if free[s]]):
                v[s] = vert[POSE_PARAMETERS * k:POSE_PARAMETERS * (k + 1)]
        verticals.append(v)
    dev = reference.device
    return DirectPlane(torch.stack(coefs).to(dev), torch.stack(covs).to(dev),
                       torch.tensor(sds, dtype=torch.float64, device=dev), torch.tensor(pixels, device=dev),
                       torch.tensor(found, device=dev), reasons, torch.stack(verticals).to(dev))


def align_views(reference: torch.Tensor, sources: list, K: torch.Tensor, R_vert2cam: torch.Tensor,
                R: torch.Tensor, T: torch.Tensor, present: torch.Tensor, prior: torch.Tensor, temporal,
                **options) -> DirectPlane:
    """``align_plane`` over each source alone (each ``temporal`` one with its pose freed and its
    covariance times ``TEMPORAL_SD_FACTOR`` squared, ``TEMPORAL_SD_FACTOR_BESIDE_STEREO`` in a
    frame whose stereo view found its plane), the planes combined by their inverse
    covariances (``combine_planes``): a temporal view's leftover pose error then weighs only
    as much as its covariance says, where aligning the views jointly lets the view with the
    most parallax decide. One source: ``align_plane`` itself (with the factor)."""
    fits = [align_plane(reference, [sources[s]], K, R_vert2cam, R[:, s:s + 1], T[:, s:s + 1], present[:, s:s + 1],
                        prior, free_pose=[bool(temporal[s])], **options) for s in range(len(sources))]
    stereo = torch.zeros_like(fits[0].found)  # [B]: frames a stereo view found its plane in
    for f, t in zip(fits, temporal):
        if not t:
            stereo = stereo | f.found
    factor = torch.where(stereo, TEMPORAL_SD_FACTOR_BESIDE_STEREO, TEMPORAL_SD_FACTOR).double().view(-1, 1, 1)
    covs = torch.stack([f.cov * (factor ** 2 if t else 1.0) for f, t in zip(fits, temporal)], 1)
    coef, cov = combine_planes(torch.stack([f.coef for f in fits], 1), covs)
    found = torch.stack([f.found for f in fits], 1).any(1)
    coef = torch.where(found[:, None], coef, prior.double())
    reasons = []
    for i in range(reference.shape[0]):
        failed = [f.reasons[i] for f in fits if f.reasons[i] is not None]
        reasons.append(None if bool(found[i]) else "; ".join(dict.fromkeys(failed)))
    return DirectPlane(coef, cov, torch.stack([f.residual_sd for f in fits], 1).max(1).values,
                       torch.stack([f.pixels for f in fits], 1).sum(1), found, reasons,
                       torch.cat([f.pose for f in fits], 1))


def _align_one(reference, sources, K, R_vert2cam, poses, prior, levels, iterations, huber, grid, free=None,
               held: bool = True):
    """(coef, cov, residual sd, pixels at full resolution, pose corrections, None) of one
    frame, or (.., reason) where it fails. A coarse level that cannot constrain the plane is
    passed over; the last level must. ``held``: the free views' corrections held by their
    prior (``free_pose.pose_prior``); else free. With free views the pixels are those of ``pose_roi``;
    the checks stay on ``grid``."""
    n_free = POSE_PARAMETERS * sum(free) if free is not None else 0
    theta = torch.cat([prior.clone(), prior.new_zeros(n_free)])
    roi = pose_roi(grid) if n_free else grid
    for k, s in enumerate(levels):
        last = k == len(levels) - 1
        level = PixelLevel(reference, sources, K, R_vert2cam, poses, theta[:3], s, roi, free, theta=theta)
        start = theta
        for _ in range(iterations):
            r, J = level.residuals(theta)
            n = r.numel() * s * s
            if n < MIN_PIXELS:
                if not last:
                    break
                return None, None, 0.0, n, None, (f"the source views see {n} pixels of the grid at full resolution "
                                                  f"(fewer than {MIN_PIXELS})")
            step, N, sd, _ = _step(r, J, huber, theta if held else None)
            if not _constrained(N, sd, grid):
                if not last:
                    theta = start
                    break
                return None, None, 0.0, n, None, ("the views do not constrain the plane (no parallax, or no texture "
                                                  "to align)")
            theta = theta + step
            if float(step.abs().max()) < TOLERANCE:
                break
    r, J = level.residuals(theta)  # the covariance at the solution
    _, N, sd, _ = _step(r, J, huber, theta if held else None)
    shift = _max_shift(theta[:3] - prior, grid)
    if shift > MAX_SHIFT_CM:
        return None, None, 0.0, n, None, (f"the aligned plane is {shift:.1f} cm from its prior (more than "
                                          f"{MAX_SHIFT_CM:g})")
    cov = (SD_SCALE ** 2) * float(sd) ** 2 * torch.linalg.inv(N)[:3, :3]  # the plane's, the offsets marginalised
    return theta[:3], cov, float(sd), n, theta[3:], None


def _max_shift(delta: torch.Tensor, grid) -> float:
    """Largest |a + b x + c z| of ``delta`` over the grid's corners (cm)."""
    return max(abs(float(delta[0] + delta[1] * x + delta[2] * z))
               for x in (grid.x_min, grid.x_max) for z in (grid.z_min, grid.z_max))

"""Projection of 3D Gaussians to the image: covariance, EWA splatting, SH colour.

Plain PyTorch, differentiable by autograd, shared by every CPU backend (the
``torch`` reference and the numba ``cpu`` one differ only in how they composite
the projected 2D Gaussians into pixels). The conventions are gsplat's, so the
backends are interchangeable with ``gsplat.rasterization``:

* quaternions are wxyz and need not be normalised; scales are standard deviations (m);
* ``viewmats`` are world-to-camera; camera frame x right, y down, z forward;
* a pixel's centre is at (j + 0.5, i + 0.5) in the frame of ``K``;
* the 2D covariance is blurred by ``eps2d`` (0.3 px^2);
* the Jacobian is evaluated at the mean clamped to 1.3x the field of view, so
  Gaussians far outside the image do not explode;
* a Gaussian is culled (``radii == 0``) when its depth is outside (near, far), its
  opacity is below 1/255, or its 3-sigma box misses the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

#: A Gaussian whose alpha at a pixel is below this is skipped there (3DGS / gsplat).
ALPHA_THRESHOLD = 1.0 / 255.0
#: Compositing stops before the Gaussian that would bring transmittance to this or below.
T_THRESHOLD = 1e-4
#: Alpha is clamped to this so that transmittance never reaches zero.
ALPHA_MAX = 0.999
#: Box half-size in standard deviations for Gaussians of opacity ~1.
EXTEND = 3.33
#: Largest box half-size (px) kept, far beyond any image.
MAX_RADIUS = 2.0**24

#: The Jacobian is evaluated at the mean clamped to (1 + this) x the half field of view.
FOV_MARGIN = 0.3

# Real spherical-harmonics basis constants, degrees 0..3 (the 3DGS ordering).
SH_C0 = 0.28209479177387814
SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
       0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
       -0.4570457994644658, 1.445305721320277, -0.5900435899266435)
MAX_SH_DEGREE = 3


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Rotation matrices [..., 3, 3] of quaternions [..., 4] (wxyz, normalised here)."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    R = torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1)
    return R.reshape(q.shape[:-1] + (3, 3))


def covariance_3d(quats: Tensor, scales: Tensor) -> Tensor:
    """World covariance Sigma = R S S^T R^T [..., 3, 3] from quats [..., 4], scales [..., 3]."""
    M = quat_to_rotmat(quats) * scales[..., None, :]  # R S
    return M @ M.transpose(-1, -2)


def world_to_camera(means: Tensor, covars: Tensor, viewmats: Tensor) -> tuple[Tensor, Tensor]:
    """Means [I, N, 3] and covariances [I, N, 3, 3] into the cameras viewmats [I, 4, 4]."""
    R = viewmats[:, None, :3, :3]  # [I, 1, 3, 3]
    t = viewmats[:, None, :3, 3]  # [I, 1, 3]
    means_c = (R @ means[..., None])[..., 0] + t
    covars_c = R @ covars @ R.transpose(-1, -2)
    return means_c, covars_c


def perspective_projection(means_c: Tensor, covars_c: Tensor, Ks: Tensor, width: int,
                           height: int) -> tuple[Tensor, Tensor]:
    """EWA projection: means2d [I, N, 2] (px) and Sigma' = J Sigma J^T [I, N, 2, 2].

    ``Ks`` [I, 3, 3]. J is the Jacobian of the pinhole projection at the mean, with the
    mean's x/z and y/z clamped to 1.3x the half field of view (as gsplat does).
    """
    fx, fy = Ks[:, None, 0, 0], Ks[:, None, 1, 1]  # [I, 1]
    cx, cy = Ks[:, None, 0, 2], Ks[:, None, 1, 2]
    tx, ty, tz = means_c.unbind(-1)  # [I, N]
    lim_x_pos = (width - cx) / fx + FOV_MARGIN * (0.5 * width / fx)
    lim_x_neg = cx / fx + FOV_MARGIN * (0.5 * width / fx)
    lim_y_pos = (height - cy) / fy + FOV_MARGIN * (0.5 * height / fy)
    lim_y_neg = cy / fy + FOV_MARGIN * (0.5 * height / fy)
    u = torch.maximum(torch.minimum(tx / tz, lim_x_pos), -lim_x_neg)
    v = torch.maximum(torch.minimum(ty / tz, lim_y_pos), -lim_y_neg)
    zero = torch.zeros_like(tz)
    J = torch.stack([fx / tz, zero, -fx * u / tz,
                     zero, fy / tz, -fy * v / tz], dim=-1).reshape(tz.shape + (2, 3))
    cov2d = J @ covars_c @ J.transpose(-1, -2)
    # K may have a skew term; the mean uses the full first two rows of K.
    means2d = (means_c @ Ks[:, :2, :].transpose(-1, -2)) / tz[..., None]
    return means2d, cov2d


def sh_basis(degree: int, dirs: Tensor) -> Tensor:
    """Real SH basis [..., (degree + 1)^2] at unit directions [..., 3]."""
    if not 0 <= degree <= MAX_SH_DEGREE:
        raise ValueError(f"SH degree must be in [0, {MAX_SH_DEGREE}], got {degree}")
    x, y, z = dirs.unbind(-1)
    out = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        out += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [SH_C2[0] * x * y, SH_C2[1] * y * z, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * x * z,
                SH_C2[4] * (xx - yy)]
    if degree >= 3:
        out += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * x * y * z, SH_C3[2] * y * (4 * zz - xx - yy),
                SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    return torch.stack(out, dim=-1)


def eval_sh(degree: int, dirs: Tensor, coeffs: Tensor) -> Tensor:
    """SH value [..., 3] along ``dirs`` [..., 3] (any length) of ``coeffs`` [..., K, 3].

    Only the first (degree + 1)^2 coefficients are used. This is the raw SH sum;
    the renderer's colour is ``max(eval_sh + 0.5, 0)``.
    """
    n = (degree + 1) ** 2
    if coeffs.shape[-2] < n:
        raise ValueError(f"SH degree {degree} needs {n} coefficients, got {coeffs.shape[-2]}")
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return (sh_basis(degree, d)[..., None] * coeffs[..., :n, :]).sum(dim=-2)


def sh_degree_of(num_coeffs: int) -> int:
    """The SH degree whose basis has ``num_coeffs`` functions."""
    d = math.isqrt(num_coeffs) - 1
    if (d + 1) ** 2 != num_coeffs:
        raise ValueError(f"{num_coeffs} SH coefficients is not (degree + 1)^2 for any degree")
    return d


@dataclass
class Projected:
    """Gaussians projected into I images; everything is [I, N, ...]."""

    means2d: Tensor  # [I, N, 2] px, pixel centres at +0.5
    conics: Tensor  # [I, N, 3] (a, b, c) of the inverse 2D covariance [[a, b], [b, c]]
    colors: Tensor  # [I, N, 3] max(SH + 0.5, 0)
    opacities: Tensor  # [I, N]
    depths: Tensor  # [I, N] camera z (m), no gradient
    radii: Tensor  # [I, N, 2] int32 box half-size (px); 0 = culled


def camera_covariances(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor,
                       width: int, height: int, near_plane: float = 0.01):
    """(means_c [I, N, 3], in_front [I, N, 1], means2d [I, N, 2], Sigma' [I, N, 2, 2] before
    the blur) of Gaussians [I, N, ...] in their cameras."""
    means_c, covars_c = world_to_camera(means, covariance_3d(quats, scales), viewmats)
    # Gaussians at or behind the near plane are culled; give them a harmless depth before
    # dividing by it, or 0 * inf would put NaN into the gradients of the others' inputs.
    in_front = (means_c[..., 2:] > near_plane).detach()
    safe_c = torch.where(in_front, means_c, torch.tensor([0.0, 0.0, 1.0]).to(means_c))
    means2d, cov2d = perspective_projection(safe_c, covars_c, Ks, width, height)
    return means_c, in_front, means2d, cov2d


def antialias_compensation(means: Tensor, quats: Tensor, scales: Tensor, viewmats: Tensor, Ks: Tensor,
                           width: int, height: int, eps2d: float = 0.3, near_plane: float = 0.01) -> Tensor:
    """[I, N] factor sqrt(det Sigma' / det(Sigma' + eps2d I)) of the opacities for antialiased
    rendering (gsplat's ``rasterize_mode="antialiased"``, after Mip-Splatting's 2D filter).

    The 2D blur keeps a Gaussian smaller than a pixel from falling between pixel centres,
    but it also makes it cover the pixel at full opacity. Grid Gaussians on a road seen at a
    grazing angle are far below a pixel along the image's columns (12 rows of 7.5 mm
    Gaussians share a pixel at 7 m), so without the factor each pixel shows the NEAREST of
    them (front to back) instead of their mean, shifting and aliasing the texture. With it,
    a Gaussian's integral over the image is what its own footprint gives, and the many
    Gaussians a pixel covers average. Differentiable in means, quats and scales (autograd);
    Gaussians at or behind the near plane get 1 (they are culled anyway)."""
    _, in_front, _, cov2d = camera_covariances(means, quats, scales, viewmats, Ks, width, height, near_plane)
    a, c = cov2d[..., 0, 0], cov2d[..., 1, 1]
    b = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    det = (a * c - b * b).clamp_min(0.0)
    det_blur = (a + eps2d) * (c + eps2d) - b * b
    comp = torch.sqrt(det / det_blur.clamp_min(1e-20))
    return torch.where(in_front[..., 0], comp, torch.ones_like(comp))


def project_gaussians(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                      viewmats: Tensor, Ks: Tensor, width: int, height: int, sh_degree: int,
                      eps2d: float = 0.3, near_plane: float = 0.01,
                      far_plane: float = 1e10) -> Projected:
    """Project Gaussians [I, N, ...] into their cameras (viewmats [I, 4, 4], Ks [I, 3, 3])."""
    means_c, _, means2d, cov2d = camera_covariances(means, quats, scales, viewmats, Ks, width, height, near_plane)
    a = cov2d[..., 0, 0] + eps2d
    b = 0.5 * (cov2d[..., 0, 1] + cov2d[..., 1, 0])
    c = cov2d[..., 1, 1] + eps2d
    det = a * c - b * b
    det_c = det.clamp_min(1e-10)
    conics = torch.stack([c / det_c, -b / det_c, a / det_c], dim=-1)

    # SH along the direction from the camera centre to the Gaussian.
    campos = torch.linalg.inv(viewmats)[:, :3, 3]  # [I, 3]
    colors = (eval_sh(sh_degree, means - campos[:, None, :], sh) + 0.5).clamp_min(0.0)

    with torch.no_grad():
        depths = means_c[..., 2].detach()
        # Opacity-aware box (gsplat, after arXiv:2402.00525): beyond `extend` sigma the
        # alpha of a Gaussian of this opacity is below 1/255.
        op = opacities.detach()
        extend = torch.sqrt(2.0 * torch.log(op.clamp_min(ALPHA_THRESHOLD) / ALPHA_THRESHOLD))
        extend = extend.clamp_max(EXTEND)
        # Capped so that the int32 cast cannot overflow (Gaussians at the near plane).
        rx = torch.ceil(extend * torch.sqrt(a.detach().clamp_min(0))).clamp_max(MAX_RADIUS)
        ry = torch.ceil(extend * torch.sqrt(c.detach().clamp_min(0))).clamp_max(MAX_RADIUS)
        mx, my = means2d.detach().unbind(-1)
        keep = ((det.detach() > 0) & (depths > near_plane) & (depths < far_plane)
                & (op >= ALPHA_THRESHOLD) & (rx > 0) & (ry > 0)
                & (mx + rx > 0) & (mx - rx < width) & (my + ry > 0) & (my - ry < height))
        keep &= torch.isfinite(mx) & torch.isfinite(my)
        radii = torch.stack([rx, ry], dim=-1)
        radii = torch.where(keep[..., None], radii, torch.zeros_like(radii)).to(torch.int32)
    return Projected(means2d, conics, colors, opacities, depths, radii)

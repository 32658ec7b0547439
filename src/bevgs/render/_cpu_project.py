"""The ``cpu`` backend's projection in numba: EWA covariance, Jacobian, conics, SH colour.

The fast path of ``_project.project_gaussians`` (the plain PyTorch reference) for one
image: the same arithmetic fused in one parallel loop instead of ~100 PyTorch kernels
over [N] arrays, with a hand-written backward into means, quats and scales (the
cameras fixed). Every constant is the reference's, cast once to float32. Tested
against ``project_gaussians``.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from ._cpu_raster import ALPHA_MIN, F32, HALF, as_numpy, threads_for
from ._project import EXTEND, FOV_MARGIN, MAX_RADIUS, SH_C0, SH_C1, SH_C2, SH_C3

_C0 = F32(SH_C0)
_C1 = F32(SH_C1)
_C2 = tuple(F32(c) for c in SH_C2)
_C3 = tuple(F32(c) for c in SH_C3)
_FOV_MARGIN = F32(FOV_MARGIN)
_EXTEND = F32(EXTEND)
_MAX_RADIUS = F32(MAX_RADIUS)


@njit(cache=True, inline="always")
def _sh_channel(sh, i, ch, deg, x, y, z):
    """SH sum of Gaussian i, channel ch, at unit direction (x, y, z); degrees 0..3."""
    s = _C0 * sh[i, 0, ch]
    if deg >= 1:
        s += (-_C1 * y * sh[i, 1, ch]
              + _C1 * z * sh[i, 2, ch]
              + -_C1 * x * sh[i, 3, ch])
    if deg >= 2:
        xx, yy, zz = x * x, y * y, z * z
        s += (_C2[0] * x * y * sh[i, 4, ch]
              + _C2[1] * y * z * sh[i, 5, ch]
              + _C2[2] * (2 * zz - xx - yy) * sh[i, 6, ch]
              + _C2[3] * x * z * sh[i, 7, ch]
              + _C2[4] * (xx - yy) * sh[i, 8, ch])
        if deg >= 3:
            s += (_C3[0] * y * (3 * xx - yy) * sh[i, 9, ch]
                  + _C3[1] * x * y * z * sh[i, 10, ch]
                  + _C3[2] * y * (4 * zz - xx - yy) * sh[i, 11, ch]
                  + _C3[3] * z * (2 * zz - 3 * xx - 3 * yy) * sh[i, 12, ch]
                  + _C3[4] * x * (4 * zz - xx - yy) * sh[i, 13, ch]
                  + _C3[5] * z * (xx - yy) * sh[i, 14, ch]
                  + _C3[6] * x * (xx - 3 * yy) * sh[i, 15, ch])
    return s


@njit(cache=True, inline="always")
def camera_of(K, width, height):
    """(fx, fy, cx, cy, skew, lim_xp, lim_xn, lim_yp, lim_yn) of K: the limits that the
    Jacobian's x/z and y/z are clamped to (``FOV_MARGIN`` beyond the image)."""
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    tanx = HALF * width / fx
    tany = HALF * height / fy
    return (fx, fy, cx, cy, skew, (width - cx) / fx + _FOV_MARGIN * tanx,
            cx / fx + _FOV_MARGIN * tanx, (height - cy) / fy + _FOV_MARGIN * tany,
            cy / fy + _FOV_MARGIN * tany)


@njit(cache=True, inline="always")
def project_one(i, means, quats, scales, opacities, V, cam, width, height, eps2d, near_plane,
                far_plane):
    """Gaussian i projected: (kept, mx, my, conic a, b, c, depth, rx, ry, log(op * 255));
    kept is False (and the rest meaningless) when it is culled. ``cam`` is
    ``camera_of(K, ...)``."""
    fx, fy, cx, cy, skew, lim_xp, lim_xn, lim_yp, lim_yn = cam
    one, two, zero = F32(1), F32(2), F32(0)
    culled = (False, zero, zero, zero, zero, zero, zero, zero, zero, zero)
    tz = V[2, 0] * means[i, 0] + V[2, 1] * means[i, 1] + V[2, 2] * means[i, 2] + V[2, 3]
    op = opacities[i]
    if not (tz > near_plane and tz < far_plane) or op < ALPHA_MIN:
        return culled
    tx = V[0, 0] * means[i, 0] + V[0, 1] * means[i, 1] + V[0, 2] * means[i, 2] + V[0, 3]
    ty = V[1, 0] * means[i, 0] + V[1, 1] * means[i, 1] + V[1, 2] * means[i, 2] + V[1, 3]
    qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
    qn = max(np.sqrt(qw * qw + qx * qx + qy * qy + qz * qz), F32(1e-12))
    qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
    r00 = one - two * (qy * qy + qz * qz)
    r01 = two * (qx * qy - qw * qz)
    r02 = two * (qx * qz + qw * qy)
    r10 = two * (qx * qy + qw * qz)
    r11 = one - two * (qx * qx + qz * qz)
    r12 = two * (qy * qz - qw * qx)
    r20 = two * (qx * qz - qw * qy)
    r21 = two * (qy * qz + qw * qx)
    r22 = one - two * (qx * qx + qy * qy)
    u = max(min(tx / tz, lim_xp), -lim_xn)
    v = max(min(ty / tz, lim_yp), -lim_yn)
    # Rows of J V_R (J the EWA Jacobian, V_R the view rotation); cov2d = (J V_R R S)(...)^T.
    j0 = fx / tz
    j1 = fy / tz
    ax = j0 * V[0, 0] - j0 * u * V[2, 0]
    ay = j0 * V[0, 1] - j0 * u * V[2, 1]
    az = j0 * V[0, 2] - j0 * u * V[2, 2]
    bx = j1 * V[1, 0] - j1 * v * V[2, 0]
    by = j1 * V[1, 1] - j1 * v * V[2, 1]
    bz = j1 * V[1, 2] - j1 * v * V[2, 2]
    s0, s1, s2 = scales[i, 0], scales[i, 1], scales[i, 2]
    # (J V_R) R S, columns scaled by s.
    a0 = (ax * r00 + ay * r10 + az * r20) * s0
    a1 = (ax * r01 + ay * r11 + az * r21) * s1
    a2 = (ax * r02 + ay * r12 + az * r22) * s2
    b0 = (bx * r00 + by * r10 + bz * r20) * s0
    b1 = (bx * r01 + by * r11 + bz * r21) * s1
    b2 = (bx * r02 + by * r12 + bz * r22) * s2
    c00 = a0 * a0 + a1 * a1 + a2 * a2 + eps2d
    c01 = a0 * b0 + a1 * b1 + a2 * b2
    c11 = b0 * b0 + b1 * b1 + b2 * b2 + eps2d
    det = c00 * c11 - c01 * c01
    if not det > 0:
        return culled
    mx = (fx * tx + skew * ty) / tz + cx
    my = (fy * ty) / tz + cy
    log_op = np.log(op / ALPHA_MIN)  # >= 0: op >= ALPHA_MIN here
    extend = min(_EXTEND, np.sqrt(two * log_op))
    rx = min(np.ceil(extend * np.sqrt(c00)), _MAX_RADIUS)
    ry = min(np.ceil(extend * np.sqrt(c11)), _MAX_RADIUS)
    if not (rx > 0 and ry > 0 and mx + rx > 0 and mx - rx < width and my + ry > 0
            and my - ry < height):
        return culled
    return True, mx, my, c11 / det, -c01 / det, c00 / det, tz, rx, ry, log_op


@njit(cache=True, inline="always")
def sh_colour(i, means, sh, sh_degree, campos):
    """Colour (r, g, b) of Gaussian i: max(SH + 0.5, 0) along the camera -> Gaussian
    direction."""
    dx = means[i, 0] - campos[0]
    dy = means[i, 1] - campos[1]
    dz = means[i, 2] - campos[2]
    dn = max(np.sqrt(dx * dx + dy * dy + dz * dz), F32(1e-12))
    x, y, z = dx / dn, dy / dn, dz / dn
    r = _sh_channel(sh, i, 0, sh_degree, x, y, z) + HALF
    g = _sh_channel(sh, i, 1, sh_degree, x, y, z) + HALF
    b = _sh_channel(sh, i, 2, sh_degree, x, y, z) + HALF
    zero = F32(0)
    return r if r > 0 else zero, g if g > 0 else zero, b if b > 0 else zero


@njit(parallel=True, cache=True)
def _project_forward(means, quats, scales, opacities, sh, sh_degree, V, K, campos, width,
                     height, eps2d, near_plane, far_plane):
    n = means.shape[0]
    dt = means.dtype
    means2d = np.zeros((n, 2), dtype=dt)
    conics = np.zeros((n, 3), dtype=dt)
    colors = np.zeros((n, 3), dtype=dt)
    depths = np.zeros(n, dtype=dt)
    radii = np.zeros((n, 2), dtype=np.int32)
    cam = camera_of(K, width, height)
    for i in prange(n):
        kept, mx, my, ca, cb, cc, tz, rx, ry, _ = project_one(
            i, means, quats, scales, opacities, V, cam, width, height, eps2d, near_plane,
            far_plane)
        if not kept:
            continue
        means2d[i, 0] = mx
        means2d[i, 1] = my
        conics[i, 0] = ca
        conics[i, 1] = cb
        conics[i, 2] = cc
        depths[i] = tz
        radii[i, 0] = np.int32(rx)
        radii[i, 1] = np.int32(ry)
        colors[i, 0], colors[i, 1], colors[i, 2] = sh_colour(i, means, sh, sh_degree, campos)
    return means2d, conics, colors, depths, radii


def project_no_grad(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                    viewmat: Tensor, K: Tensor, width: int, height: int, sh_degree: int,
                    eps2d: float, near_plane: float, far_plane: float):
    """``project_gaussians`` for one image (no batch dim), without autograd, as numpy:
    (means2d, conics, colors, opacities, depths, radii)."""
    dtype = as_numpy(means).dtype
    a = [as_numpy(t).astype(dtype, copy=False) for t in (means, quats, scales, opacities, sh)]
    V = as_numpy(viewmat).astype(dtype)
    campos = np.linalg.inv(V.astype(np.float64))[:3, 3].astype(dtype)
    c = dtype.type
    means2d, conics, colors, depths, radii = _project_forward(
        *a, sh_degree, V, as_numpy(K).astype(dtype), campos, c(width), c(height), c(eps2d),
        c(near_plane), c(far_plane))
    return means2d, conics, colors, a[3], depths, radii


@njit(parallel=True, cache=True)
def _project_backward(means, quats, scales, radii, V, K, width, height, eps2d, v_means2d,
                      v_conics):
    """VJP of (means2d, conics) of ``_project_forward`` w.r.t. (means, quats, scales).

    The forward is recomputed per Gaussian in float64 (the clamp of the Jacobian's x/z,
    y/z decided as in float32); culled Gaussians (radii 0) get no gradient.
    """
    n = means.shape[0]
    v_means = np.zeros((n, 3), dtype=np.float64)
    v_quats = np.zeros((n, 4), dtype=np.float64)
    v_scales = np.zeros((n, 3), dtype=np.float64)
    fx, fy, cx, cy, skew = (np.float64(K[0, 0]), np.float64(K[1, 1]), np.float64(K[0, 2]),
                            np.float64(K[1, 2]), np.float64(K[0, 1]))
    lim_xp = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lim_xn = cx / fx + 0.3 * (0.5 * width / fx)
    lim_yp = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lim_yn = cy / fy + 0.3 * (0.5 * height / fy)
    W = V.astype(np.float64)
    chunk = 1024  # Gaussians per task; scratch arrays are allocated once per task
    for ci in prange((n + chunk - 1) // chunk):
        t = np.empty(3)
        P = np.empty((2, 3))
        R = np.empty((3, 3))
        PR = np.empty((2, 3))  # P R, before the scales
        A = np.empty((2, 3))  # J W R S
        vA = np.empty((2, 3))
        vR = np.empty((3, 3))
        vP = np.empty((2, 3))
        m = np.empty(3)
        q = np.empty(4)
        sc = np.empty(3)
        for i in range(ci * chunk, min(n, (ci + 1) * chunk)):
            if radii[i, 0] <= 0 or radii[i, 1] <= 0:
                continue
            for k in range(3):
                m[k] = means[i, k]
                sc[k] = scales[i, k]
            for k in range(4):
                q[k] = quats[i, k]
            for r in range(3):
                t[r] = W[r, 0] * m[0] + W[r, 1] * m[1] + W[r, 2] * m[2] + W[r, 3]
            tx, ty, tz = t[0], t[1], t[2]
            u_raw, v_raw = tx / tz, ty / tz
            u_free = -lim_xn < u_raw < lim_xp
            v_free = -lim_yn < v_raw < lim_yp
            u = min(max(u_raw, -lim_xn), lim_xp)
            v = min(max(v_raw, -lim_yn), lim_yp)
            j0, j1 = fx / tz, fy / tz
            for k in range(3):
                P[0, k] = j0 * (W[0, k] - u * W[2, k])
                P[1, k] = j1 * (W[1, k] - v * W[2, k])
            qn = max(np.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2), 1e-12)
            w, x, y, z = q[0] / qn, q[1] / qn, q[2] / qn, q[3] / qn
            R[0, 0] = 1 - 2 * (y * y + z * z)
            R[0, 1] = 2 * (x * y - w * z)
            R[0, 2] = 2 * (x * z + w * y)
            R[1, 0] = 2 * (x * y + w * z)
            R[1, 1] = 1 - 2 * (x * x + z * z)
            R[1, 2] = 2 * (y * z - w * x)
            R[2, 0] = 2 * (x * z - w * y)
            R[2, 1] = 2 * (y * z + w * x)
            R[2, 2] = 1 - 2 * (x * x + y * y)
            for r in range(2):
                for c in range(3):
                    PR[r, c] = P[r, 0] * R[0, c] + P[r, 1] * R[1, c] + P[r, 2] * R[2, c]
                    A[r, c] = PR[r, c] * sc[c]
            a = A[0, 0] ** 2 + A[0, 1] ** 2 + A[0, 2] ** 2
            b = A[0, 0] * A[1, 0] + A[0, 1] * A[1, 1] + A[0, 2] * A[1, 2]
            c_ = A[1, 0] ** 2 + A[1, 1] ** 2 + A[1, 2] ** 2
            a += eps2d
            c_ += eps2d
            det = a * c_ - b * b
            gA, gB, gC = v_conics[i, 0], v_conics[i, 1], v_conics[i, 2]
            d2 = det * det
            va = (-c_ * c_ * gA + b * c_ * gB - b * b * gC) / d2
            vb = (2 * b * c_ * gA - (a * c_ + b * b) * gB + 2 * a * b * gC) / d2
            vc = (-b * b * gA + a * b * gB - a * a * gC) / d2
            # cov2d = A A^T: v_A = (v_S + v_S^T) A with v_S = [[va, vb/2], [vb/2, vc]].
            for k in range(3):
                vA[0, k] = 2 * va * A[0, k] + vb * A[1, k]
                vA[1, k] = vb * A[0, k] + 2 * vc * A[1, k]
            vR[:] = 0.0
            vP[:] = 0.0
            for c in range(3):
                v_scales[i, c] = vA[0, c] * PR[0, c] + vA[1, c] * PR[1, c]
                for k in range(3):
                    vR[k, c] = (vA[0, c] * P[0, k] + vA[1, c] * P[1, k]) * sc[c]
                    vP[0, k] += vA[0, c] * sc[c] * R[k, c]
                    vP[1, k] += vA[1, c] * sc[c] * R[k, c]
            v_j0 = 0.0
            v_j1 = 0.0
            v_u = 0.0
            v_v = 0.0
            for k in range(3):
                v_j0 += vP[0, k] * (W[0, k] - u * W[2, k])
                v_j1 += vP[1, k] * (W[1, k] - v * W[2, k])
                v_u -= j0 * vP[0, k] * W[2, k]
                v_v -= j1 * vP[1, k] * W[2, k]
            g_mx, g_my = v_means2d[i, 0], v_means2d[i, 1]
            v_tx = g_mx * fx / tz
            v_ty = g_mx * skew / tz + g_my * fy / tz
            v_tz = (-g_mx * (fx * tx + skew * ty) - g_my * fy * ty) / (tz * tz)
            v_tz -= (v_j0 * j0 + v_j1 * j1) / tz
            if u_free:
                v_tx += v_u / tz
                v_tz -= v_u * tx / (tz * tz)
            if v_free:
                v_ty += v_v / tz
                v_tz -= v_v * ty / (tz * tz)
            for k in range(3):
                v_means[i, k] = W[0, k] * v_tx + W[1, k] * v_ty + W[2, k] * v_tz
            # Rotation matrix of the normalised quaternion, then the normalisation.
            vw = 2 * (-z * vR[0, 1] + y * vR[0, 2] + z * vR[1, 0] - x * vR[1, 2] - y * vR[2, 0]
                      + x * vR[2, 1])
            vx = 2 * (y * vR[0, 1] + z * vR[0, 2] + y * vR[1, 0] - 2 * x * vR[1, 1] - w * vR[1, 2]
                      + z * vR[2, 0] + w * vR[2, 1] - 2 * x * vR[2, 2])
            vy = 2 * (-2 * y * vR[0, 0] + x * vR[0, 1] + w * vR[0, 2] + x * vR[1, 0] + z * vR[1, 2]
                      - w * vR[2, 0] + z * vR[2, 1] - 2 * y * vR[2, 2])
            vz = 2 * (-2 * z * vR[0, 0] - w * vR[0, 1] + x * vR[0, 2] + w * vR[1, 0]
                      - 2 * z * vR[1, 1] + y * vR[1, 2] + x * vR[2, 0] + y * vR[2, 1])
            dot = w * vw + x * vx + y * vy + z * vz
            v_quats[i, 0] = (vw - w * dot) / qn
            v_quats[i, 1] = (vx - x * dot) / qn
            v_quats[i, 2] = (vy - y * dot) / qn
            v_quats[i, 3] = (vz - z * dot) / qn
    return v_means, v_quats, v_scales



class ProjectCPU(torch.autograd.Function):
    """(means2d [N, 2], conics [N, 3], depths [N], radii [N, 2]) of one image; the first
    two are differentiable w.r.t. means, quats and scales (camera fixed)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, eps2d,
                near_plane, far_plane):
        dtype = as_numpy(means).dtype
        a = [as_numpy(t).astype(dtype, copy=False) for t in (means, quats, scales, opacities)]
        V, Kn = as_numpy(viewmat).astype(dtype), as_numpy(K).astype(dtype)
        c = dtype.type
        no_sh = np.zeros((a[0].shape[0], 1, 3), dtype=dtype)  # colours are done by autograd
        with threads_for(a[0].shape[0], width * height):
            means2d, conics, _, depths, radii = _project_forward(
                *a, no_sh, 0, V, Kn, np.zeros(3, dtype=dtype), c(width), c(height), c(eps2d),
                c(near_plane), c(far_plane))
        ctx.state = (a[0], a[1], a[2], radii, V, Kn, width, height, eps2d)
        ctx.dtypes = (means.dtype, quats.dtype, scales.dtype)
        ctx.device = means.device
        outs = [torch.from_numpy(x).to(ctx.device) for x in (means2d, conics, depths, radii)]
        ctx.mark_non_differentiable(outs[2], outs[3])
        return tuple(outs)

    @staticmethod
    def backward(ctx, v_means2d, v_conics, _v_depths, _v_radii):
        means, quats, scales, radii, V, K, width, height, eps2d = ctx.state
        n = means.shape[0]
        vm = np.zeros((n, 2)) if v_means2d is None else as_numpy(v_means2d).astype(np.float64)
        vc = np.zeros((n, 3)) if v_conics is None else as_numpy(v_conics).astype(np.float64)
        f64 = [np.asarray(x, dtype=np.float64) for x in (means, quats, scales, V, K)]
        with threads_for(n, width * height):  # float64 in: one compiled version
            grads = _project_backward(*f64[:3], radii, *f64[3:], float(width), float(height),
                                      float(eps2d), vm, vc)
        out = [torch.from_numpy(g).to(device=ctx.device, dtype=d)
               for g, d in zip(grads, ctx.dtypes)]
        return (*out, None, None, None, None, None, None, None, None)

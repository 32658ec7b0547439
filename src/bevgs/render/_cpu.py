"""The ``cpu`` backend: tile rasterisation in numba, with a hand-written backward.

Why numba and not a compiled C++ extension: numba is an ordinary wheel on every
platform (it is already a bevgs dependency), needs no compiler on the user's
machine and no build step in ``pip install`` (the very problem this backend
exists to avoid), and with ``parallel=True`` it runs the tiles on all cores.
Compiled kernels are cached on disk (``cache=True``), so only the first call on
a machine pays the compile time (20-60 s for all kernels, float32 and float64).

What runs where: with the cameras fixed (the usual case) the projection (EWA
covariance, Jacobian, conics; ``_project_forward`` / ``_project_backward``) and the
rasterisation (``_forward`` / ``_backward``) both run in numba with hand-written
backwards, and only the SH colours go through PyTorch autograd (a few element-wise ops,
``_project.eval_sh``). If a gradient into ``viewmat`` or ``K`` is asked for, the
projection falls back to the PyTorch one (``_project``). Both numba halves are tested
against the PyTorch code, which is tested against gsplat's own reference.

Layout of the work (as in 3DGS / gsplat, run on CPU threads instead of CUDA blocks):

* binning: visible Gaussians are put in depth order (stable), then listed in every
  16x16 tile their pixel box touches, so each tile's list is front to back;
* forward: one tile per task; Gaussians in list order, each updating only the
  pixels of its box (alpha is below 1/255 outside it for opacities <= 1); per pixel
  we keep the final transmittance and the list position of the last contributor;
* backward: the same lists back to front, recovering T_i = T_{i+1} / (1 - alpha_i)
  in float64; each list entry's gradient is summed over its pixels in float64 and
  entries are reduced per Gaussian afterwards (no races, deterministic).

Arithmetic in the forward is float32 for float32 inputs, like gsplat's kernels,
so the threshold tests decide the same way as the reference does.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

#: Below this many Gaussians and pixels a render runs on one thread: launching the
#: parallel loops would cost more than it saves (and much more on a busy machine).
SMALL_PROBLEM = 20_000

F32 = np.float32
_HALF = F32(0.5)
_ALPHA_MAX = F32(0.999)
_ALPHA_MIN = F32(1.0 / 255.0)
_T_MIN = F32(1e-4)
_ONE = F32(1.0)


@njit(cache=True)
def _pixel_boxes(means2d, radii, width, height):
    """[N, 4] inclusive pixel box (x0, y0, x1, y1) of each Gaussian, clipped to the
    image; x0 > x1 when it covers no pixel centre. A centre j + 0.5 is in the box
    when |j + 0.5 - mx| <= rx (a margin of 1e-3 px guards rounding)."""
    n = means2d.shape[0]
    boxes = np.empty((n, 4), dtype=np.int64)
    for g in range(n):
        rx = radii[g, 0]
        ry = radii[g, 1]
        if rx <= 0 or ry <= 0:
            boxes[g, 0] = 0
            boxes[g, 1] = 0
            boxes[g, 2] = -1
            boxes[g, 3] = -1
            continue
        mx = np.float64(means2d[g, 0])
        my = np.float64(means2d[g, 1])
        boxes[g, 0] = max(0, int(math.ceil(mx - rx - 0.5 - 1e-3)))
        boxes[g, 1] = max(0, int(math.ceil(my - ry - 0.5 - 1e-3)))
        boxes[g, 2] = min(width - 1, int(math.floor(mx + rx - 0.5 + 1e-3)))
        boxes[g, 3] = min(height - 1, int(math.floor(my + ry - 0.5 + 1e-3)))
    return boxes


@njit(parallel=True, cache=True)
def _bin(order, boxes, tile, tiles_x, tiles_y):
    """Tile lists: (offsets [n_tiles + 1], ids [M]); ``order`` = Gaussians front to back.

    A parallel counting sort: ``order`` is cut into consecutive parts; each part counts
    its entries per tile, then writes them after those of the parts before it, so every
    tile's list stays front to back.
    """
    n_tiles = tiles_x * tiles_y
    n = order.shape[0]
    parts = 8
    counts = np.zeros((parts, n_tiles), dtype=np.int64)
    for p in prange(parts):
        for j in range(p * n // parts, (p + 1) * n // parts):
            g = order[j]
            if boxes[g, 0] > boxes[g, 2] or boxes[g, 1] > boxes[g, 3]:
                continue
            for ty in range(boxes[g, 1] // tile, boxes[g, 3] // tile + 1):
                for tx in range(boxes[g, 0] // tile, boxes[g, 2] // tile + 1):
                    counts[p, ty * tiles_x + tx] += 1
    offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    fill = np.empty((parts, n_tiles), dtype=np.int64)  # next free slot, per part and tile
    for t in range(n_tiles):
        at = offsets[t]
        for p in range(parts):
            fill[p, t] = at
            at += counts[p, t]
        offsets[t + 1] = at
    ids = np.empty(offsets[n_tiles], dtype=np.int64)
    for p in prange(parts):
        for j in range(p * n // parts, (p + 1) * n // parts):
            g = order[j]
            if boxes[g, 0] > boxes[g, 2] or boxes[g, 1] > boxes[g, 3]:
                continue
            for ty in range(boxes[g, 1] // tile, boxes[g, 3] // tile + 1):
                for tx in range(boxes[g, 0] // tile, boxes[g, 2] // tile + 1):
                    t = ty * tiles_x + tx
                    ids[fill[p, t]] = g
                    fill[p, t] += 1
    return offsets, ids


@njit(cache=True)
def _tile_order(n_tiles):
    """A permutation of the tiles that spreads neighbouring (similarly loaded) tiles over
    the contiguous chunks each thread receives from ``prange``."""
    stride = 1
    for s in (7919, 104729, 15485863):  # primes; pick one coprime with n_tiles
        if n_tiles % s != 0:
            stride = s
            break
    perm = np.empty(n_tiles, dtype=np.int64)
    for i in range(n_tiles):
        perm[i] = (i * stride) % n_tiles
    return perm


@njit(cache=True, inline="always")
def _sigma_cut(op):
    """A sigma beyond which ``op * exp(-sigma) < 1/255`` for sure (1e-3 margin over
    rounding), so the exp can be skipped; nearer the cut the exact test decides."""
    return np.log(max(op, _ALPHA_MIN) / _ALPHA_MIN) + F32(1e-3)


@njit(parallel=True, cache=True)
def _forward(means2d, conics, colors, opacities, boxes, offsets, ids, width, height, tile,
             tiles_x, centres):
    n_tiles = offsets.shape[0] - 1
    dt = conics.dtype
    rgb = np.zeros((height, width, 3), dtype=dt)
    T_final = np.ones((height, width), dtype=dt)
    last = np.full((height, width), -1, dtype=np.int64)
    perm = _tile_order(n_tiles)
    for it in prange(n_tiles):
        t = perm[it]
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        x1 = min(x0 + tile, width)
        y1 = min(y0 + tile, height)
        npix = (x1 - x0) * (y1 - y0)
        T = np.ones(tile * tile, dtype=dt)
        acc = np.zeros((tile * tile, 3), dtype=dt)
        done = np.zeros(tile * tile, dtype=np.bool_)
        lastk = np.full(tile * tile, -1, dtype=np.int64)
        n_done = 0
        for k in range(offsets[t], offsets[t + 1]):
            if n_done == npix:
                break
            g = ids[k]
            mx = means2d[g, 0]
            my = means2d[g, 1]
            ca = conics[g, 0]
            cb = conics[g, 1]
            cc = conics[g, 2]
            op = opacities[g]
            cut = _sigma_cut(op)
            for py in range(max(boxes[g, 1], y0), min(boxes[g, 3], y1 - 1) + 1):
                dy = my - centres[py]
                for px in range(max(boxes[g, 0], x0), min(boxes[g, 2], x1 - 1) + 1):
                    l = (py - y0) * tile + (px - x0)
                    if done[l]:
                        continue
                    dx = mx - centres[px]
                    sigma = _HALF * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sigma < 0 or sigma > cut:
                        continue
                    alpha = min(_ALPHA_MAX, op * np.exp(-sigma))
                    if alpha < _ALPHA_MIN:
                        continue
                    T_next = T[l] * (_ONE - alpha)
                    if T_next <= _T_MIN:
                        done[l] = True
                        n_done += 1
                        continue
                    w = alpha * T[l]
                    acc[l, 0] += w * colors[g, 0]
                    acc[l, 1] += w * colors[g, 1]
                    acc[l, 2] += w * colors[g, 2]
                    T[l] = T_next
                    lastk[l] = k
        for py in range(y0, y1):
            for px in range(x0, x1):
                l = (py - y0) * tile + (px - x0)
                rgb[py, px, 0] = acc[l, 0]
                rgb[py, px, 1] = acc[l, 1]
                rgb[py, px, 2] = acc[l, 2]
                T_final[py, px] = T[l]
                last[py, px] = lastk[l]
    return rgb, T_final, last


@njit(parallel=True, cache=True)
def _backward(means2d, conics, colors, opacities, boxes, offsets, ids, width, height, tile,
              tiles_x, centres, T_final, last, grad_rgb, grad_alpha):
    """Per list entry k, d loss / d (mx, my, a, b, c, r, g, b, opacity) summed over its pixels."""
    n_tiles = offsets.shape[0] - 1
    G = np.zeros((ids.shape[0], 9), dtype=np.float64)
    perm = _tile_order(n_tiles)
    for it in prange(n_tiles):
        t = perm[it]
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        x1 = min(x0 + tile, width)
        y1 = min(y0 + tile, height)
        # Per pixel: T after the entries processed so far (walking back), and the
        # colour composited behind them, sum_{j > k} c_j alpha_j T_j.
        T = np.ones(tile * tile, dtype=np.float64)
        behind = np.zeros((tile * tile, 3), dtype=np.float64)
        lastk = np.full(tile * tile, -1, dtype=np.int64)
        gc = np.zeros((tile * tile, 3), dtype=np.float64)
        ga = np.zeros(tile * tile, dtype=np.float64)
        Tf = np.ones(tile * tile, dtype=np.float64)
        k_end = -1
        for py in range(y0, y1):
            for px in range(x0, x1):
                l = (py - y0) * tile + (px - x0)
                T[l] = T_final[py, px]
                Tf[l] = T_final[py, px]
                lastk[l] = last[py, px]
                k_end = max(k_end, last[py, px])
                gc[l, 0] = grad_rgb[py, px, 0]
                gc[l, 1] = grad_rgb[py, px, 1]
                gc[l, 2] = grad_rgb[py, px, 2]
                ga[l] = grad_alpha[py, px]
        for k in range(k_end, offsets[t] - 1, -1):
            g = ids[k]
            mx = means2d[g, 0]
            my = means2d[g, 1]
            ca = conics[g, 0]
            cb = conics[g, 1]
            cc = conics[g, 2]
            op = opacities[g]
            cut = _sigma_cut(op)
            c0 = np.float64(colors[g, 0])
            c1 = np.float64(colors[g, 1])
            c2 = np.float64(colors[g, 2])
            s_mx = 0.0
            s_my = 0.0
            s_a = 0.0
            s_b = 0.0
            s_c = 0.0
            s_r = 0.0
            s_g = 0.0
            s_bl = 0.0
            s_op = 0.0
            for py in range(max(boxes[g, 1], y0), min(boxes[g, 3], y1 - 1) + 1):
                dy = my - centres[py]
                for px in range(max(boxes[g, 0], x0), min(boxes[g, 2], x1 - 1) + 1):
                    l = (py - y0) * tile + (px - x0)
                    if k > lastk[l]:
                        continue
                    dx = mx - centres[px]
                    # Exactly the forward's arithmetic, so the same entries are used.
                    sigma = _HALF * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sigma < 0 or sigma > cut:
                        continue
                    vis = np.exp(-sigma)
                    alpha = min(_ALPHA_MAX, op * vis)
                    if alpha < _ALPHA_MIN:
                        continue
                    a64 = np.float64(alpha)
                    one_minus = 1.0 - a64
                    T_before = T[l] / one_minus
                    w = a64 * T_before
                    s_r += w * gc[l, 0]
                    s_g += w * gc[l, 1]
                    s_bl += w * gc[l, 2]
                    # dC/dalpha_k = c_k T_k - behind / (1 - alpha_k),
                    # dA/dalpha_k = T_final / (1 - alpha_k)
                    v_alpha = (gc[l, 0] * (c0 * T_before - behind[l, 0] / one_minus)
                               + gc[l, 1] * (c1 * T_before - behind[l, 1] / one_minus)
                               + gc[l, 2] * (c2 * T_before - behind[l, 2] / one_minus)
                               + ga[l] * Tf[l] / one_minus)
                    behind[l, 0] += c0 * w
                    behind[l, 1] += c1 * w
                    behind[l, 2] += c2 * w
                    T[l] = T_before
                    if op * vis <= _ALPHA_MAX:  # alpha not clamped: it depends on op and sigma
                        v64 = np.float64(vis)
                        s_op += v64 * v_alpha
                        v_sigma = -np.float64(op) * v64 * v_alpha
                        dx64 = np.float64(dx)
                        dy64 = np.float64(dy)
                        s_mx += v_sigma * (ca * dx64 + cb * dy64)
                        s_my += v_sigma * (cc * dy64 + cb * dx64)
                        s_a += v_sigma * 0.5 * dx64 * dx64
                        s_b += v_sigma * dx64 * dy64
                        s_c += v_sigma * 0.5 * dy64 * dy64
            G[k, 0] = s_mx
            G[k, 1] = s_my
            G[k, 2] = s_a
            G[k, 3] = s_b
            G[k, 4] = s_c
            G[k, 5] = s_r
            G[k, 6] = s_g
            G[k, 7] = s_bl
            G[k, 8] = s_op
    return G


@njit(cache=True)
def _reduce(G, ids, n):
    out = np.zeros((n, 9), dtype=np.float64)
    for k in range(ids.shape[0]):
        g = ids[k]
        for j in range(9):
            out[g, j] += G[k, j]
    return out


@contextmanager
def _threads_for(n_gaussians: int, n_pixels: int):
    """One numba thread for small problems, all of them otherwise."""
    if max(n_gaussians, n_pixels) >= SMALL_PROBLEM:
        yield
        return
    before = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _np(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy())


def _stable_argsort_positive(x: np.ndarray) -> np.ndarray:
    """Stable argsort of positive floats, ~10x faster than ``kind="stable"``: the keys
    (float32 bits, index) are unique, so an unstable integer sort gives the stable order
    (for positive IEEE floats the bit patterns sort like the values)."""
    if x.dtype != np.float32 or len(x) >= 2**32:
        return np.argsort(x, kind="stable")
    bits = x.view(np.uint32).astype(np.uint64)
    keys = (bits << np.uint64(32)) | np.arange(len(x), dtype=np.uint64)
    return (np.sort(keys) & np.uint64(0xFFFFFFFF)).astype(np.int64)


def bin_tiles(means2d: np.ndarray, radii: np.ndarray, depths: np.ndarray, width: int,
              height: int, tile: int):
    """(boxes, offsets, ids): pixel boxes and front-to-back tile lists of one image."""
    boxes = _pixel_boxes(means2d, radii, width, height)
    visible = np.nonzero((radii[:, 0] > 0) & (radii[:, 1] > 0))[0]
    order = visible[_stable_argsort_positive(depths[visible])]
    offsets, ids = _bin(order, boxes, tile, math.ceil(width / tile), math.ceil(height / tile))
    return boxes, offsets, ids


class _RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, radii, width, height, tile):
        dtype = _np(conics).dtype
        arrays = [_np(t).astype(dtype, copy=False) for t in (means2d, conics, colors, opacities)]
        tiles_x = math.ceil(width / tile)
        centres = (np.arange(max(width, height)) + 0.5).astype(dtype)
        with _threads_for(arrays[0].shape[0], width * height):
            boxes, offsets, ids = bin_tiles(arrays[0], _np(radii), _np(depths), width, height,
                                            tile)
            rgb, T_final, last = _forward(*arrays, boxes, offsets, ids, width, height, tile,
                                          tiles_x, centres)
        ctx.state = (arrays, boxes, offsets, ids, width, height, tile, tiles_x, centres, T_final,
                     last)
        ctx.dtypes = (means2d.dtype, conics.dtype, colors.dtype, opacities.dtype)
        ctx.device = colors.device  # CUDA tensors work too (via host memory), if slowly
        return torch.from_numpy(rgb).to(ctx.device), torch.from_numpy(1 - T_final).to(ctx.device)

    @staticmethod
    def backward(ctx, grad_rgb, grad_alpha):
        (arrays, boxes, offsets, ids, width, height, tile, tiles_x, centres, T_final,
         last) = ctx.state
        gr = np.zeros((height, width, 3)) if grad_rgb is None else _np(grad_rgb).astype(np.float64)
        ga = np.zeros((height, width)) if grad_alpha is None else _np(grad_alpha).astype(np.float64)
        with _threads_for(arrays[0].shape[0], width * height):
            G = _backward(*arrays, boxes, offsets, ids, width, height, tile, tiles_x, centres,
                          T_final, last, gr, ga)
            out = torch.from_numpy(_reduce(G, ids, arrays[0].shape[0])).to(ctx.device)
        d_means, d_conics, d_colors, d_op = ctx.dtypes
        return (out[:, 0:2].to(d_means), out[:, 2:5].to(d_conics), out[:, 5:8].to(d_colors),
                out[:, 8].to(d_op), None, None, None, None, None)


def rasterize_image(means2d: Tensor, conics: Tensor, colors: Tensor, opacities: Tensor,
                    depths: Tensor, radii: Tensor, width: int, height: int,
                    tile_size: int = 16) -> tuple[Tensor, Tensor]:
    """Rasterise one image of projected Gaussians [N, ...] -> (rgb [H, W, 3], alpha [H, W])."""
    dtype = conics.dtype
    rgb, alpha = _RasterizeCPU.apply(means2d, conics, colors, opacities, depths, radii,
                                     width, height, tile_size)
    return rgb.to(dtype), alpha.to(dtype)


# ------------------------------------------------------------------ projection
# The fast path of ``_project.project_gaussians`` when no gradient flows into the
# geometry: the same arithmetic fused in one parallel loop, instead of ~100 PyTorch
# kernels over [N] arrays. Tested against ``project_gaussians``.


@njit(cache=True, inline="always")
def _sh_channel(sh, i, ch, deg, x, y, z):
    """SH sum of Gaussian i, channel ch, at unit direction (x, y, z); degrees 0..3."""
    s = F32(0.28209479177387814) * sh[i, 0, ch]
    if deg >= 1:
        s += (F32(-0.4886025119029199) * y * sh[i, 1, ch]
              + F32(0.4886025119029199) * z * sh[i, 2, ch]
              + F32(-0.4886025119029199) * x * sh[i, 3, ch])
    if deg >= 2:
        xx, yy, zz = x * x, y * y, z * z
        s += (F32(1.0925484305920792) * x * y * sh[i, 4, ch]
              + F32(-1.0925484305920792) * y * z * sh[i, 5, ch]
              + F32(0.31539156525252005) * (2 * zz - xx - yy) * sh[i, 6, ch]
              + F32(-1.0925484305920792) * x * z * sh[i, 7, ch]
              + F32(0.5462742152960396) * (xx - yy) * sh[i, 8, ch])
        if deg >= 3:
            s += (F32(-0.5900435899266435) * y * (3 * xx - yy) * sh[i, 9, ch]
                  + F32(2.890611442640554) * x * y * z * sh[i, 10, ch]
                  + F32(-0.4570457994644658) * y * (4 * zz - xx - yy) * sh[i, 11, ch]
                  + F32(0.3731763325901154) * z * (2 * zz - 3 * xx - 3 * yy) * sh[i, 12, ch]
                  + F32(-0.4570457994644658) * x * (4 * zz - xx - yy) * sh[i, 13, ch]
                  + F32(1.445305721320277) * z * (xx - yy) * sh[i, 14, ch]
                  + F32(-0.5900435899266435) * x * (xx - 3 * yy) * sh[i, 15, ch])
    return s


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
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    tanx = _HALF * width / fx
    tany = _HALF * height / fy
    lim_xp = (width - cx) / fx + F32(0.3) * tanx
    lim_xn = cx / fx + F32(0.3) * tanx
    lim_yp = (height - cy) / fy + F32(0.3) * tany
    lim_yn = cy / fy + F32(0.3) * tany
    one, two = F32(1), F32(2)
    for i in prange(n):
        tz = V[2, 0] * means[i, 0] + V[2, 1] * means[i, 1] + V[2, 2] * means[i, 2] + V[2, 3]
        op = opacities[i]
        if not (tz > near_plane and tz < far_plane) or op < _ALPHA_MIN:
            continue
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
            continue
        mx = (fx * tx + skew * ty) / tz + cx
        my = (fy * ty) / tz + cy
        extend = min(F32(3.33), np.sqrt(two * np.log(op / _ALPHA_MIN)))
        rx = min(np.ceil(extend * np.sqrt(c00)), F32(2.0**24))  # _project.MAX_RADIUS
        ry = min(np.ceil(extend * np.sqrt(c11)), F32(2.0**24))
        if not (rx > 0 and ry > 0 and mx + rx > 0 and mx - rx < width and my + ry > 0
                and my - ry < height):
            continue
        means2d[i, 0] = mx
        means2d[i, 1] = my
        conics[i, 0] = c11 / det
        conics[i, 1] = -c01 / det
        conics[i, 2] = c00 / det
        depths[i] = tz
        radii[i, 0] = np.int32(rx)
        radii[i, 1] = np.int32(ry)
        # Colour: SH along the camera -> Gaussian direction, max(SH + 0.5, 0).
        dx = means[i, 0] - campos[0]
        dy = means[i, 1] - campos[1]
        dz = means[i, 2] - campos[2]
        dn = max(np.sqrt(dx * dx + dy * dy + dz * dz), F32(1e-12))
        for ch in range(3):
            c = _sh_channel(sh, i, ch, sh_degree, dx / dn, dy / dn, dz / dn) + _HALF
            if c > 0:
                colors[i, ch] = c
    return means2d, conics, colors, depths, radii


def project_no_grad(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor, sh: Tensor,
                    viewmat: Tensor, K: Tensor, width: int, height: int, sh_degree: int,
                    eps2d: float, near_plane: float, far_plane: float):
    """``project_gaussians`` for one image (no batch dim), without autograd, as numpy:
    (means2d, conics, colors, opacities, depths, radii)."""
    dtype = _np(means).dtype
    a = [_np(t).astype(dtype, copy=False) for t in (means, quats, scales, opacities, sh)]
    V = _np(viewmat).astype(dtype)
    campos = np.linalg.inv(V.astype(np.float64))[:3, 3].astype(dtype)
    c = dtype.type
    means2d, conics, colors, depths, radii = _project_forward(
        *a, sh_degree, V, _np(K).astype(dtype), campos, c(width), c(height), c(eps2d),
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



class _ProjectCPU(torch.autograd.Function):
    """(means2d [N, 2], conics [N, 3], depths [N], radii [N, 2]) of one image; the first
    two are differentiable w.r.t. means, quats and scales (camera fixed)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, eps2d,
                near_plane, far_plane):
        dtype = _np(means).dtype
        a = [_np(t).astype(dtype, copy=False) for t in (means, quats, scales, opacities)]
        V, Kn = _np(viewmat).astype(dtype), _np(K).astype(dtype)
        c = dtype.type
        no_sh = np.zeros((a[0].shape[0], 1, 3), dtype=dtype)  # colours are done by autograd
        with _threads_for(a[0].shape[0], width * height):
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
        vm = np.zeros((n, 2)) if v_means2d is None else _np(v_means2d).astype(np.float64)
        vc = np.zeros((n, 3)) if v_conics is None else _np(v_conics).astype(np.float64)
        f64 = [np.asarray(x, dtype=np.float64) for x in (means, quats, scales, V, K)]
        with _threads_for(n, width * height):  # float64 in: one compiled version
            grads = _project_backward(*f64[:3], radii, *f64[3:], float(width), float(height),
                                      float(eps2d), vm, vc)
        out = [torch.from_numpy(g).to(device=ctx.device, dtype=d)
               for g, d in zip(grads, ctx.dtypes)]
        return (*out, None, None, None, None, None, None, None, None)


def rasterize_images(means: Tensor, quats: Tensor, scales: Tensor, opacities: Tensor,
                     sh: Tensor, viewmats: Tensor, Ks: Tensor, width: int, height: int,
                     sh_degree: int, eps2d: float, near_plane: float, far_plane: float,
                     tile: int) -> tuple[Tensor, Tensor]:
    """I images [I, N, ...] with the cameras fixed (no gradient into viewmats or Ks).

    Without any gradient everything (projection, SH, rasterisation) runs in numba. With
    one, projection and rasterisation still run in numba with hand-written backwards,
    and only the SH colours go through autograd (a few cheap element-wise ops).
    """
    from ._project import eval_sh

    grad = torch.is_grad_enabled() and any(
        t.requires_grad for t in (means, quats, scales, opacities, sh))
    rgbs, alphas = [], []
    for i in range(means.shape[0]):
        if not grad:
            with _threads_for(means.shape[1], width * height):
                means2d, conics, colors, opac, depths, radii = project_no_grad(
                    means[i], quats[i], scales[i], opacities[i], sh[i], viewmats[i], Ks[i],
                    width, height, sh_degree, eps2d, near_plane, far_plane)
                boxes, offsets, ids = bin_tiles(means2d, radii, depths, width, height, tile)
                centres = (np.arange(max(width, height)) + 0.5).astype(conics.dtype)
                rgb, T_final, _ = _forward(means2d, conics, colors, opac, boxes, offsets, ids,
                                           width, height, tile, math.ceil(width / tile), centres)
            rgb, alpha = torch.from_numpy(rgb), torch.from_numpy(1 - T_final)
        else:
            means2d, conics, depths, radii = _ProjectCPU.apply(
                means[i], quats[i], scales[i], opacities[i].detach(), viewmats[i], Ks[i], width,
                height, eps2d, near_plane, far_plane)
            campos = torch.linalg.inv(viewmats[i].detach())[:3, 3]
            colors = (eval_sh(sh_degree, means[i] - campos, sh[i]) + 0.5).clamp_min(0.0)
            rgb, alpha = _RasterizeCPU.apply(means2d, conics, colors, opacities[i], depths, radii,
                                             width, height, tile)
        rgbs.append(rgb)
        alphas.append(alpha)
    return torch.stack(rgbs).to(means.device), torch.stack(alphas).to(means.device)

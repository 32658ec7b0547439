"""The ``cpu`` backend's tile rasteriser: binning, compositing and its backward, in numba.

Layout of the work (as in 3DGS / gsplat, run on CPU threads instead of CUDA blocks):

* binning: visible Gaussians are put in depth order (stable), then listed in every
  16x16 tile their pixel box touches, so each tile's list is front to back. The box is
  the 3-sigma box (``pixel_box``) cut down to the ellipse where alpha can reach 1/255
  (``ellipse_box``): only pixels and tiles where nothing can be drawn are left out;
* forward: one tile per task; Gaussians in list order, each updating only the
  pixels of its box (alpha is below 1/255 outside it for opacities <= 1); per pixel
  we keep the final transmittance and the list position of the last contributor
  (``_cpu_forward`` has the forward-only variant, which keeps neither);
* backward: the same lists back to front, recovering T_i = T_{i+1} / (1 - alpha_i)
  in float64; each list entry's gradient is summed over its pixels in float64 and
  entries are reduced per Gaussian afterwards (no races, deterministic).

Arithmetic in the forward is float32 for float32 inputs, like gsplat's kernels,
so the threshold tests decide the same way as the reference does. The thresholds
are the plain reference's (``_project``), cast once.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

from ._project import ALPHA_MAX, ALPHA_THRESHOLD, T_THRESHOLD

#: Below this many Gaussians and pixels a render runs on one thread: launching the
#: parallel loops would cost more than it saves (and much more on a busy machine).
SMALL_PROBLEM = 20_000

F32 = np.float32
HALF = F32(0.5)
ALPHA_MIN = F32(ALPHA_THRESHOLD)
ALPHA_CAP = F32(ALPHA_MAX)
T_MIN = F32(T_THRESHOLD)
ONE = F32(1.0)


@njit(cache=True, inline="always")
def pixel_box(mx, my, rx, ry, width, height):
    """Inclusive pixel box (x0, y0, x1, y1) of a Gaussian at (mx, my) with box half-sizes
    (rx, ry) > 0, clipped to the image; x0 > x1 when it covers no pixel centre. A centre
    j + 0.5 is in the box when |j + 0.5 - mx| <= rx (a margin of 1e-3 px guards rounding)."""
    mx = np.float64(mx)
    my = np.float64(my)
    return (max(0, int(math.ceil(mx - rx - 0.5 - 1e-3))),
            max(0, int(math.ceil(my - ry - 0.5 - 1e-3))),
            min(width - 1, int(math.floor(mx + rx - 0.5 + 1e-3))),
            min(height - 1, int(math.floor(my + ry - 0.5 + 1e-3))))


@njit(cache=True, inline="always")
def sigma_cut(op):
    """A sigma beyond which ``op * exp(-sigma) < 1/255`` for sure (1e-3 margin over
    rounding), so the exp can be skipped; nearer the cut the exact test decides."""
    return cut_of_log(np.log(max(op, ALPHA_MIN) / ALPHA_MIN))


@njit(cache=True, inline="always")
def cut_of_log(log_op):
    """``sigma_cut`` from log(op / (1/255)) (for op >= 1/255, which the projection has)."""
    return log_op + F32(1e-3)


#: ``ellipse_box``'s allowance for the float32 rounding of sigma, relative to the size
#: of its terms (about 4x the worst case of the 8 roundings), and absolute.
_SIGMA_ROUNDING = 1e-6
_SIGMA_SLACK = 0.01


@njit(cache=True, inline="always")
def ellipse_box(x0, y0, x1, y1, mx, my, ca, cb, cc, cut):
    """The pixel box (x0, y0, x1, y1) cut down to the bounding box of the ellipse
    ``sigma <= cut`` of conic (ca, cb, cc) at (mx, my), widened for rounding: at any pixel
    centre outside it the compositing's float32 sigma exceeds ``cut`` for sure, so leaving
    those pixels (and tiles) out changes no result.

    Why it holds: beyond |dx| = sqrt(2 s Sigma_xx) (Sigma the covariance, the inverse
    conic) the exact sigma exceeds s for every dy, and the rounding error of sigma is at
    most ``_SIGMA_ROUNDING`` times the size of its terms, itself at most k times the exact
    sigma; s is chosen so that s (1 - ``_SIGMA_ROUNDING`` k) > cut. Unchanged where k is
    too large (needle-thin ellipses) for the bound to help."""
    a, b, c = np.float64(ca), np.float64(cb), np.float64(cc)
    det = a * c - b * b
    if not (det > 0 and a > 0 and c > 0):
        return x0, y0, x1, y1
    inv = 1 / det
    sxx, syy = c * inv, a * inv
    k = (a + abs(b)) * sxx + (c + abs(b)) * syy  # >= a sxx + c syy + 2 |b| sqrt(sxx syy)
    if not _SIGMA_ROUNDING * k < 0.5:
        return x0, y0, x1, y1
    s = (np.float64(cut) + _SIGMA_SLACK) * (1 + 2 * _SIGMA_ROUNDING * k)
    ex = math.sqrt(2 * s * sxx) + 1e-3
    ey = math.sqrt(2 * s * syy) + 1e-3
    mx, my = np.float64(mx), np.float64(my)
    return (max(x0, int(math.ceil(mx - ex - 0.5))), max(y0, int(math.ceil(my - ey - 0.5))),
            min(x1, int(math.floor(mx + ex - 0.5))), min(y1, int(math.floor(my + ey - 0.5))))


@njit(parallel=True, cache=True)
def _pixel_boxes(means2d, conics, opacities, radii, width, height):
    """[N, 4] ``pixel_box`` of each Gaussian cut down by ``ellipse_box``; culled ones
    (radii 0) get an empty box."""
    n = means2d.shape[0]
    boxes = np.empty((n, 4), dtype=np.int32)
    for g in prange(n):
        rx = radii[g, 0]
        ry = radii[g, 1]
        if rx <= 0 or ry <= 0:
            boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = 0, 0, -1, -1
            continue
        mx, my = means2d[g, 0], means2d[g, 1]
        x0, y0, x1, y1 = pixel_box(mx, my, rx, ry, width, height)
        boxes[g, 0], boxes[g, 1], boxes[g, 2], boxes[g, 3] = ellipse_box(
            x0, y0, x1, y1, mx, my, conics[g, 0], conics[g, 1], conics[g, 2],
            sigma_cut(opacities[g]))
    return boxes


@njit(cache=True, inline="always")
def _tiles_of_box(boxes, g, tile_of):
    """(tx0, ty0, tx1, ty1): the inclusive range of tiles that box g touches, empty
    (tx0 > tx1) for an empty box. ``tile_of[p] = p // tile`` (a table: a division per
    box corner would cost more than the rest of the binning)."""
    if boxes[g, 0] > boxes[g, 2] or boxes[g, 1] > boxes[g, 3]:
        return 1, 1, 0, 0
    return tile_of[boxes[g, 0]], tile_of[boxes[g, 1]], tile_of[boxes[g, 2]], tile_of[boxes[g, 3]]


@njit(parallel=True, cache=True)
def tile_lists(order, boxes, tile, tiles_x, tiles_y, parts):
    """Tile lists: (offsets [n_tiles + 1], ids [M]); ``order`` = Gaussians front to back.

    A parallel counting sort: ``order`` is cut into ``parts`` consecutive parts (one per
    thread: fewer parts, fewer write streams into ids); each part counts
    its entries per tile, then writes them after those of the parts before it, so every
    tile's list stays front to back.
    """
    n_tiles = tiles_x * tiles_y
    n = order.shape[0]
    tile_of = np.arange(max(tiles_x, tiles_y) * tile) // tile
    counts = np.zeros((parts, n_tiles), dtype=np.int64)
    for p in prange(parts):
        for j in range(p * n // parts, (p + 1) * n // parts):
            tx0, ty0, tx1, ty1 = _tiles_of_box(boxes, order[j], tile_of)
            for ty in range(ty0, ty1 + 1):
                for tx in range(tx0, tx1 + 1):
                    counts[p, ty * tiles_x + tx] += 1
    offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    fill = np.empty((parts, n_tiles), dtype=np.int64)  # next free slot, per part and tile
    for t in range(n_tiles):
        at = offsets[t]
        for p in range(parts):
            fill[p, t] = at
            at += counts[p, t]
        offsets[t + 1] = at
    ids = np.empty(offsets[n_tiles], dtype=np.int32)  # N < 2^31
    for p in prange(parts):
        for j in range(p * n // parts, (p + 1) * n // parts):
            g = order[j]
            tx0, ty0, tx1, ty1 = _tiles_of_box(boxes, g, tile_of)
            for ty in range(ty0, ty1 + 1):
                for tx in range(tx0, tx1 + 1):
                    t = ty * tiles_x + tx
                    ids[fill[p, t]] = g
                    fill[p, t] += 1
    return offsets, ids


@njit(cache=True)
def tile_order(n_tiles):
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


@njit(parallel=True, cache=True)
def forward_kernel(means2d, conics, colors, opacities, boxes, offsets, ids, width, height, tile,
             tiles_x, centres):
    n_tiles = offsets.shape[0] - 1
    dt = conics.dtype
    rgb = np.zeros((height, width, 3), dtype=dt)
    T_final = np.ones((height, width), dtype=dt)
    last = np.full((height, width), -1, dtype=np.int64)
    perm = tile_order(n_tiles)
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
            cut = sigma_cut(op)
            for py in range(max(boxes[g, 1], y0), min(boxes[g, 3], y1 - 1) + 1):
                dy = my - centres[py]
                for px in range(max(boxes[g, 0], x0), min(boxes[g, 2], x1 - 1) + 1):
                    l = (py - y0) * tile + (px - x0)
                    if done[l]:
                        continue
                    dx = mx - centres[px]
                    sigma = HALF * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sigma < 0 or sigma > cut:
                        continue
                    alpha = min(ALPHA_CAP, op * np.exp(-sigma))
                    if alpha < ALPHA_MIN:
                        continue
                    T_next = T[l] * (ONE - alpha)
                    if T_next <= T_MIN:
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
    perm = tile_order(n_tiles)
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
            cut = sigma_cut(op)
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
                    sigma = HALF * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
                    if sigma < 0 or sigma > cut:
                        continue
                    vis = np.exp(-sigma)
                    alpha = min(ALPHA_CAP, op * vis)
                    if alpha < ALPHA_MIN:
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
                    if op * vis <= ALPHA_CAP:  # alpha not clamped: it depends on op and sigma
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
def threads_for(n_gaussians: int, n_pixels: int):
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


def as_numpy(t: Tensor) -> np.ndarray:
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


def bin_tiles(means2d: np.ndarray, conics: np.ndarray, opacities: np.ndarray, radii: np.ndarray,
              depths: np.ndarray, width: int, height: int, tile: int):
    """(boxes, offsets, ids): pixel boxes and front-to-back tile lists of one image."""
    boxes = _pixel_boxes(means2d, conics, opacities, radii, width, height)
    visible = np.nonzero((radii[:, 0] > 0) & (radii[:, 1] > 0))[0]
    order = visible[_stable_argsort_positive(depths[visible])]
    offsets, ids = tile_lists(order, boxes, tile, math.ceil(width / tile), math.ceil(height / tile),
                              numba.get_num_threads())
    return boxes, offsets, ids


class RasterizeCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, colors, opacities, depths, radii, width, height, tile):
        dtype = as_numpy(conics).dtype
        arrays = [as_numpy(t).astype(dtype, copy=False) for t in (means2d, conics, colors, opacities)]
        tiles_x = math.ceil(width / tile)
        centres = (np.arange(max(width, height)) + 0.5).astype(dtype)
        with threads_for(arrays[0].shape[0], width * height):
            boxes, offsets, ids = bin_tiles(arrays[0], arrays[1], arrays[3], as_numpy(radii),
                                            as_numpy(depths), width, height, tile)
            rgb, T_final, last = forward_kernel(*arrays, boxes, offsets, ids, width, height, tile,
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
        gr = np.zeros((height, width, 3)) if grad_rgb is None else as_numpy(grad_rgb).astype(np.float64)
        ga = np.zeros((height, width)) if grad_alpha is None else as_numpy(grad_alpha).astype(np.float64)
        with threads_for(arrays[0].shape[0], width * height):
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
    rgb, alpha = RasterizeCPU.apply(means2d, conics, colors, opacities, depths, radii,
                                     width, height, tile_size)
    return rgb.to(dtype), alpha.to(dtype)

"""The ``cpu`` backend without autograd (inference, evaluation): one image in four passes.

Nothing is kept for a backward, so the work is laid out for speed alone:

1. ``_project_pack``: projection, SH colour and pixel box of every Gaussian in one
   parallel loop, with the differentiable path's arithmetic (``project_one``,
   ``sh_colour``, ``pixel_box``, ``ellipse_box``), into one packed record per Gaussian;
2. ``depth_order``: one sort of (depth bits, index) keys, which is the stable depth sort
   that the tile lists need (no sort of Gaussian-tile pairs);
3. ``tile_lists``: the counting sort into front-to-back tile lists (shared with the
   differentiable path);
4. ``_composite``: ``forward_kernel``'s compositing, with the finished pixels of a tile
   kept as one bit mask per row, so that a Gaussian whose pixels have all reached the
   transmittance threshold costs one test per row; written straight into the output,
   with no record of the last contributor per pixel (only the backward needs it).

The images equal the differentiable path's forward (tested: alpha bit for bit, colours to
float rounding, since there the SH sums are PyTorch's), and that path is tested against
the plain PyTorch reference (``_torch_ref``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from ._cpu_project import camera_of, project_one, sh_colour
from ._cpu_raster import (ALPHA_CAP, ALPHA_MIN, HALF, ONE, T_MIN, cut_of_log, ellipse_box,
                          pixel_box, tile_lists, tile_order)

#: Record fields of a projected Gaussian, in ``_project_pack``'s ``rec`` [N, 10]: mean (px),
#: conic, opacity, its ``sigma_cut``, colour (3).
MX, MY, CA, CB, CC, OP, CUT, RED = 0, 1, 2, 3, 4, 5, 6, 7
#: Tiles wider than this do not fit a row of the finished-pixel mask.
MAX_TILE = 64

_ALL = np.uint64(0xFFFFFFFFFFFFFFFF)
_ONE_BIT = np.uint64(1)


@njit(parallel=True, cache=True)
def _project_pack(means, quats, scales, opacities, sh, sh_degree, V, K, campos, wf, hf,
                  width, height, eps2d, near_plane, far_plane):
    """(rec [N, 10], box [N, 4] int32, depth [N]) of every Gaussian; a Gaussian that is
    culled or covers no pixel centre gets depth +inf (and no record or box)."""
    n = means.shape[0]
    rec = np.empty((n, 10), dtype=means.dtype)
    box = np.empty((n, 4), dtype=np.int32)
    depth = np.empty(n, dtype=means.dtype)
    cam = camera_of(K, wf, hf)
    for i in prange(n):
        kept, mx, my, ca, cb, cc, tz, rx, ry, log_op = project_one(
            i, means, quats, scales, opacities, V, cam, wf, hf, eps2d, near_plane, far_plane)
        depth[i] = np.inf
        if not kept:
            continue
        cut = cut_of_log(log_op)  # sigma_cut(op), without a second log
        x0, y0, x1, y1 = pixel_box(mx, my, rx, ry, width, height)
        x0, y0, x1, y1 = ellipse_box(x0, y0, x1, y1, mx, my, ca, cb, cc, cut)
        if x0 > x1 or y0 > y1:
            continue
        rec[i, MX], rec[i, MY], rec[i, CA], rec[i, CB], rec[i, CC] = mx, my, ca, cb, cc
        rec[i, OP] = opacities[i]
        rec[i, RED], rec[i, RED + 1], rec[i, RED + 2] = sh_colour(i, means, sh, sh_degree, campos)
        rec[i, CUT] = cut
        box[i, 0], box[i, 1], box[i, 2], box[i, 3] = x0, y0, x1, y1
        depth[i] = tz
    return rec, box, depth


@njit(parallel=True, cache=True)
def _depth_keys(depth):
    """(float32 bits of depth << 32) | index: for positive depths their sort is the stable
    argsort of depth, and +inf (not visible) sorts last."""
    keys = np.empty(depth.shape[0], dtype=np.uint64)
    bits = depth.view(np.uint32)
    for i in prange(depth.shape[0]):
        keys[i] = (np.uint64(bits[i]) << np.uint64(32)) | np.uint64(i)
    return keys


def depth_order(depth: np.ndarray) -> np.ndarray:
    """Indices of the finite depths, front to back, ties by index."""
    m = int(np.count_nonzero(depth < np.inf))
    if depth.dtype != np.float32 or len(depth) >= 2**32:
        return np.argsort(depth, kind="stable")[:m]
    return (np.sort(_depth_keys(depth))[:m] & np.uint64(0xFFFFFFFF)).astype(np.int64)


@njit(cache=True, inline="always")
def _splat(rec, box, g, x0, y0, x1, y1, tile, centres, T, acc, done):
    """Gaussian g over its pixels of the tile at (x0, y0), as ``forward_kernel`` does it
    (the same arithmetic, so the same decisions); ``done[r]`` has bit c set once pixel
    (x0 + c, y0 + r) has stopped. Returns how many pixels stopped here."""
    xa, xb = max(box[g, 0], x0), min(box[g, 2], x1 - 1)
    span = (_ALL >> np.uint64(64 - (xb - xa + 1))) << np.uint64(xa - x0)
    mx, my, ca, cb, cc = rec[g, MX], rec[g, MY], rec[g, CA], rec[g, CB], rec[g, CC]
    op, cut = rec[g, OP], rec[g, CUT]
    stopped = 0
    for py in range(max(box[g, 1], y0), min(box[g, 3], y1 - 1) + 1):
        row = done[py - y0]
        if (row & span) == span:
            continue
        dy = my - centres[py]
        for px in range(xa, xb + 1):
            bit = _ONE_BIT << np.uint64(px - x0)
            if row & bit:
                continue
            dx = mx - centres[px]
            sigma = HALF * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
            if sigma < 0 or sigma > cut:
                continue
            a = min(ALPHA_CAP, op * np.exp(-sigma))
            if a < ALPHA_MIN:
                continue
            l = (py - y0) * tile + (px - x0)
            T_next = T[l] * (ONE - a)
            if T_next <= T_MIN:
                row |= bit
                stopped += 1
                continue
            w = a * T[l]
            for ch in range(3):
                acc[l, ch] += w * rec[g, RED + ch]
            T[l] = T_next
        done[py - y0] = row
    return stopped


@njit(cache=True)
def _composite_tile(rec, box, ids, k0, k1, x0, y0, x1, y1, tile, centres, rgb, alpha):
    """Tile list ``ids[k0:k1]`` front to back into the tile's pixels of rgb and alpha,
    stopping early once every pixel has."""
    T = np.ones(tile * tile, dtype=rec.dtype)
    acc = np.zeros((tile * tile, 3), dtype=rec.dtype)
    done = np.zeros(tile, dtype=np.uint64)
    n_left = (x1 - x0) * (y1 - y0)
    for k in range(k0, k1):
        if n_left == 0:
            break
        n_left -= _splat(rec, box, ids[k], x0, y0, x1, y1, tile, centres, T, acc, done)
    for py in range(y0, y1):
        for px in range(x0, x1):
            l = (py - y0) * tile + (px - x0)
            for ch in range(3):
                rgb[py, px, ch] = acc[l, ch]
            alpha[py, px] = ONE - T[l]


@njit(parallel=True, cache=True)
def _composite(rec, box, offsets, ids, width, height, tile, tiles_x, centres, rgb, alpha):
    """Every tile of the image into rgb [H, W, 3] and alpha [H, W], one tile per task."""
    n_tiles = offsets.shape[0] - 1
    perm = tile_order(n_tiles)
    for it in prange(n_tiles):
        t = perm[it]
        x0 = (t % tiles_x) * tile
        y0 = (t // tiles_x) * tile
        _composite_tile(rec, box, ids, offsets[t], offsets[t + 1], x0, y0,
                        min(x0 + tile, width), min(y0 + tile, height), tile, centres, rgb,
                        alpha)


def render_no_grad(means: np.ndarray, quats: np.ndarray, scales: np.ndarray,
                   opacities: np.ndarray, sh: np.ndarray, viewmat: np.ndarray, K: np.ndarray,
                   width: int, height: int, sh_degree: int, eps2d: float, near_plane: float,
                   far_plane: float, tile: int, rgb: np.ndarray, alpha: np.ndarray) -> None:
    """One image of Gaussians [N, ...] (one dtype, contiguous) into rgb [H, W, 3] and
    alpha [H, W]. Needs ``near_plane >= 0`` (positive depths) and ``tile <= MAX_TILE``."""
    c = means.dtype.type
    campos = np.linalg.inv(viewmat.astype(np.float64))[:3, 3].astype(means.dtype)
    rec, box, depth = _project_pack(means, quats, scales, opacities, sh, sh_degree, viewmat, K,
                                    campos, c(width), c(height), width, height, c(eps2d),
                                    c(near_plane), c(far_plane))
    tiles_x = math.ceil(width / tile)
    offsets, ids = tile_lists(depth_order(depth), box, tile, tiles_x, math.ceil(height / tile),
                              numba.get_num_threads())
    centres = (np.arange(max(width, height)) + 0.5).astype(means.dtype)
    _composite(rec, box, offsets, ids, width, height, tile, tiles_x, centres, rgb, alpha)

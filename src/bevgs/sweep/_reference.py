"""The plane sweep written plainly: one hypothesis, one cell, one sample at a time.

Slow (Python loops over frames, sources, hypotheses and cells); it exists to hold
``volume.cost_volume`` to the definition in that module's docstring. Nothing here is shared with the fast path:
the fine samples' positions, the prior's interpolation, the projection, the bilinear taps
and the ZNCC are all written out again. Use it on small crops of the grid.
"""

from __future__ import annotations

import torch

from ..frames import GEOMETRY_GRID, Grid
from .volume import DEFAULT_FINE, DEFAULT_MIN_COVERAGE, DEFAULT_WINDOW, MIN_DEPTH, VAR_EPS, CostVolume


def prior_at(prior: torch.Tensor, row: torch.Tensor, col: torch.Tensor) -> torch.Tensor:
    """The prior [nz, nx] at continuous cell coordinates row, col [n] (cell centres at
    integers): bilinear inside, linear extrapolation of the border cells outside."""
    nz, nx = prior.shape
    r0 = row.floor().long().clamp(0, nz - 2)
    c0 = col.floor().long().clamp(0, nx - 2)
    tr, tc = row - r0, col - c0
    top = prior[r0, c0] * (1 - tc) + prior[r0, c0 + 1] * tc
    bottom = prior[r0 + 1, c0] * (1 - tc) + prior[r0 + 1, c0 + 1] * tc
    return top * (1 - tr) + bottom * tr


def bilinear(image: torch.Tensor, u: torch.Tensor, v: torch.Tensor):
    """(values [n, C], seen [n]) of ``image`` [C, H, W] at pixels (u, v) [n], centres at
    integers; seen where all four taps are inside (values 0 elsewhere)."""
    C, H, W = image.shape
    seen = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    u = torch.where(seen, u, torch.zeros_like(u))
    v = torch.where(seen, v, torch.zeros_like(v))
    u0 = u.detach().floor().long().clamp(0, W - 2)
    v0 = v.detach().floor().long().clamp(0, H - 2)
    tu, tv = (u - u0)[:, None], (v - v0)[:, None]
    tap = lambda vv, uu: image[:, vv, uu].T  # noqa: E731  [n, C]
    top = tap(v0, u0) * (1 - tu) + tap(v0, u0 + 1) * tu
    bottom = tap(v0 + 1, u0) * (1 - tu) + tap(v0 + 1, u0 + 1) * tu
    return (top * (1 - tv) + bottom * tv) * seen[:, None], seen


def project(K, R, T, p):
    """Pixels (u, v) [n] and depth [n] of vertical-frame points p [n, 3] through p_cam = R p + T."""
    q = p @ R.T + T
    z = torch.where(q[:, 2] > MIN_DEPTH, q[:, 2], torch.ones_like(q[:, 2]))
    u = (K[0, 0] * q[:, 0] + K[0, 1] * q[:, 1]) / z + K[0, 2]
    v = K[1, 1] * q[:, 1] / z + K[1, 2]
    return u, v, q[:, 2]


def cost_volume_reference(reference, sources, K, R_vert2cam, source_K, source_R, source_T, prior_cm, offsets_cm,
                          grid: Grid = GEOMETRY_GRID, fine: int = DEFAULT_FINE, window: int = DEFAULT_WINDOW,
                          min_coverage: float = DEFAULT_MIN_COVERAGE, source_present=None) -> CostVolume:
    """``volume.cost_volume``, by loops over frames, sources, hypotheses and cells (same
    arguments and result); each cell's window samples are a vector."""
    B, C = reference.shape[:2]
    S, D = len(sources), offsets_cm.numel()
    h = grid.cell / fine  # fine sample spacing (m)
    r = (window - 1) // 2
    score = reference.new_zeros(B, S, D, grid.nz, grid.nx)
    energy = reference.new_zeros(B, S, D, grid.nz, grid.nx)
    valid = torch.zeros(B, S, D, grid.nz, grid.nx, dtype=torch.bool)
    shift = reference.mean(dim=(2, 3)).detach()  # [B, C], as the fast path (ZNCC ignores it)
    n_window = (window * fine) ** 2
    for bi in range(B):
        ref = reference[bi] - shift[bi][:, None, None]
        for s in range(S):
            if source_present is not None and not bool(source_present[bi, s]):
                continue
            src = sources[s][bi] - shift[bi][:, None, None]
            R_s = source_R[bi, s] @ R_vert2cam[bi]
            for d in range(D):
                for i in range(grid.nz):
                    for j in range(grid.nx):
                        # the window's fine samples: cells i-r .. i+r, j-r .. j+r, fine x fine each
                        fi = torch.arange((i - r) * fine, (i + r + 1) * fine, dtype=reference.dtype)
                        fj = torch.arange((j - r) * fine, (j + r + 1) * fine, dtype=reference.dtype)
                        fi, fj = (t.reshape(-1) for t in torch.meshgrid(fi, fj, indexing="ij"))
                        xs = grid.x_min + (fj + 0.5) * h
                        zs = grid.z_max - (fi + 0.5) * h
                        elev = prior_at(prior_cm[bi], (fi + 0.5) / fine - 0.5, (fj + 0.5) / fine - 0.5) + offsets_cm[d]
                        p = torch.stack([xs, (110.0 - elev) / 100.0, zs], dim=-1)
                        ua, va, za = project(K[bi], R_vert2cam[bi], torch.zeros_like(source_T[bi, s]), p)
                        ub, vb, zb = project(source_K[bi, s], R_s, source_T[bi, s], p)
                        a, seen_a = bilinear(ref, ua, va)
                        b, seen_b = bilinear(src, ub, vb)
                        both = seen_a & seen_b & (za > MIN_DEPTH) & (zb > MIN_DEPTH)
                        if int(both.sum()) == 0 or int(both.sum()) / n_window < min_coverage - 1e-6:
                            continue
                        A, Bm = a[both], b[both]  # [n, C]
                        da, db = A - A.mean(0), Bm - Bm.mean(0)
                        cov = (da * db).mean(0).sum()
                        var_a, var_b = (da ** 2).mean(0).sum(), (db ** 2).mean(0).sum()
                        e = torch.sqrt(var_a * var_b + VAR_EPS)
                        energy[bi, s, d, i, j] = e
                        score[bi, s, d, i, j] = cov / e
                        valid[bi, s, d, i, j] = True
    return CostVolume(score, valid, offsets_cm, energy)

"""The plane-sweep score volume in BEV (the fast path; ``_reference`` is the plain one).

A hypothesis d of a cell is the point at elevation ``prior + offsets_cm[d]`` over each of
the cell's ``fine x fine`` BEV samples (the geometry grid refined by ``Grid.refined``; the
prior is upsampled bilinearly, extended linearly past the grid's edge, so a plane stays a
plane). Each sample is projected into the reference camera (``R_vert2cam``, ``K``) and
into each source camera (``p_src = R p_ref + T`` with ``p_ref`` the point in the reference
camera frame, and the source's K) and the images (or feature maps) are sampled there
bilinearly. A sample counts where both views see it: in front of both cameras by
``MIN_DEPTH`` and inside both images with its four bilinear taps (0 <= u <= W - 1,
0 <= v <= H - 1). The score of a cell is the ZNCC of the two views' samples over the
``window x window`` cells around it (all channels together: the channels' covariances
summed over the square root of their summed variances), over the samples both see; a
cell is valid where they cover at least ``min_coverage`` of its window.

Everything is torch, differentiable in the images, the poses and the prior. The box sums
are average pools over the fine grid; hypotheses go through in chunks to bound memory.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..frames import GEOMETRY_GRID, Grid, elevation_to_y

#: Samples closer than this to a camera (m, along its optical axis) are not projected.
MIN_DEPTH = 0.1
#: BEV samples per cell and axis: 0.75 cm on the 3 cm geometry grid, as the texture grid.
DEFAULT_FINE = 4
#: ZNCC window side in cells (odd).
DEFAULT_WINDOW = 3
#: Share of a window's samples both views must see for its cell to be scored.
DEFAULT_MIN_COVERAGE = 0.75
#: Added to the product of the two variances (image units squared, squared): a flat patch
#: (std below ~3e-3 of the range in both views) scores ~0, not noise.
VAR_EPS = 1e-10


@dataclass
class CostVolume:
    """What the sweep gives.

    ``score`` [B, S, D, nz, nx]: ZNCC in [-1, 1] of the reference and source ``s`` at
    hypothesis ``d`` (higher is a better match); 0 where not ``valid``.
    ``valid`` [B, S, D, nz, nx] bool: both views see the cell's window at that hypothesis.
    ``offsets_cm`` [D]: the hypotheses, cm above the prior.
    ``energy`` [B, S, D, nz, nx]: sqrt(var_ref var_src) of the window's samples (summed over
    the channels; image units squared): how much texture the score rests on (0 where not
    ``valid``). A ZNCC of flat patches is noise; this says which scores to trust.
    """

    score: torch.Tensor
    valid: torch.Tensor
    offsets_cm: torch.Tensor
    energy: torch.Tensor | None = None


def check_window(window: int) -> int:
    if int(window) != window or window < 1 or window % 2 == 0:
        raise ValueError(f"the ZNCC window is a side in cells and must be odd and >= 1, got {window}")
    return int(window)


def fine_grid(grid: Grid, fine: int, margin: int = 0) -> Grid:
    """``grid`` refined ``fine`` times per axis (``Grid.refined``), extended by ``margin``
    coarse cells on every side (the samples a border cell's window reaches)."""
    g = grid.refined(fine)
    return Grid(g.x_min - margin * grid.cell, g.z_min - margin * grid.cell, g.cell, g.nx + 2 * margin * fine,
                g.nz + 2 * margin * fine)


def _extend_linearly(p: torch.Tensor, k: int, dim: int) -> torch.Tensor:
    """``p`` with ``k`` more entries on both ends of ``dim``, continuing its first and last steps."""
    n = p.shape[dim]
    if n < 2:
        raise ValueError("the prior needs at least 2 cells along each axis")
    steps = torch.arange(1, k + 1, dtype=p.dtype, device=p.device)
    shape = [1] * p.dim()
    shape[dim] = k
    first, second = p.narrow(dim, 0, 1), p.narrow(dim, 1, 1)
    last, before = p.narrow(dim, n - 1, 1), p.narrow(dim, n - 2, 1)
    head = first - steps.flip(0).view(shape) * (second - first)
    tail = last + steps.view(shape) * (last - before)
    return torch.cat([head, p, tail], dim=dim)


def fine_prior(prior_cm: torch.Tensor, fine: int, margin: int = 0) -> torch.Tensor:
    """[B, nz, nx] cm -> [B, (nz + 2 margin) fine, (nx + 2 margin) fine] cm at the samples of
    ``fine_grid(grid, fine, margin)``: bilinear between cell centres, linear past them."""
    p = _extend_linearly(_extend_linearly(prior_cm, margin + 1, 1), margin + 1, 2)
    up = F.interpolate(p[:, None], scale_factor=fine, mode="bilinear", align_corners=False)[:, 0]
    return up[:, fine:-fine, fine:-fine]


def sample_view(image: torch.Tensor, K: torch.Tensor, R: torch.Tensor, T: torch.Tensor,
                points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear samples of ``image`` [B, C, H, W] where points [B, N, 3] (vertical frame)
    project through p_cam = R p + T (R [B, 3, 3], T [B, 3]) and K [B, 3, 3].

    Returns (values [B, C, N], valid [B, N]): valid where the point lies ``MIN_DEPTH`` in
    front of the camera and its four taps are inside the image; values are 0 elsewhere.
    """
    p = torch.einsum("bij,bnj->bin", R, points) + T[..., None]  # [B, 3, N]
    return _sample_camera(image, K, p)


def _sample_camera(image: torch.Tensor, K: torch.Tensor, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``sample_view`` of camera-frame points p [B, 3, *P] -> (values [B, C, *P], valid [B, *P])."""
    B, C, H, W = image.shape
    shape = p.shape[2:]
    p = p.reshape(B, 3, -1)
    z = p[:, 2]
    zs = torch.where(z > MIN_DEPTH, z, torch.ones_like(z))
    u = (K[:, 0, 0, None] * p[:, 0] + K[:, 0, 1, None] * p[:, 1]) / zs + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * p[:, 1] / zs + K[:, 1, 2, None]
    valid = (z > MIN_DEPTH) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    # align_corners=True: -1 and +1 are the centres of the first and last pixels
    grid = torch.stack([2 * u / max(W - 1, 1) - 1, 2 * v / max(H - 1, 1) - 1], dim=-1)
    grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))
    out = F.grid_sample(image, grid[:, None].to(image.dtype), mode="bilinear", padding_mode="zeros",
                        align_corners=True)[:, :, 0]
    out = out * valid[:, None].to(out.dtype)
    return out.reshape(B, C, *shape), valid.reshape(B, *shape)


def _box_zncc(a, b, m, window: int, fine: int, min_coverage: float):
    """ZNCC over each cell's window: a, b [B, C, d, Hf, Wf] samples (0 where ``m`` is 0), m
    [B, d, Hf, Wf] float mask on the margin-extended fine grid -> (score [B, d, nz, nx], valid,
    energy).

    The window means are taken in two steps, the same numbers as one w f x w f pool: each
    cell's fine x fine samples, then the w x w cells around each cell."""
    B, C, d, Hf, Wf = a.shape

    def mean(t):  # [B, *c, Hf, Wf] -> [B, *c, nz, nx]: the window means
        cells = F.avg_pool2d(t.reshape(B, -1, Hf, Wf), fine, stride=fine)
        out = F.avg_pool2d(cells, window, stride=1) if window > 1 else cells
        return out.reshape(*t.shape[:-2], *out.shape[-2:])

    cover = mean(m)
    w = cover.clamp_min(1e-12)[:, None]
    mu_a, mu_b, e_aa, e_bb, e_ab = (mean(t) / w for t in (a, b, a * a, b * b, a * b))
    cov = (e_ab - mu_a * mu_b).sum(1)
    var_a = (e_aa - mu_a ** 2).sum(1).clamp_min(0)
    var_b = (e_bb - mu_b ** 2).sum(1).clamp_min(0)
    valid = cover >= min_coverage - 1e-6
    energy = torch.sqrt(var_a * var_b + VAR_EPS)
    zero = torch.zeros_like(cov)
    return torch.where(valid, cov / energy, zero), valid, torch.where(valid, energy, zero)


def cost_volume(
    reference: torch.Tensor,  # [B, C, H, W] image or features of the reference (left) view
    sources,  # sequence of S tensors [B, C, H_s, W_s]: the source views' images or features
    K: torch.Tensor,  # [B, 3, 3] intrinsics of ``reference`` (its size)
    R_vert2cam: torch.Tensor,  # [B, 3, 3] vertical frame -> reference camera
    source_K: torch.Tensor,  # [B, S, 3, 3] intrinsics of each source (its size)
    source_R: torch.Tensor,  # [B, S, 3, 3] reference camera -> source camera: p_s = R p + T
    source_T: torch.Tensor,  # [B, S, 3] m
    prior_cm: torch.Tensor,  # [B, nz, nx] elevation (cm) the hypotheses are offsets from
    offsets_cm: torch.Tensor,  # [D] cm, the height hypotheses above the prior
    grid: Grid = GEOMETRY_GRID,
    fine: int = DEFAULT_FINE,
    window: int = DEFAULT_WINDOW,
    min_coverage: float = DEFAULT_MIN_COVERAGE,
    source_present: torch.Tensor | None = None,  # [B, S] bool: False where a frame lacks that source
    chunk: int = 4,
) -> CostVolume:
    """The plane-sweep score of every (source, hypothesis, cell) of ``grid``: see the module
    docstring. Returns a ``CostVolume`` (score [B, S, D, nz, nx], valid, offsets_cm)."""
    window = check_window(window)
    B, C = reference.shape[:2]
    S = len(sources)
    if prior_cm.shape != (B, *grid.shape):
        raise ValueError(f"prior must be [B={B}, {grid.nz}, {grid.nx}] cm, got {tuple(prior_cm.shape)}")
    for name, t, shape in (("K", K, (B, 3, 3)), ("R_vert2cam", R_vert2cam, (B, 3, 3)),
                           ("source_K", source_K, (B, S, 3, 3)), ("source_R", source_R, (B, S, 3, 3)),
                           ("source_T", source_T, (B, S, 3))):
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must be {list(shape)}, got {list(t.shape)}")
    for s, src in enumerate(sources):
        if src.dim() != 4 or src.shape[:2] != (B, C):
            raise ValueError(f"source {s} must be [B={B}, C={C}, H, W] like the reference, got {tuple(src.shape)}")
    offsets_cm = offsets_cm.reshape(-1).to(prior_cm)
    D = offsets_cm.numel()
    dtype = reference.dtype
    margin = (window - 1) // 2
    fg = fine_grid(grid, fine, margin)
    prior_f = fine_prior(prior_cm, fine, margin)  # [B, Hf, Wf]
    x = torch.as_tensor(fg.x_centres(), device=prior_f.device)
    z = torch.as_tensor(fg.z_centres(), device=prior_f.device)
    Hf, Wf = fg.shape
    # mean-free inputs keep the box sums' cancellation small (ZNCC ignores the shift)
    shift = reference.mean(dim=(2, 3), keepdim=True).detach()
    ref = reference - shift
    srcs = [src - shift for src in sources]
    R_s = source_R.to(dtype) @ R_vert2cam.to(dtype)[:, None]  # [B, S, 3, 3] vertical frame -> source camera
    T_s = source_T.to(dtype)
    # p_cam = R (x, y, z) + T = (R_x x + R_z z + T) + R_y y: the part without y once per camera
    x, z = x.to(dtype).view(1, 1, 1, Wf), z.to(dtype).view(1, 1, Hf, 1)
    R_ref = R_vert2cam.to(dtype)
    flat = lambda R3, T3: (R3[:, :, 0, None, None] * x[0] + R3[:, :, 2, None, None] * z[0]  # noqa: E731
                           + T3[:, :, None, None])  # [B, 3, Hf, Wf]
    base_ref = flat(R_ref, torch.zeros_like(T_s[:, 0]))
    base_src = [flat(R_s[:, s], T_s[:, s]) for s in range(S)]
    K, source_K = K.to(dtype), source_K.to(dtype)
    scores, valids, energies = [], [], []
    for lo in range(0, D, chunk):
        off = offsets_cm[lo:lo + chunk]
        d = off.numel()
        y = elevation_to_y(prior_f[:, None] + off.view(1, d, 1, 1)).to(dtype)  # [B, d, Hf, Wf]
        p = base_ref[:, :, None] + R_ref[:, :, 1, None, None, None] * y[:, None]  # [B, 3, d, Hf, Wf]
        a, va = _sample_camera(ref, K, p)  # [B, C, d, Hf, Wf], [B, d, Hf, Wf]
        per_source_s, per_source_v, per_source_e = [], [], []
        for s, src in enumerate(srcs):
            p = base_src[s][:, :, None] + R_s[:, s, :, 1, None, None, None] * y[:, None]
            b, vb = _sample_camera(src, source_K[:, s], p)
            m = (va & vb).to(dtype)
            # each view is 0 where it misses; zero the other where one misses
            sc, ok, en = _box_zncc(a * m[:, None], b * m[:, None], m, window, fine, min_coverage)
            per_source_s.append(sc)
            per_source_v.append(ok)
            per_source_e.append(en)
        scores.append(torch.stack(per_source_s, 1))
        valids.append(torch.stack(per_source_v, 1))
        energies.append(torch.stack(per_source_e, 1))
    score, valid, energy = torch.cat(scores, 2), torch.cat(valids, 2), torch.cat(energies, 2)
    if source_present is not None:
        present = source_present.to(torch.bool).reshape(B, S, 1, 1, 1)
        valid = valid & present
        score = score * present.to(score.dtype)
        energy = energy * present.to(energy.dtype)
    return CostVolume(score, valid, offsets_cm, energy)

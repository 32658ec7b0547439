"""The road's shape about its plane, aligned directly on the images: heights on a coarse grid
of nodes, smooth, found by regularised Gauss-Newton on the photometric error.

Once the plane is known (``direct.align_plane``), each reference pixel that sees the grid
has a road point on it. The surface is the plane plus a relief, bilinear between nodes every
``node`` cells of the BEV grid (4 cells: 12 cm; a pothole or a hump spans a few). Each
pixel's road point is where its ray meets that surface (``surface_depth``): a road is seen at
grazing angles, so 1 cm of relief moves the point 2-6 cm along the ray, and the point takes
the relief of where it lands, not of where the ray meets the plane. A node's height moves the
points around it along their rays, and so their positions in each source view. The heights
minimise

    sum over pixels of huber(source(warp) - reference)  +  lam * sd^2 * |grad h|^2  +  ridge

with the robust sd of the residuals, so ``lam`` is a ratio (smoothness against the
residuals' scale), and a small ridge towards the plane (``RIDGE``) that keeps nodes no
pixel sees at the plane. The normal matrix is dense over the nodes (at most a few hundred),
assembled from each pixel's four nodes. ``sd_cm`` is the relief's sd per cell from the
diagonal of its inverse, scaled like the plane's (``direct.SD_SCALE``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

from ..frames import GEOMETRY_GRID, REF_PLANE_Y
from . import direct as D
from .planes import plane_fit, plane_map

#: Node spacing in cells, smoothness weight and pyramid level (downsampling) of the relief,
#: chosen on the tuning split (``data/tx_tune``, 30 frames, ``right``, each road point where
#: its ray meets the surface): with 4 / 1.0 / 2 the relief gain is 0.39 and its correlation
#: 0.66, and the AAE of plane + relief 0.424 cm against 0.589 for the plane alone. A weight of
#: 0.3 gives gain 0.47 at 0.488 cm, 2.0 gives 0.35 at 0.413 cm; 3 cells or the full
#: resolution did not do better (full resolution: 0.488 cm, gain 0.43).
NODE_CELLS = 4
SMOOTHNESS = 1.0
LEVEL = 2
ITERATIONS = 6
#: Ridge towards the plane, as a share of the smoothness weight.
RIDGE = 1e-3
#: The temporal views whose relief joins the stereo partner's (``align_relief_views``), and the
#: factor on their relief sd. ``next`` sees the road ahead finer than the reference and with five
#: times the stereo parallax; its relief, less its own plane (what is left of the INS's pose error
#: bends it), joins ``right``'s where it sees. On the tuning split (``data/tx_tune``, 30 frames,
#: RTK INS, no learning) ``right`` + ``next`` at 2.0 gave AAE 0.422 against 0.424 cm and plane-free
#: 0.320 against 0.338 (1.0: 0.465; 4.0, its plane kept: 0.422 / 0.328), on a check set (seed 9303,
#: 18 frames) 0.386 against 0.407 with RTK records and 0.363 against 0.388 with exact ones.
#: With the shipped model and its relief mixed in, 1.5 / 2.0 / 3.0 gave 0.3920 / 0.3911 / 0.3918 cm
#: on the tuning split. ``prev`` sees it coarser, and joined so it made the tuning split worse
#: (0.456 cm). With the temporal pose held by its prior (``free_pose.POSE_PRIOR_SD``) and the shipped
#: relief head, ``right,next`` on the tuning split gave 0.2899 / 0.2657 / 0.2561 / 0.2519 / 0.2533
#: / 0.2559 cm at 1.0 / 1.5 / 2.0 / 3.0 / 4.5 / 7.0 (``right`` alone: 0.260), and 3.0 on the test
#: split 0.2498 against 0.2507 at 2.0 (``right,prev,next``: 0.2444 against 0.2460).
JOINING_TEMPORAL = ("next",)
JOINING_SD_FACTOR = 3.0
#: Newton steps of each ray's intersection with the surface, the least share of the plane's
#: slope along the ray a step may use, and how far off the surface (m) a ray may end and
#: still hit it (``surface_depth``).
INTERSECT_STEPS = 3
MIN_SLOPE_SHARE = 0.3
INTERSECT_TOLERANCE_M = 1e-3


@dataclass
class Relief:
    """The relief of each frame about its plane; all [B, nz, nx] float64 cm."""

    relief_cm: torch.Tensor  # zeros where not found
    sd_cm: torch.Tensor  # inf where not found
    found: torch.Tensor  # [B] bool


def node_shape(grid=GEOMETRY_GRID, node: int = NODE_CELLS) -> tuple[int, int]:
    """(rows, columns) of the node grid: a node every ``node`` cells, both edges included."""
    return (grid.nz + node - 1) // node + 1, (grid.nx + node - 1) // node + 1


def node_weights(x: torch.Tensor, z: torch.Tensor, grid=GEOMETRY_GRID, node: int = NODE_CELLS,
                 slopes: bool = False):
    """(index [N, 4], weight [N, 4]) of the bilinear nodes of points (x, z in m); node (0, 0)
    at the grid's far left corner (x_min, z_max), as row 0 of the grid is the far edge. With
    ``slopes``, also (d weight / d x, d weight / d z) [N, 4] (per m): the bilinear surface's
    slope is their product with its four nodes' heights."""
    rows, cols = node_shape(grid, node)
    span = grid.cell * node
    fx = (x - grid.x_min) / span
    fz = (grid.z_max - z) / span
    ix = fx.floor().clamp(0, cols - 2)
    iz = fz.floor().clamp(0, rows - 2)
    tx, tz = (fx - ix).clamp(0, 1), (fz - iz).clamp(0, 1)
    ix, iz = ix.long(), iz.long()
    index = torch.stack([iz * cols + ix, iz * cols + ix + 1, (iz + 1) * cols + ix, (iz + 1) * cols + ix + 1], 1)
    weight = torch.stack([(1 - tz) * (1 - tx), (1 - tz) * tx, tz * (1 - tx), tz * tx], 1)
    if not slopes:
        return index, weight
    dx = torch.stack([-(1 - tz), 1 - tz, -tz, tz], 1) / span
    dz = -torch.stack([-(1 - tx), -tx, 1 - tx, tx], 1) / span  # z runs against the rows
    return index, weight, dx, dz


def smoothness(rows: int, cols: int, dtype=torch.float64) -> torch.Tensor:
    """[n, n] DᵀD of the first differences between neighbouring nodes (n = rows * cols): the
    grid graph's Laplacian (each node's count of neighbours on the diagonal, -1 between
    neighbours). A new tensor on each call; ``_smoothness`` keeps one per grid."""
    ids = torch.arange(rows * cols).view(rows, cols)
    a = torch.cat([ids[:, :-1].reshape(-1), ids[:-1].reshape(-1)])
    b = torch.cat([ids[:, 1:].reshape(-1), ids[1:].reshape(-1)])
    L = torch.zeros(rows * cols, rows * cols, dtype=dtype)
    L[a, b] = -1.0
    L[b, a] = -1.0
    L.diagonal().copy_(-L.sum(1))
    return L


@functools.lru_cache(maxsize=8)
def _smoothness(rows: int, cols: int) -> torch.Tensor:
    """``smoothness(rows, cols)``, made once per node grid (read only)."""
    return smoothness(rows, cols)


def cell_map(h: torch.Tensor, grid=GEOMETRY_GRID, node: int = NODE_CELLS) -> torch.Tensor:
    """[nz, nx] the node heights h [n] at the grid's cell centres (bilinear)."""
    x, z = (torch.as_tensor(v, dtype=h.dtype, device=h.device) for v in grid.centres())
    index, weight = node_weights(x.reshape(-1), z.reshape(-1), grid, node)
    return (weight * h[index]).sum(1).view(grid.shape)


def align_relief(reference: torch.Tensor, sources: list, K: torch.Tensor, R_vert2cam: torch.Tensor,
                 R: torch.Tensor, T: torch.Tensor, present: torch.Tensor, plane: torch.Tensor,
                 found: torch.Tensor, pose: torch.Tensor | None = None, grid=GEOMETRY_GRID, node: int = NODE_CELLS,
                 lam: float = SMOOTHNESS, level: int = LEVEL, iterations: int = ITERATIONS,
                 huber: float = D.HUBER) -> Relief:
    """The relief about each frame's ``plane`` [B, 3] (found: [B] bool) from the views, with
    the pose corrections the plane was aligned with (``DirectPlane.pose`` [B, S, 3]: each free
    view's height, heading and lateral position; NaN, or None, for none); the other arguments as
    ``direct.align_plane``'s."""
    B = reference.shape[0]
    reliefs, sds, ok = [], [], []
    for i in range(B):
        use = [s for s in range(len(sources)) if bool(present[i, s])]
        out = None
        if use and bool(found[i]):
            corr = [pose[i, s].double() if pose is not None and bool(torch.isfinite(pose[i, s]).all()) else None
                    for s in use]
            out = _relief_one(D.grey(reference[i:i + 1]), [D.grey(sources[s][i:i + 1]) for s in use], K[i].double(),
                              R_vert2cam[i].double(), [(R[i, s].double(), T[i, s].double()) for s in use],
                              plane[i].double(), corr, grid, node, lam, level, iterations, huber)
        if out is None:
            reliefs.append(torch.zeros(grid.shape, dtype=torch.float64))
            sds.append(torch.full(grid.shape, float("inf"), dtype=torch.float64))
        else:
            reliefs.append(out[0])
            sds.append(out[1])
        ok.append(out is not None)
    dev = reference.device
    return Relief(torch.stack(reliefs).to(dev), torch.stack(sds).to(dev), torch.tensor(ok, device=dev))


def align_relief_views(reference, sources, K, R_vert2cam, R, T, present, plane, found, pose, temporal,
                       joining=None, **options) -> Relief:
    """``align_relief`` over each source alone, the reliefs combined per cell by their inverse
    variances (a ``temporal`` source's sd times ``direct.TEMPORAL_SD_FACTOR``), as
    ``direct.align_views`` combines the planes. A temporal view's leftover pose error bends its
    relief: where a frame has its right view, the temporal ones are left out of its relief (on
    20 test frames, ``right,prev``: 0.445 cm AAE with them, 0.407 with ``right`` alone, 0.600
    aligned jointly), except those ``joining`` ([S] bool, the sources in ``JOINING_TEMPORAL``):
    their relief less its own plane (inverse-variance weighted least squares, ``detrended``)
    joins, its sd times ``JOINING_SD_FACTOR``."""
    stereo = torch.tensor([not t for t in temporal], dtype=torch.bool, device=present.device)
    joins = torch.tensor([bool(j) and t for j, t in zip(joining or [False] * len(temporal), temporal)],
                         dtype=torch.bool, device=present.device)
    has_stereo = (present & stereo).any(1, keepdim=True)
    present = present & (stereo | ~has_stereo | joins)
    if len(sources) == 1:
        return align_relief(reference, sources, K, R_vert2cam, R, T, present, plane, found, pose, **options)
    parts = [align_relief(reference, [sources[s]], K, R_vert2cam, R[:, s:s + 1], T[:, s:s + 1], present[:, s:s + 1],
                          plane, found, pose[:, s:s + 1], **options) for s in range(len(sources))]
    weights, reliefs = [], []
    for s, p in enumerate(parts):
        joined = joins[s] & has_stereo[:, 0]  # [B]: frames this view joins a stereo relief in
        factor = torch.where(joined, JOINING_SD_FACTOR, D.TEMPORAL_SD_FACTOR if temporal[s] else 1.0)
        factor = factor.to(p.sd_cm.dtype).view(-1, 1, 1)
        w = torch.where(p.found.view(-1, 1, 1), (p.sd_cm * factor).clamp_min(1e-6) ** -2, torch.zeros_like(p.sd_cm))
        weights.append(w)
        if bool(joined.any()):
            own_plane_out = detrended(p.relief_cm, w, options.get("grid", GEOMETRY_GRID))
            reliefs.append(torch.where(joined.view(-1, 1, 1), own_plane_out, p.relief_cm))
        else:
            reliefs.append(p.relief_cm)
    w = torch.stack(weights)
    total = w.sum(0)
    relief = (w * torch.stack(reliefs)).sum(0) / total.clamp_min(1e-12)
    ok = total > 0
    return Relief(torch.where(ok, relief, torch.zeros_like(relief)),
                  torch.where(ok, total.clamp_min(1e-12) ** -0.5, torch.full_like(relief, float("inf"))),
                  torch.stack([p.found for p in parts]).any(0))


def detrended(relief: torch.Tensor, weight: torch.Tensor, grid=GEOMETRY_GRID) -> torch.Tensor:
    """[B, nz, nx] ``relief`` less its plane a + b x + c z fitted by least squares with the
    per-cell ``weight`` [B, nz, nx] (``planes.plane_fit``; frames with no weight are returned
    as they are)."""
    return relief - plane_map(plane_fit(relief, weight, grid), grid).to(relief.dtype)


def _relief_one(reference, sources, K, R_vert2cam, poses, plane, corrections, grid, node, lam, level, iterations,
                huber):
    """(relief [nz, nx], sd [nz, nx]) of one frame, or None where too few pixels are seen;
    ``corrections``: per source its (height, heading, lateral) correction, or None."""
    theta = torch.cat([plane] + [c for c in corrections if c is not None])
    lv = D.PixelLevel(reference, sources, K, R_vert2cam, poses, plane, level, grid,
                      free=[c is not None for c in corrections], theta=theta)
    rows, cols = node_shape(grid, node)
    n = rows * cols
    L = _smoothness(rows, cols).to(K.device)
    h = torch.zeros(n, dtype=torch.float64, device=K.device)
    N = sd = t = None
    for _ in range(iterations):  # each iteration's hits start from the last's
        r, J, idx, wts, t = _node_residuals(lv, theta, h, grid, node, t)
        if r.numel() * level * level < D.MIN_PIXELS:
            return None
        sd = 1.4826 * r.abs().median().clamp_min(1e-12)
        w = torch.clamp(huber * sd / r.abs().clamp_min(1e-12), max=1.0)
        Jn = wts * J[:, None]  # [M, 4]: d r / d h of each pixel's four nodes
        N = torch.zeros(n, n, dtype=torch.float64, device=K.device)
        g = torch.zeros(n, dtype=torch.float64, device=K.device)
        g.index_put_((idx.reshape(-1),), ((w * r)[:, None] * Jn).reshape(-1), accumulate=True)
        N.index_put_((idx[:, :, None].expand(-1, 4, 4).reshape(-1), idx[:, None, :].expand(-1, 4, 4).reshape(-1)),
                     (w[:, None, None] * Jn[:, :, None] * Jn[:, None, :]).reshape(-1), accumulate=True)
        reg = lam * float(sd) ** 2 * (L + RIDGE * torch.eye(n, dtype=torch.float64, device=K.device))
        chol = torch.linalg.cholesky(N + reg)  # symmetric positive definite: the ridge keeps it so
        step = -torch.cholesky_solve((g + reg @ h)[:, None], chol)[:, 0]
        h = h + step
        if float(step.abs().max()) < D.TOLERANCE:
            break
    cov = (D.SD_SCALE * float(sd)) ** 2 * torch.cholesky_inverse(chol)
    x, z = (torch.as_tensor(v, dtype=torch.float64, device=K.device) for v in grid.centres())
    ci, cw = node_weights(x.reshape(-1), z.reshape(-1), grid, node)
    var = torch.einsum("pa,pab,pb->p", cw, cov[ci[:, :, None], ci[:, None, :]], cw)
    return cell_map(h, grid, node), var.clamp_min(0).sqrt().view(grid.shape)


def surface_depth(rays: torch.Tensor, plane: torch.Tensor, h: torch.Tensor, grid=GEOMETRY_GRID,
                  node: int = NODE_CELLS, steps: int = INTERSECT_STEPS, start: torch.Tensor | None = None):
    """Where each vertical-frame ray [N, 3] meets the plane (a, b, c) raised by the relief on
    the nodes h [n] (cm): (t [N], the point's node index [N, 4] and weights [N, 4], d t / d
    elevation there [N]), NaN t where it misses.

    The relief moves the point along the ray, not up from where the ray meets the plane: at the
    grazing angles a road is seen at (the ray drops 0.16-0.5 m per m), 1 cm of relief moves the
    hit 2-6 cm along the road. Newton on the height of the ray above the surface, from
    ``start`` (t [N], the hits of the last relief; NaN: none) or the plane's hit, the slope of
    that height along the ray kept at ``MIN_SLOPE_SHARE`` of the plane's at least (where the
    surface rises as steeply as the ray drops, a step would run away); a ray still
    ``INTERSECT_TOLERANCE_M`` off the surface after them (it grazes a slope steeper than
    itself) has no hit."""
    p0 = REF_PLANE_Y - plane[0] / 100.0
    den = rays[:, 1] + plane[1] / 100.0 * rays[:, 0] + plane[2] / 100.0 * rays[:, 2]
    ok = den > 1e-9
    t = torch.where(ok, p0 / den, torch.full_like(den, float("nan")))
    ok = ok & (t > 0)
    if start is not None:
        t = torch.where(torch.isfinite(start), start, t)
    for k in range(steps + 1):
        pts = t[:, None] * rays
        index, weight, dx, dz = node_weights(pts[:, 0], pts[:, 2], grid, node, slopes=True)
        hn = h[index]
        # f(t): the ray's y less the surface's y under it (m; y down), t den - p0 + relief / 100
        slope = den + ((dx * hn).sum(1) * rays[:, 0] + (dz * hn).sum(1) * rays[:, 2]) / 100.0
        slope = torch.maximum(slope, MIN_SLOPE_SHARE * den)
        f = t * den - p0 + (weight * hn).sum(1) / 100.0
        if k == steps:
            break
        t = t - f / slope
    ok = ok & (t > 0) & (f.abs() < INTERSECT_TOLERANCE_M)  # not met: the ray grazes a slope, no single hit
    t = torch.where(ok, t, torch.full_like(t, float("nan")))
    return t, index, weight, -1.0 / (100.0 * slope)


def _node_residuals(lv, theta, h, grid, node, start=None):
    """(residuals [M], d r / d elevation [M], node index [M, 4], node weight [M, 4], the rays'
    depths t [N]) over the views of level ``lv`` (``PixelLevel.view_terms``), each pixel's road
    point where its ray meets the plane ``theta[:3]`` raised by the relief h (``surface_depth``
    from ``start``)."""
    t, index, weight, dt = surface_depth(lv.rays, theta[:3], h, grid, node, start=start)
    res, jac, idx, wts = [], [], [], []
    for seen, r, dr_dt, _, _ in lv.view_terms(t, theta):
        J = dr_dt * dt
        keep = seen & torch.isfinite(J)
        res.append(r[keep])
        jac.append(J[keep])
        idx.append(index[keep])
        wts.append(weight[keep])
    return torch.cat(res), torch.cat(jac), torch.cat(idx), torch.cat(wts), t

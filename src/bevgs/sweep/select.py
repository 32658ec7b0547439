"""From a score volume to heights: sources combined, winner-take-all, sub-hypothesis
refinement, confidence and an uncertainty in cm (the no-learning baseline's read-out).

* ``combine_sources``: a source counts at a cell where it scores every hypothesis there;
  the combined score is the mean over the sources that count (0 where none does), each
  weighted by its texture energy there (``CostVolume.energy``) where the volume has it;
  ``weight`` [B, nz, nx] is their summed energy.
* ``fit_plane``: the plane a + b x + c z (about the grid's centre, cm above the prior) whose
  hypotheses score best over the whole grid, each cell weighted (by its energy squared in
  the baseline: a flat patch's ZNCC is noise): a search on nested grids of the three
  parameters, and the plane's sd per cell from the objective's curvature there.
* ``select_heights``: the best hypothesis, moved by the vertex of the parabola through it
  and its two neighbours (at most half a step; none at the ends of the range), and

  - ``peak``: the best combined score (ZNCC);
  - ``confidence``: the peak less the best score farther than ``exclusion`` steps from it
    (a second, separate match lowers it; a flat curve gives ~0);
  - ``spread_cm``: the std (cm) of softmax(score / ``temperature``) over the hypotheses,
    the score's own spread in height: wide for a flat or two-peaked curve, narrow for one
    sharp match.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .volume import CostVolume

#: Hypotheses on either side of the peak left out of the confidence's second-best.
DEFAULT_EXCLUSION = 2
#: Temperature (ZNCC units) of the softmax whose std is ``spread_cm``.
DEFAULT_TEMPERATURE = 0.02


@dataclass
class SweepEstimate:
    """Per-cell read-out of a combined score volume; all [B, nz, nx]."""

    offset_cm: torch.Tensor  # refined height above the prior (cm); 0 where not ``seen``
    seen: torch.Tensor  # bool: at least one source scores every hypothesis of the cell
    peak: torch.Tensor  # best combined ZNCC
    confidence: torch.Tensor  # peak less the best score outside its neighbourhood (ZNCC)
    spread_cm: torch.Tensor  # std (cm) of softmax(score / temperature) over the hypotheses
    n_sources: torch.Tensor  # int: sources that score the cell


def combine_sources(volume: CostVolume, weighted: bool = True):
    """(score [B, D, nz, nx], seen [B, nz, nx], n_sources [B, nz, nx], weight [B, nz, nx]) of a
    ``CostVolume``: the mean over the sources that score the cell at every hypothesis, each
    weighted by its energy (mean over the hypotheses) when ``weighted`` and the volume has it
    (``weight`` is then their summed energy, else their count)."""
    usable = volume.valid.all(dim=2)  # [B, S, nz, nx]
    n = usable.sum(1)
    w = usable.to(volume.score.dtype)
    if weighted and volume.energy is not None:
        w = w * volume.energy.mean(2)
    total = (volume.score * w[:, :, None]).sum(1)
    weight = w.sum(1)
    score = total / weight.clamp_min(1e-12)[:, None]
    seen = (n > 0) & (weight > 0)
    return torch.where(seen[:, None], score, torch.zeros_like(score)), seen, n, weight


def hypothesis_step(offsets_cm: torch.Tensor) -> float:
    """The spacing (cm) of equally spaced hypotheses; refuses any other set."""
    o = offsets_cm.reshape(-1).double()
    if o.numel() < 3:
        raise ValueError(f"the sweep needs at least 3 hypotheses, got {o.numel()}")
    steps = o[1:] - o[:-1]
    step = float(steps.mean())
    if step <= 0 or float((steps - step).abs().max()) > 1e-4 * step:
        raise ValueError("the hypotheses must be equally spaced and increasing")
    return step


def select_heights(score: torch.Tensor, seen: torch.Tensor, offsets_cm: torch.Tensor,
                   n_sources: torch.Tensor | None = None, exclusion: int = DEFAULT_EXCLUSION,
                   temperature: float = DEFAULT_TEMPERATURE) -> SweepEstimate:
    """Winner-take-all with parabolic refinement over a combined score [B, D, nz, nx]
    (``combine_sources``); ``offsets_cm`` [D] equally spaced. See the module docstring."""
    step = hypothesis_step(offsets_cm)
    D = score.shape[1]
    offsets = offsets_cm.reshape(1, D, 1, 1).to(score)
    peak, best = score.max(dim=1)  # [B, nz, nx]
    lo = (best - 1).clamp_min(0)
    hi = (best + 1).clamp_max(D - 1)
    s_lo = score.gather(1, lo[:, None])[:, 0]
    s_hi = score.gather(1, hi[:, None])[:, 0]
    curv = s_lo - 2 * peak + s_hi  # < 0 at a strict peak
    inner = (best > 0) & (best < D - 1) & (curv < 0)
    delta = torch.where(inner, 0.5 * (s_lo - s_hi) / torch.where(inner, curv, -torch.ones_like(curv)),
                        torch.zeros_like(curv)).clamp(-0.5, 0.5)
    offset = offsets_cm.to(score)[best] + delta * step
    idx = torch.arange(D, device=score.device).view(1, D, 1, 1)
    far = (idx - best[:, None]).abs() > exclusion
    second = torch.where(far, score, torch.full_like(score, -1.0)).max(dim=1).values
    p = torch.softmax(score / temperature, dim=1)
    mean = (p * offsets).sum(1)
    spread = ((p * (offsets - mean[:, None]) ** 2).sum(1)).clamp_min(0).sqrt()
    zero = torch.zeros_like(peak)
    if n_sources is None:
        n_sources = seen.to(torch.int64)
    return SweepEstimate(torch.where(seen, offset, zero), seen, torch.where(seen, peak, zero),
                         torch.where(seen, peak - second, zero), spread, n_sources)


#: Half-widths of the plane search's first grid: offset (cm), tilts across and along (cm per m).
PLANE_SPAN = (8.0, 3.0, 1.5)
#: Points per parameter of each nested grid, and the grids.
PLANE_GRID_POINTS = 9
PLANE_ROUNDS = 4


@dataclass
class PlaneFit:
    """The best-scoring plane of a score volume, per frame."""

    coef: torch.Tensor  # [B, 3] a (cm), b, c (cm per m): a + b (x - x0) + c (z - z0) above the prior
    plane_cm: torch.Tensor  # [B, nz, nx] that plane (cm above the prior)
    sd_cm: torch.Tensor  # [B, nz, nx] its sd from the objective's curvature (``PLANE_NOISE`` units)
    score: torch.Tensor  # [B] the weighted mean score on the plane
    found: torch.Tensor  # [B] bool: the frame had a scored cell


#: Noise (weighted-mean ZNCC) the plane's sd assumes of its objective: the sd is the change of
#: the plane that lowers the objective by this much. A scale only (the ranking of the sd does
#: not depend on it); not calibrated: on the tuning split the sd spans 0.5-1.8 cm where the
#: errors span 0.75-1.0 cm.
PLANE_NOISE = 2e-4


def _interp_scores(score: torch.Tensor, offsets: torch.Tensor, lo: float, step: float) -> torch.Tensor:
    """score [D, N] at offsets [P, N] (cm), linear between hypotheses, clamped to the range."""
    D = score.shape[0]
    idx = ((offsets - lo) / step).clamp(0, D - 1 - 1e-6)
    i0 = idx.floor().long()
    t = idx - i0
    cols = torch.arange(score.shape[1], device=score.device).expand_as(i0)
    return score[i0, cols] * (1 - t) + score[(i0 + 1).clamp_max(D - 1), cols] * t


def fit_plane(score: torch.Tensor, weight: torch.Tensor, seen: torch.Tensor, offsets_cm: torch.Tensor,
              x: torch.Tensor, z: torch.Tensor) -> PlaneFit:
    """The plane of a combined score [B, D, nz, nx] (hypotheses ``offsets_cm`` [D], equally
    spaced) maximising the ``weight``-ed [B, nz, nx] mean score over the ``seen`` cells;
    x, z [nz, nx] (m) the cells' centres. See the module docstring."""
    step = hypothesis_step(offsets_cm)
    lo = float(offsets_cm.reshape(-1)[0])
    B = score.shape[0]
    xc, zc = (x - x.mean()).to(score), (z - z.mean()).to(score)
    coefs, planes, sds, scores, found = [], [], [], [], []
    for i in range(B):
        m = seen[i]
        if not bool(m.any()):
            coefs.append(score.new_zeros(3))
            planes.append(torch.zeros_like(xc))
            sds.append(torch.full_like(xc, float("inf")))
            scores.append(score.new_zeros(()))
            found.append(False)
            continue
        S, w = score[i][:, m], weight[i][m]
        xs, zs = xc[m], zc[m]
        w = w / w.sum()

        def objective(P):  # P [n, 3] -> [n]
            o = P[:, :1] + P[:, 1:2] * xs + P[:, 2:3] * zs
            return (_interp_scores(S, o, lo, step) * w).sum(1)

        centre = score.new_zeros(3)
        span = score.new_tensor(PLANE_SPAN)
        t = torch.linspace(-1, 1, PLANE_GRID_POINTS, dtype=score.dtype, device=score.device)
        for _ in range(PLANE_ROUNDS):
            grids = torch.meshgrid(*(centre[k] + span[k] * t for k in range(3)), indexing="ij")
            P = torch.stack([g.reshape(-1) for g in grids], 1)
            vals = torch.cat([objective(P[k:k + 81]) for k in range(0, P.shape[0], 81)])
            centre = P[int(vals.argmax())]
            span = span * 2.5 / (PLANE_GRID_POINTS - 1)  # the next grid spans the best point's neighbours
        best = objective(centre[None])[0]
        # curvature of the objective at the plane (central differences), its inverse the covariance
        h = score.new_tensor([step / 2, step, step])
        H = score.new_zeros(3, 3)
        for a in range(3):
            for b in range(3):
                ea, eb = torch.zeros_like(centre), torch.zeros_like(centre)
                ea[a], eb[b] = h[a], h[b]
                f = objective(torch.stack([centre + ea + eb, centre + ea - eb, centre - ea + eb, centre - ea - eb]))
                H[a, b] = (f[0] - f[1] - f[2] + f[3]) / (4 * h[a] * h[b])
        H = -(H + H.T) / 2
        evals, evecs = torch.linalg.eigh(H)
        cov = evecs @ torch.diag(PLANE_NOISE / evals.clamp_min(1e-9) * 2) @ evecs.T  # f drops by NOISE at 1 sd
        J = torch.stack([torch.ones_like(xc), xc, zc], -1)  # [nz, nx, 3]
        sds.append(torch.einsum("hwi,ij,hwj->hw", J, cov, J).clamp_min(0).sqrt())
        coefs.append(centre)
        planes.append(centre[0] + centre[1] * xc + centre[2] * zc)
        scores.append(best)
        found.append(True)
    return PlaneFit(torch.stack(coefs), torch.stack(planes), torch.stack(sds), torch.stack(scores),
                    torch.tensor(found, device=score.device))

"""From a score volume to heights: sources combined, winner-take-all, sub-hypothesis
refinement, confidence and an uncertainty in cm (the no-learning baseline's read-out).

* ``combine_sources``: a source counts at a cell where it scores every hypothesis there;
  the combined score is the mean over the sources that count (0 where none does).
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


def combine_sources(volume: CostVolume) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(score [B, D, nz, nx], seen [B, nz, nx], n_sources [B, nz, nx]) of a ``CostVolume``:
    the mean over the sources that score the cell at every hypothesis."""
    usable = volume.valid.all(dim=2)  # [B, S, nz, nx]
    n = usable.sum(1)
    total = (volume.score * usable[:, :, None].to(volume.score.dtype)).sum(1)
    score = total / n.clamp_min(1)[:, None].to(total.dtype)
    return score, n > 0, n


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

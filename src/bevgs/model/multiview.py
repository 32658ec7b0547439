"""The learned multi-view geometry: the mono prediction corrected by the raw-pixel sweep.

``MultiViewGeometry`` = a frozen mono geometry net (the shipped model's geometry branch
by default) + the plane sweep of ``bevgs.sweep`` on the raw full-resolution pixels (no
learned features: no parameters, so its output can be cached) + a small learned
``SweepFusionHead``::

    image [B, 3, 528, 960] --resize (antialiased)--> mono net --> mono elevation, sd [B, 164, 64] cm
    car plane (+ prior_offset_cm) = prior [B, 164, 64] cm; hypotheses prior + offsets [D] cm
    left + each source (right / prev / next) --cost_volume--> score, valid, energy [B, D, 164, 64]
    per source slot: score [D] (0 where not valid), valid share, log energy  (SLOT_CHANNELS = D + 2)
    mono: q = softmax over the D bins of the Gaussian log-density of (mono - prior, mono sd)
    the sources' scores, energy-weighted --sweep.fit_plane--> the best plane (SweepRoad's read-out), log N(plane, 1 cm) [D]
    features [B, 3 (D + 2) + 2 (D + 1), 164, 64] --SweepFusionHead--> logits [B, D], gains [B, 3 + 1] (per cell)
    p = softmax(log q + logits + sum over slots of gain x score + gain x log N(plane)); elevation = mono + E_p[offset] - E_q[offset]; uncertainty = sd_p

With the head's logits at zero, p = q and the elevation is the mono prediction exactly;
a frame no source measures keeps the mono prediction exactly (its logits are zeroed). Sources are fixed slots (``SLOTS``: right, prev, next); a frame without
one (no previous frame in its chunk, a neighbour ``MAX_SOURCE_DISTANCE_M`` or farther
away) has that slot zeroed, as has a source the model is not asked to use
(``use_sources``). As ``SweepRoad`` by default, the images are matched high-passed
(``sweep.highpass``) and the temporal sources through the INS's relative pose as recorded
(``REFINE_POSE`` off).

The sweep features of one frame and source (``multiview_sweep.sweep_features``, with the
slots, the hypotheses and the sweep's settings) are what the training cache
(``bevgs.train.multiview``) stores, and what ``sweep_cache`` (a folder, set by
``bevgs eval --sweep-cache``) reuses across evaluations of one split (``multiview_sweep``'s
cache files). Here: the head (``SweepFusionHead``, ``fuse``), its inputs besides the sweep
(``mono_distribution``, ``sweep_plane``) and the model (``MultiViewGeometry``).
"""

from __future__ import annotations

from pathlib import Path
from time import perf_counter

import torch
from torch import nn

from .. import sweep as SW
from ..frames import GEOMETRY_GRID, REF_PLANE_Y
from ..plane.car import car_plane_prior
from .geometry import bin_centres
from .inputs import resized_prediction, scale_K
from .multiview_sweep import (ENERGY_CENTRE, ENERGY_EPS, ENERGY_SCALE, N_BINS, OFFSET_RANGE_CM, SLOTS,
                              SOURCE_KEYS, SWEEP_SETTINGS, cache_name, cached_sweep_features, stack_slots)


#: The mono prediction's Gaussian over the bins has sd sqrt(mono sd^2 + MONO_SD_WIDEN_CM^2): as wide
#: as the mono net's typical error (the car plane's, ~1.2 cm), so that the sweep's evidence can move
#: it (a Gaussian of the mono sd alone puts e^-20 on bins 2 cm away); its ranking is the mono sd's.
MONO_SD_WIDEN_CM = 1.5
#: The full-resolution cropped frame the sweep matches (H, W).
FULL_SIZE = (528, 960)


def slot_channels(n_bins: int = N_BINS) -> int:
    """Head input channels of one source slot: score [D], valid share, log energy."""
    return n_bins + 2


def head_channels(n_bins: int = N_BINS) -> int:
    """All head input channels: 3 slots, the mono distribution [D], the mono sd, and the
    sweep's best plane as a distribution [D] with a flag (found)."""
    return len(SLOTS) * slot_channels(n_bins) + n_bins + 1 + n_bins + 1


#: sd (cm) of the Gaussian over the bins around the sweep's best plane, and its gain at the start
#: of training. 0: the head starts from the mono prediction (the held-out drives' AAE was the
#: better so, 0.681 against 0.712 cm starting from mono x plane at 1, ``runs/mv_head2``).
PLANE_SD_CM = 1.0
PLANE_GAIN_INIT = 0.0


def sweep_plane(slots: dict, offsets_cm: torch.Tensor, grid=GEOMETRY_GRID):
    """The sweep's best plane over the present sources, as ``SweepRoad``'s plane read-out: the
    sources' scores averaged with their texture energy as weights, then ``sweep.fit_plane``
    (cells weighted by the energy squared) -> (plane [B, nz, nx] cm above the prior, found [B] bool),
    or None where no slot is present."""
    present = [s for s in SLOTS if slots.get(s) is not None]
    if not present:
        return None
    num = den = None
    seen = None
    for s in present:
        score, share, loge = slots[s]
        ok = share > 0.999
        e = (torch.exp(loge.float() * ENERGY_SCALE + ENERGY_CENTRE) - ENERGY_EPS).clamp_min(0) * ok
        n_ = score.float() * e[:, None]
        num = n_ if num is None else num + n_
        den = e if den is None else den + e
        seen = ok if seen is None else seen | ok
    combined = num / den.clamp_min(1e-12)[:, None]
    x, z = (torch.as_tensor(v, dtype=combined.dtype, device=combined.device) for v in grid.centres())
    with torch.no_grad():
        fit = SW.fit_plane(combined.detach(), (den ** 2).detach(), seen, offsets_cm.to(combined), x, z)
    return fit.plane_cm.float(), fit.found


def mono_distribution(mono_cm: torch.Tensor, sd_cm: torch.Tensor, prior_cm: torch.Tensor,
                      offsets_cm: torch.Tensor) -> torch.Tensor:
    """Log-probabilities [B, D, nz, nx] over the bins of a Gaussian of (mono - prior) [B, nz, nx]
    cm with sd sqrt(sd_cm^2 + ``MONO_SD_WIDEN_CM``^2), normalised over the D bins."""
    mu = (mono_cm - prior_cm)[:, None]
    sd = torch.sqrt(sd_cm ** 2 + MONO_SD_WIDEN_CM ** 2)[:, None]
    c = offsets_cm.view(1, -1, 1, 1).to(mu)
    return (-0.5 * ((c - mu) / sd) ** 2).log_softmax(1)


class SweepFusionHead(nn.Module):
    """[B, head_channels, nz, nx] features -> [B, D + 4, nz, nx]: D logits, one gain per
    source slot and one for the sweep's best plane; ``fuse`` adds to the mono log q the logits,
    each slot's gain times its score [D] and the plane's gain times its log-density [D] (the
    per-hypothesis evidence goes straight through; the network decides per cell how far to
    trust each).

    1x1 to ``width`` channels, then ``blocks`` residual blocks (GroupNorm, ReLU, 3x3 with
    dilation 1, 2, 4, 1, 2, ..., GroupNorm, ReLU, 1x1), then a 1x1 to D + 4, zero-initialised
    (the plane's gain at ``PLANE_GAIN_INIT``): an untrained head returns the mono prediction."""

    def __init__(self, n_bins: int = N_BINS, width: int = 48, blocks: int = 5):
        super().__init__()
        self.stem = nn.Conv2d(head_channels(n_bins), width, 1)
        groups = 8 if width % 8 == 0 else 1
        dil = [1, 2, 4]
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.GroupNorm(groups, width), nn.ReLU(inplace=False),
                          nn.Conv2d(width, width, 3, padding=dil[i % 3], dilation=dil[i % 3]),
                          nn.GroupNorm(groups, width), nn.ReLU(inplace=False), nn.Conv2d(width, width, 1))
            for i in range(blocks))
        self.out = nn.Sequential(nn.GroupNorm(groups, width), nn.ReLU(inplace=False),
                                 nn.Conv2d(width, n_bins + len(SLOTS) + 1, 1))
        nn.init.zeros_(self.out[-1].weight)
        nn.init.zeros_(self.out[-1].bias)
        with torch.no_grad():  # the sweep's best plane starts trusted: p ~ q N(plane, PLANE_SD_CM)
            self.out[-1].bias[-1] = PLANE_GAIN_INIT

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.stem(x)
        for b in self.blocks:
            x = x + b(x)
        return self.out(x)


def fuse(head: SweepFusionHead, slots: dict, mono_cm, mono_sd_cm, prior_cm, offsets_cm, plane=None) -> dict:
    """The head over the features: ``slots`` maps each of ``SLOTS`` to (score [B, D, nz, nx],
    share [B, nz, nx], log energy [B, nz, nx]) or None (absent: zeros) ->
    {elevation, uncertainty (cm), logits, log_p} ([B, nz, nx]; [B, D, nz, nx])."""
    B, nz, nx = mono_cm.shape
    D = offsets_cm.numel()
    log_q = mono_distribution(mono_cm, mono_sd_cm, prior_cm, offsets_cm)
    feats = []
    for name in SLOTS:
        f = slots.get(name)
        if f is None:
            feats.append(mono_cm.new_zeros(B, D + 2, nz, nx))
        else:
            score, share, loge = f
            feats += [score.float(), share.float()[:, None], loge.float()[:, None]]
    feats += [log_q.exp(), mono_sd_cm[:, None].float()]
    plane = sweep_plane(slots, offsets_cm) if plane is None else plane
    c = offsets_cm.view(1, -1, 1, 1).to(log_q)
    if plane is None:
        log_plane, found = torch.zeros_like(log_q), mono_cm.new_zeros(B, 1, nz, nx)
    else:
        pl, ok = plane
        found = ok.to(log_q).view(B, 1, 1, 1).expand(B, 1, nz, nx)
        log_plane = (-0.5 * ((c - pl[:, None]) / PLANE_SD_CM) ** 2).log_softmax(1) * found
    feats += [log_plane.exp() * found, found]
    x = torch.cat(feats, 1)
    raw = head(x)
    logits = raw[:, :D]
    for k, name in enumerate(SLOTS):
        if slots.get(name) is not None:
            logits = logits + raw[:, D + k:D + k + 1] * slots[name][0].float()
    logits = logits + raw[:, D + len(SLOTS):D + len(SLOTS) + 1] * log_plane
    # a frame no source measures keeps its mono prediction exactly (nothing to fuse)
    any_source = torch.zeros(B, dtype=torch.bool, device=logits.device)
    for name in SLOTS:
        if slots.get(name) is not None:
            any_source |= slots[name][1].flatten(1).amax(1) > 0
    logits = logits * any_source.view(B, 1, 1, 1).to(logits)
    log_p = (log_q + logits).log_softmax(1)
    c = offsets_cm.view(1, -1, 1, 1).to(log_p)
    p, q = log_p.exp(), log_q.exp()
    mean_p, mean_q = (p * c).sum(1), (q * c).sum(1)
    sd = ((p * (c - mean_p[:, None]) ** 2).sum(1)).clamp_min(1e-12).sqrt()
    return {"elevation": mono_cm + mean_p - mean_q, "uncertainty": sd, "logits": logits, "log_p": log_p}


class MultiViewGeometry(nn.Module):
    """Mono geometry net (frozen) + raw-pixel plane sweep + ``SweepFusionHead``.

    ``forward(image [B, 3, 528, 960] in [0, 1] (the full-resolution cropped frame), K
    [B, 3, 3] for it, R_vert2cam [B, 3, 3], R_l2c [B, 3, 3], prior_offset_cm [B] or None,
    time / sequence (lists of str, for the sweep cache and the log), and each used source's
    batch keys (``SOURCE_KEYS``))`` returns ``elevation`` and ``uncertainty`` [B, 164, 64] cm,
    ``mono`` (the mono net's elevation), ``prior``, ``h_ref`` [B] (zeros), ``visible``
    (cells some source measured), ``sources_present`` [B, 3] bool (slot order ``SLOTS``).

    ``sources``: what the model takes (recorded in its checkpoint); ``use_sources`` picks
    those a forward uses (default all of them; () for the mono prediction alone).
    """

    def __init__(self, mono: nn.Module, sources=SLOTS, width: int = 48, blocks: int = 5,
                 height: float = REF_PLANE_Y):
        super().__init__()
        self.mono = mono
        for p in self.mono.parameters():
            p.requires_grad_(False)
        self.sources = SW.parse_sources(sources)
        self.width, self.n_blocks = int(width), int(blocks)
        self.height = float(height)
        self.head = SweepFusionHead(N_BINS, self.width, self.n_blocks)
        self.register_buffer("offsets", bin_centres(N_BINS, -OFFSET_RANGE_CM, OFFSET_RANGE_CM), persistent=False)
        self.image_size = tuple(getattr(mono, "image_size", FULL_SIZE))  # the mono net's input (H, W)
        self.active = self.sources
        self.sweep_cache: Path | None = None
        self.log: list[dict] = []
        self.seconds = 0.0

    # -- what a checkpoint records, and what eval passes
    def options(self) -> dict:
        return {"sources": list(self.sources), "width": self.width, "blocks": self.n_blocks, "height": self.height,
                "sweep": dict(SWEEP_SETTINGS)}

    def use_sources(self, sources) -> None:
        """Use these of the model's sources (a subset; () for none); a clear error otherwise."""
        names = tuple(sources) if sources else ()
        names = SW.parse_sources(names) if names else ()
        extra = [s for s in names if s not in self.sources]
        if extra:
            raise ValueError(f"this model takes the sources {list(self.sources)} (recorded in its checkpoint); "
                             f"it was not trained with {extra}: give --sources some of {','.join(self.sources)}, "
                             "or 'none' for its mono prediction")
        self.active = names

    @property
    def extra_inputs(self):
        return ("R_l2c",) + tuple(k for s in self.active for k in SOURCE_KEYS[s])

    optional_inputs = ("prior_offset_cm", "time", "sequence")

    def train(self, mode: bool = True):
        super().train(mode)
        self.mono.eval()  # frozen, BatchNorm statistics included
        return self

    # -- the parts
    @torch.no_grad()
    def mono_prediction(self, image, K, R_vert2cam, R_l2c, prior_offset_cm=None):
        """The mono net on ``image`` resized to its input size (bilinear, antialiased) ->
        (elevation, uncertainty) [B, 164, 64] cm."""
        out = resized_prediction(self.mono, self.image_size, image, K, R_vert2cam, R_l2c, prior_offset_cm)
        return out["elevation"].float(), out["uncertainty"].float()

    def prior(self, R_l2c, R_vert2cam, prior_offset_cm=None):
        """[B, 164, 64] cm: the car plane ``height`` below the camera, raised by ``prior_offset_cm``."""
        return car_plane_prior(R_l2c, R_vert2cam, self.height, prior_offset_cm).float()

    def _cache_path(self, sequence, time) -> Path | None:
        if self.sweep_cache is None or sequence is None or time is None:
            return None
        return Path(self.sweep_cache) / cache_name(str(sequence), str(time))

    def forward(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None, time=None, sequence=None, **views):
        if R_l2c is None:
            raise ValueError("the multi-view geometry needs R_l2c (the calibration's R) per sample (the car plane)")
        missing = [k for k in self.extra_inputs[1:] if k not in views]
        if missing:
            raise ValueError(f"the multi-view geometry over {', '.join(self.active)} needs the batch keys {missing}")
        start = perf_counter()
        B = image.shape[0]
        image, K, R_vert2cam = image.float(), K.float(), R_vert2cam.float()
        mono, mono_sd = self.mono_prediction(image, K, R_vert2cam, R_l2c, prior_offset_cm)
        prior = self.prior(R_l2c, R_vert2cam, prior_offset_cm)
        slots_per_frame = []
        for i in range(B):
            one = {k: (v[i:i + 1] if torch.is_tensor(v) else v) for k, v in views.items()}
            seq_i = sequence[i] if sequence is not None else None
            time_i = time[i] if time is not None else None
            feats = cached_sweep_features(self._cache_path(seq_i, time_i), image[i:i + 1], K[i:i + 1],
                                          R_vert2cam[i:i + 1], prior[i:i + 1], one, self.active, self.offsets)
            slots_per_frame.append(feats)
            self.log.append({"time": str(time_i), "sources_used": [s for s in self.active if feats[s] is not None],
                             "fallback": {s: feats["reasons"][s] for s in feats["reasons"]}})
        slots = stack_slots(slots_per_frame, B, self.offsets.numel(), prior)
        out = fuse(self.head, slots, mono, mono_sd, prior, self.offsets)
        present = torch.stack([slots[s][1].flatten(1).amax(1) > 0 if slots.get(s) is not None
                               else torch.zeros(B, dtype=torch.bool, device=prior.device) for s in SLOTS], 1)
        visible = torch.zeros_like(prior, dtype=torch.bool)
        for s in SLOTS:
            if slots.get(s) is not None:
                visible |= slots[s][1] > 0
        self.seconds += perf_counter() - start
        return {"elevation": out["elevation"], "uncertainty": out["uncertainty"], "mono": mono, "prior": prior,
                "h_ref": image.new_zeros(B), "visible": visible, "sources_present": present}



def build_multiview(mono: nn.Module, sources=SLOTS, width: int = 48, blocks: int = 5, height: float = REF_PLANE_Y,
                    **_ignored) -> MultiViewGeometry:
    """An untrained ``MultiViewGeometry`` around the (untrained) mono net ``mono``, to load a
    checkpoint's weights into (``registry.build_geometry_model("multiview", ...)`` builds the
    mono net of the checkpoint's ``mono_arch`` first)."""
    return MultiViewGeometry(mono, sources=sources, width=width, blocks=blocks, height=height)


def parameter_count(model: MultiViewGeometry) -> int:
    return sum(p.numel() for p in model.head.parameters())


__all__ = ["MultiViewGeometry", "SweepFusionHead", "fuse", "mono_distribution", "sweep_plane", "scale_K",
           "slot_channels", "head_channels", "build_multiview", "parameter_count"]

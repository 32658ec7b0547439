"""A single-image geometry model on the plane the sweep measures: multi-view without learning.

One image hardly shows the frame's road plane (the suspension's pitch and bounce move the
camera against the road while the image stays the same), and that plane is most of a
single-image model's error. The other views (``bevgs.sweep``, the ``SweepRoad`` baseline)
measure that plane from parallax, with no learning; their shape about it comes back smoothed
(the direct relief) or as noise (the score volume per cell, on roads of fine texture;
``docs/results.md``), while the network's shape (its prediction less its own plane) is what
it has learned.
``SweepPlaneGeometry`` keeps each part where it is measured::

    elevation = mono - plane(mono) + plane
    uncertainty = sqrt(mono_sd^2 + plane_sd^2)

with plane() the least-squares plane over the whole grid (``baselines.plane_coefficients``).
By default (``readout="direct"``) the plane is aligned directly on the images
(``sweep.align_plane``) and comes with a covariance; it is then weighed against the mono
net's own plane by their inverse covariances (the mono plane's, ``MONO_PLANE_COV``, measured
on a tuning split), so that a frame the views measure poorly (a faint, fine-grained road)
keeps most of the mono plane: ``plane`` is that weighted mean and ``plane_sd`` its sd. With
``readout="plane"`` the score volume's best plane replaces the mono plane outright, with its
sd from the fit's curvature (``SweepRoad``'s ``plane_sd``). With ``readout="relief"`` the
views also measure the shape about the plane (``sweep.align_relief``): their surface's own
plane (the plane with the relief's least-squares plane) is weighed against the network's, and
the shape on it is read from theirs and the network's by the learned relief head
(``model.relief_head``, the shipped one by default), or with ``relief_head="none"`` is their
mean (``MONO_RELIEF_WEIGHT``), whose uncertainty weighs both spreads down to their errors'
scale and takes their disagreement in (``mixed_relief_sd``).
A frame no source measures (no previous frame, a view that sees none of the ROI) keeps the
mono prediction exactly, and the sweep's log says why, frame by frame. The mono net gets the
frame resized to its input size; the sweep matches it as given (the full resolution in
``bevgs eval --sources``, the model's input scale with ``--novel-views``: ``SweepRoad``'s
``image_scale``).
"""

from __future__ import annotations

import torch
from torch import nn

from ..frames import REF_PLANE_Y
from ..sweep import combine_planes, plane_map, plane_sd_map
from .baselines import SweepRoad, fit_planes, plane_coefficients
from .inputs import resized_prediction
from .relief_head import relief_features

#: Second moment (cm^2; a + b x + c z, x and z in m) of the shipped model's plane error (its
#: prediction's least-squares plane less the GT's), over the 30 frames of the tuning split
#: (``data/tx_tune``: ``bevgs synth --seed 9001``, 3 drives, realistic INS; the GT in the
#: records' vertical frame, 2026-12-21): the mono plane's covariance in the inverse-covariance
#: weighting of the two planes.
MONO_PLANE_COV = ((0.49732, 0.05629, -0.09085),
                  (0.05629, 0.12889, 0.00105),
                  (-0.09085, 0.00105, 0.18951))

#: With the views' relief (``readout="relief"``), the share of the views' plane covariance that
#: their surface's plane (the plane and the relief's own least-squares plane) is weighed with
#: against the network's: the relief, aligned on the same pixels, corrects the plane's tilt and
#: offset where the relief the plane alone cannot follow had pulled it. Chosen on the tuning
#: split (30 frames, ``right``): AAE 0.2986 cm at 0.25 against 0.3104 at 1 (0.09: 0.3033,
#: 0.56: 0.3011); the relief's plane added to the plane weighed with the full covariance, as
#: before, gave 0.3245.
VIEWS_SURFACE_COV_SHARE = 0.25

#: The network's share of the relief where the views measure one too (``readout="relief"``):
#: on the tuning split (15 frames, ``right``) 0.5 gave the lowest AAE (0.397 cm, against
#: 0.435 for the views' relief alone, 0.460 for the network's; 0.3 and 0.7: 0.400 and 0.412).
MONO_RELIEF_WEIGHT = 0.5

#: Where the views' relief is mixed in, the shares of the network's spread and of the views'
#: relief sd that the uncertainty keeps. On the views' plane most of the network's spread (the
#: plane it cannot see) is gone, and the relief's sd from its normal matrix (median 4-5 cm)
#: overstates its error many times. Chosen on the tuning split (``data/tx_tune``, 30 frames,
#: ``right``; the GT in the records' frame, ``VIEWS_SURFACE_COV_SHARE``): Spearman rho 0.498
#: and rms of error / sd 1.15 (0.28 / 0.14: rho 0.481, rms 1.02; 0.28 / 0.03: 0.494; 0.35 /
#: 0.05: 0.491; 0.2 / 0.1: 0.493).
MONO_SPREAD_SHARE = 0.28
VIEWS_SPREAD_SHARE = 0.07


def mixed_relief_sd(mono_sd, plane_sd, mono_relief, views_relief, views_sd, weight=MONO_RELIEF_WEIGHT,
                    mono_share=MONO_SPREAD_SHARE, views_share=VIEWS_SPREAD_SHARE):
    """[B, nz, nx] cm: the uncertainty of m = w mono + (1 - w) views (both on the views' plane,
    w = ``weight``) from each one's spread (``mono_sd``, ``views_sd``) and their disagreement.
    Two estimates with independent errors of one variance s^2 differ by d with E[d^2] = 2 s^2,
    and their mix has the variance (w^2 + (1 - w)^2) s^2, so d^2 measures it as well::

        sd^2 = plane_sd^2 + w^2 (mono_share mono_sd)^2 + (1 - w)^2 (views_share views_sd)^2
               + (w^2 + (1 - w)^2) / 2 (mono - views)^2

    A cell no view's relief measures (``views_sd`` inf) takes the network's spread in its
    place. On the test split it ranks the errors better than the spread before (rho 0.38 ->
    0.45; 0.50 with the GT in the records' frame and the surface plane, ``docs/results.md``)."""
    views_sd = torch.where(torch.isfinite(views_sd), views_sd, mono_sd)
    w, d2 = weight, (mono_relief - views_relief) ** 2
    return torch.sqrt(plane_sd ** 2 + (w * mono_share * mono_sd) ** 2 + ((1 - w) * views_share * views_sd) ** 2
                      + (w ** 2 + (1 - w) ** 2) / 2 * d2)


def resolve_relief_head(relief_head):
    """(a ``ReliefHead`` in eval mode or None for ``"none"``, what it is: the file, "given" or
    None); see ``SweepPlaneGeometry``."""
    from .relief_head import load_relief_head, shipped_relief_head_path

    if isinstance(relief_head, nn.Module):
        return relief_head.eval(), "given"
    if isinstance(relief_head, str) and relief_head.lower() == "none":
        return None, None
    head, _ = load_relief_head(relief_head)
    return head, str(relief_head if relief_head is not None else shipped_relief_head_path())


def weigh_planes(mono_coef, sweep_coef, sweep_cov, mono_cov=MONO_PLANE_COV):
    """(coef [B, 3], cov [B, 3, 3]) of the inverse-covariance weighted mean of the mono plane
    [B, 3] and the views' plane [B, 3] (covariance [B, 3, 3]; inf on the diagonal: unmeasured,
    the mono plane is kept)."""
    Cm = torch.as_tensor(mono_cov, dtype=torch.float64, device=mono_coef.device).expand(mono_coef.shape[0], 3, 3)
    return combine_planes(torch.stack([mono_coef.double(), sweep_coef.double()], 1),
                          torch.stack([Cm, sweep_cov.double()], 1))


def relief_readout(e, sd, own, sw, head=None):
    """(plane coef [B, 3] and its covariance [B, 3, 3], elevation, uncertainty [B, nz, nx], the
    relief head's features [B, F, nz, nx]) of the relief read-out, from the mono net's elevation ``e`` and spread ``sd`` (cm),
    its own plane ``own`` [B, 3] and the sweep's ``plane_coef``, ``plane_cov``, ``relief_cm``
    and ``relief_sd`` (``sw``): the views' surface (their plane and the relief aligned about it)
    split into its least-squares plane and its shape; that plane weighed against the network's
    (``VIEWS_SURFACE_COV_SHARE``), and the two shapes on it mixed: by the relief ``head`` where
    there is one (``model.relief_head``), else by their mean (``MONO_RELIEF_WEIGHT``). Where
    evaluation (``SweepPlaneGeometry``) and reconstruction (``infer.stereo``) read the relief."""
    relief = sw["relief_cm"].double()
    r_plane = plane_coefficients(relief, torch.ones_like(relief, dtype=torch.bool))
    coef, cov = weigh_planes(own, sw["plane_coef"].double() + r_plane, VIEWS_SURFACE_COV_SHARE * sw["plane_cov"])
    plane = plane_map(coef)
    plane_sd = plane_sd_map(cov).float()
    mono_shape = (e - plane_map(own)).float()
    views_shape = (relief - plane_map(r_plane)).float()
    features = relief_features(mono_shape, views_shape, sw["relief_sd"].float(), sd)
    if head is not None:
        shape, b = head(features)
        return coef, cov, (plane + shape).float(), torch.sqrt(plane_sd ** 2 + 2 * b ** 2), features
    fused, views = (plane + mono_shape).float(), (plane + views_shape).float()
    mixed = MONO_RELIEF_WEIGHT * fused + (1 - MONO_RELIEF_WEIGHT) * views
    return coef, cov, mixed, mixed_relief_sd(sd, plane_sd, fused, views, sw["relief_sd"].float()), features


class SweepPlaneGeometry(nn.Module):
    """A mono geometry net (frozen) with the frame's plane from the sweep over ``sources``
    (see the module docstring). ``image_size``: the mono net's input (h, w); ``height``: the
    rig's nominal camera height (m) of the sweep's car-plane prior; ``sweep_options``: more
    keyword arguments of ``SweepRoad``; its ``readout`` is ``direct`` (default), ``relief`` or
    ``plane``; ``relief_head``: with ``relief``, the learned read-out of the two shapes
    (``model.relief_head``): None, the shipped one; a path, a head file; a ``ReliefHead``;
    ``"none"``, no head (their mean)."""

    def __init__(self, mono: nn.Module, image_size, sources=("right",), height: float = REF_PLANE_Y,
                 relief_head=None, **sweep_options):
        super().__init__()
        sweep_options.setdefault("readout", "direct")
        if sweep_options["readout"] not in ("direct", "relief", "plane"):
            raise ValueError("the sweep-plane model takes the views' plane (read-out direct, relief or plane); the "
                             "per-cell read-out does not apply")
        self.mono = mono
        self.relief_head, self.relief_head_source = (resolve_relief_head(relief_head)
                                                     if sweep_options["readout"] == "relief" else (None, None))
        self.image_size = tuple(int(s) for s in image_size)
        self.sweep = SweepRoad(sources=sources, height=height, **sweep_options)
        self.sweep.fallback_keeps = "the model's own prediction"
        self.sources = self.sweep.sources
        self.extra_inputs = tuple(dict.fromkeys(("R_l2c",) + self.sweep.extra_inputs))
        self.optional_inputs = ("prior_offset_cm", "time")

    @property
    def log(self) -> list[dict]:
        return self.sweep.log

    @property
    def seconds(self) -> float:
        return self.sweep.seconds

    def train(self, mode: bool = True):
        super().train(mode)
        self.mono.eval()
        if self.relief_head is not None:
            self.relief_head.eval()
        return self

    @torch.no_grad()
    def forward(self, image, K, R_vert2cam, R_l2c=None, prior_offset_cm=None, time=None, **views):
        mono = resized_prediction(self.mono, self.image_size, image, K, R_vert2cam, R_l2c, prior_offset_cm)
        sw = self.sweep(image, K, R_vert2cam, R_l2c=R_l2c, prior_offset_cm=prior_offset_cm, time=time, **views)
        found = sw["visible"].flatten(1).any(1)  # the plane read-outs measure every cell of a frame they measure
        e, sd = mono["elevation"].float(), mono["uncertainty"].float()
        keep = found.view(-1, 1, 1)
        if "plane_cov" in sw:  # the direct plane, weighed against the mono plane
            own = plane_coefficients(e, torch.ones_like(e, dtype=torch.bool))
            coef, cov = weigh_planes(own, sw["plane_coef"], sw["plane_cov"])
            fused = e + (plane_map(coef) - plane_map(own)).float()
            plane_sd = plane_sd_map(cov).float()
            fused_sd = torch.sqrt(sd ** 2 + plane_sd ** 2)
            if "relief_cm" in sw:  # the views' relief and the network's, mixed
                has = sw["relief_found"]
                r_coef, _, mixed, mixed_sd, features = relief_readout(e, sd, own, sw, self.relief_head)
                coef = torch.where(has[:, None], r_coef, coef)
                fused_sd = torch.where(has.view(-1, 1, 1), mixed_sd, fused_sd)
                fused = torch.where(has.view(-1, 1, 1), mixed, fused)
            out = {"elevation": torch.where(keep, fused, e), "uncertainty": torch.where(keep, fused_sd, sd),
                   "h_ref": mono.get("h_ref", e.new_zeros(e.shape[0])), "visible": mono["visible"],
                   "prior": sw["prior"], "sweep_frames": sw["sweep_frames"], "plane_coef": coef}
            if "relief_cm" in sw:  # what the relief head reads (its training cache: bevgs.train.relief_head)
                out.update(relief_features=features, relief_plane=plane_map(coef).float(),
                           relief_found=keep[:, 0, 0] & sw["relief_found"])
            return out
        fused = e - fit_planes(e, torch.ones_like(e, dtype=torch.bool)) + sw["elevation"].float()
        fused_sd = torch.sqrt(sd ** 2 + torch.where(found.view(-1, 1, 1), sw["plane_sd"].float(), 0.0) ** 2)
        return {"elevation": torch.where(keep, fused, e), "uncertainty": torch.where(keep, fused_sd, sd),
                "h_ref": mono.get("h_ref", e.new_zeros(e.shape[0])), "visible": mono["visible"],
                "prior": sw["prior"], "sweep_frames": sw["sweep_frames"]}

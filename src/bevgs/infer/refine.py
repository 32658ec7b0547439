"""Test-time optimisation (paper section 4.4, docs/formulas.md): refine one frame's Gaussians.

Starting from the feed-forward prediction, Adam optimises - on the CURRENT
frame's left image only, with the colour loss of training (0.5 L1 + 0.5 (1 -
SSIM) over the splatted pixels) - four groups of parameters with the paper's
learning rates:

    SH degree 0 (DC)    0.05
    SH degree >= 1      0.001
    rotation (wxyz)     0.001   quaternions are re-normalised after every step
    opacity             0.001   optimised as a logit, so it stays in (0, 1)

The centres (the predicted geometry) and scales stay fixed. After every
iteration the current frame (loss, PSNR) and the held-out views (the next
frame, the right image) are rendered without gradients and scored over their
splatted region: record k of the curve is the state after k updates (0 = the
prediction); that is the curve the paper plots. The time per iteration counts the optimisation step only
(render, loss, backward, update), not the held-out scoring.

Python::

    from bevgs.infer.refine import refine, refine_sample
    res = refine_sample(model, sample, iterations=60)   # a dataset sample (with_next=True)
    res.curve                # [{"iteration", "loss", "psnr_left", "psnr_next", "psnr_right"}, ...]
    res.ms_per_iteration
    save_ply("refined.ply", res.gaussians)
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import torch
from torch import Tensor
from torch.utils.data import default_collate

from ..device import move_to
from ..frames import StereoCamera
from ..losses import colour_loss, splat_mask
from ..metrics import masked_psnr
from ..model.bevgs import camera_of
from ..model.inputs import run_model
from ..render import GridGaussians, opencv_to_pixel_centre_K, rasterize
from ..render.ply import OPACITY_EPS


@dataclass
class RefineConfig:
    iterations: int = 60
    lr_sh0: float = 0.05  # SH degree 0
    lr_sh_rest: float = 0.001  # SH degree >= 1
    lr_rotation: float = 0.001
    lr_opacity: float = 0.001  # on the logit
    l1_weight: float = 0.5  # lambda of the colour loss
    backend: str = "auto"


@dataclass
class RefineResult:
    gaussians: GridGaussians  # refined (detached), same layout as the input
    curve: list = field(default_factory=list)  # one dict per iteration, 0 = the prediction
    ms_per_iteration: float = float("nan")
    total_s: float = 0.0

    def psnr(self, view: str, iteration: int) -> float:
        return float(self.curve[iteration][f"psnr_{view}"])


def _render(params: dict, means, scales, viewmat, K, width, height, backend, antialiased=False):
    quats = params["quats"] / params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
    sh = torch.cat([params["sh0"], params["sh_rest"]], dim=-2)
    rgb, alpha = rasterize(means, quats, scales, torch.sigmoid(params["opacity_logit"]), sh, viewmat, K, width,
                           height, backend=backend, antialiased=antialiased)
    return rgb.movedim(-1, -3), alpha  # [3, H, W], [H, W]


def refine(gaussians: GridGaussians, camera: StereoCamera, image: Tensor, cfg: RefineConfig | None = None,
           eval_views: dict | None = None, callback=None, **overrides) -> RefineResult:
    """Optimise one frame's Gaussians on ``image`` seen by ``camera``'s LEFT view.

    Args:
        gaussians: one scene (means [N, 3], ...), e.g. ``BEVGS(...)["gaussians"]`` indexed.
        camera: the frame's StereoCamera (OpenCV K for ``image``'s size).
        image: [3, H, W] in [0, 1], the current frame's left image.
        cfg: learning rates and iterations (``RefineConfig``); keyword ``overrides``
            replace its fields (e.g. ``iterations=90``).
        eval_views: {name: (viewmat [4, 4] vertical->camera, image [3, H, W])} scored
            with PSNR after every iteration (no gradients, not used for the loss).
        callback: called as ``callback(record)`` after every iteration.
    """
    cfg = RefineConfig(**{**(cfg.__dict__ if cfg is not None else {}), **overrides})
    if gaussians.means.dim() != 2:
        raise ValueError(f"refine takes one scene (means [N, 3]); got {tuple(gaussians.means.shape)}")
    if cfg.iterations < 0:
        raise ValueError("iterations must be >= 0")
    g = gaussians.detach()
    dev, dt = g.means.device, g.means.dtype
    op = g.opacities.clamp(OPACITY_EPS, 1 - OPACITY_EPS)
    params = {
        "sh0": g.sh[:, :1].clone().requires_grad_(),
        "sh_rest": g.sh[:, 1:].clone().requires_grad_(),
        "quats": (g.quats / g.quats.norm(dim=-1, keepdim=True)).clone().requires_grad_(),
        "opacity_logit": (torch.log(op) - torch.log1p(-op)).clone().requires_grad_(),
    }
    groups = [{"params": [params["sh0"]], "lr": cfg.lr_sh0}, {"params": [params["quats"]], "lr": cfg.lr_rotation},
              {"params": [params["opacity_logit"]], "lr": cfg.lr_opacity}]
    if params["sh_rest"].shape[-2] > 0:
        groups.insert(1, {"params": [params["sh_rest"]], "lr": cfg.lr_sh_rest})
    opt = torch.optim.Adam(groups, eps=1e-15)
    W, H = camera.width, camera.height
    K = torch.as_tensor(opencv_to_pixel_centre_K(camera.K), dtype=dt, device=dev)
    V = torch.as_tensor(camera.viewmat_left(), dtype=dt, device=dev)
    target = image.to(device=dev, dtype=dt)
    evals = {name: (torch.as_tensor(v, dtype=dt, device=dev), im.to(device=dev, dtype=dt))
             for name, (v, im) in (eval_views or {}).items()}

    def score(record):
        """Loss and PSNR of the CURRENT parameters (after ``record['iteration']`` updates)."""
        with torch.no_grad():
            rgb, alpha = _render(params, g.means, g.scales, V, K, W, H, cfg.backend, g.antialiased)
            mask = splat_mask(alpha)
            record["loss"] = float(colour_loss(rgb[None], target[None], mask[None], cfg.l1_weight)[0])
            record["psnr_left"] = float(masked_psnr(rgb[None], target[None], mask[None])[0])
            for name, (Ve, im) in evals.items():
                rgb, alpha = _render(params, g.means, g.scales, Ve, K, W, H, cfg.backend, g.antialiased)
                record[f"psnr_{name}"] = float(masked_psnr(rgb[None], im[None], splat_mask(alpha)[None])[0])
        return record

    def step_loss():
        rgb, alpha = _render(params, g.means, g.scales, V, K, W, H, cfg.backend, g.antialiased)
        mask = splat_mask(alpha)
        loss, _ = colour_loss(rgb[None], target[None], mask[None], cfg.l1_weight)
        return loss, rgb, mask

    curve = [score({"iteration": 0, "ms": 0.0})]
    if callback:
        callback(curve[0])
    t_total = 0.0
    for it in range(1, cfg.iterations + 1):
        t0 = time.perf_counter()
        loss, _, _ = step_loss()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            params["quats"].div_(params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12))
        dt_s = time.perf_counter() - t0
        t_total += dt_s
        curve.append(score({"iteration": it, "ms": 1000 * dt_s}))
        if callback:
            callback(curve[-1])
    with torch.no_grad():
        q = params["quats"] / params["quats"].norm(dim=-1, keepdim=True).clamp_min(1e-12)
        out = GridGaussians(g.means, q.detach(), g.scales, torch.sigmoid(params["opacity_logit"]).detach(),
                            torch.cat([params["sh0"], params["sh_rest"]], dim=-2).detach(), g.grid, g.antialiased)
    return RefineResult(out, curve, 1000 * t_total / cfg.iterations if cfg.iterations else float("nan"), t_total)


def loss_on(gaussians: GridGaussians, camera: StereoCamera, image: Tensor, view: str = "left",
            l1_weight: float = 0.5, backend: str = "auto") -> float:
    """The colour loss of one scene's Gaussians in one of ``camera``'s views (no gradients)."""
    with torch.no_grad():
        rgb, alpha = gaussians.render(camera, view=view, backend=backend)
        return float(colour_loss(rgb.movedim(-1, -3)[None], image[None].to(rgb), splat_mask(alpha)[None],
                                 l1_weight)[0])


def sample_views(sample: dict) -> tuple[StereoCamera, dict]:
    """(camera, held-out eval views) of one dataset sample: the right image, and the next
    frame when the sample has one (``DataConfig(with_next=True)``)."""
    batch = {k: (v[None] if isinstance(v, Tensor) else [v]) for k, v in sample.items()}
    cam = camera_of(batch, 0)
    views = {"right": (cam.viewmat_right(), sample["right_image"])}
    if bool(sample.get("has_next", False)):
        views["next"] = (cam.viewmat_other(sample["next_R"].double().numpy(), sample["next_T"].double().numpy()),
                         sample["next_image"])
    return cam, views


def refine_sample(model, sample: dict, cfg: RefineConfig | None = None, device="cpu", callback=None,
                  **overrides) -> RefineResult:
    """Predict one dataset sample with a ``BEVGS`` model, then ``refine`` it, scoring the
    next frame and the right image after every iteration."""
    model.eval()
    with torch.no_grad():
        out = run_model(model, move_to(default_collate([sample]), device))
    cam, views = sample_views(sample)
    return refine(out["gaussians"].scene(0), cam, sample["image"], cfg, eval_views=views, callback=callback, **overrides)

"""Novel-view image metrics over the splatted region (docs/formulas.md, "Metrics").

* PSNR  = 10 log10(1 / MSE) over the splatted pixels (images in [0, 1]).
* SSIM  = the masked SSIM of ``bevgs.losses`` (statistics over splatted pixels only).
* LPIPS (AlexNet, v0.1) on the bounding box of the splatted region, with the
  unsplatted pixels of BOTH images set to the same grey so they carry no
  difference. LPIPS needs two sets of weights: its linear heads (shipped inside
  the ``lpips`` package) and torchvision's ImageNet AlexNet, which torchvision
  downloads on first use. bevgs never downloads it: when the file is not in the
  torch hub cache (or at ``$BEVGS_LPIPS_ALEXNET``), LPIPS is reported as
  ``None`` with the reason - never a made-up number.

Each metric is computed per image and averaged over images (as the geometry
metrics are). Rendered images are clamped to [0, 1] first (the renderer's
colours are only clamped below).
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .ssim import masked_ssim

#: LPIPS input grey for pixels outside the splatted region (0.5 maps to 0 in LPIPS' [-1, 1]).
LPIPS_FILL = 0.5
#: Environment variable naming a local copy of torchvision's AlexNet ImageNet weights.
LPIPS_ENV = "BEVGS_LPIPS_ALEXNET"


def _bchw(x: Tensor) -> Tensor:
    return x if x.dim() == 4 else x.unsqueeze(0)


def _bhw(m: Tensor) -> Tensor:
    return m if m.dim() == 3 else m.unsqueeze(0)


def masked_psnr(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """PSNR (dB) per image [B] over the masked pixels; pred, target [B, 3, H, W] in [0, 1].

    NaN for an image without masked pixels; +inf only for an exact match.
    """
    pred, target, mask = _bchw(pred).float().clamp(0, 1), _bchw(target).float(), _bhw(mask).float()
    m = mask[:, None]
    n = m.sum(dim=(1, 2, 3)) * pred.shape[1]
    mse = (((pred - target) ** 2) * m).sum(dim=(1, 2, 3)) / n.clamp_min(1)
    psnr = 10 * torch.log10(1.0 / mse)
    return torch.where(n > 0, psnr, torch.full_like(psnr, float("nan")))


def masked_ssim_metric(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """SSIM per image [B] over the masked pixels (NaN without masked pixels)."""
    return masked_ssim(_bchw(pred).float().clamp(0, 1), _bchw(target).float(), _bhw(mask).float())


def alexnet_weights_file() -> Path:
    """Where torchvision keeps (or would download) its ImageNet AlexNet weights."""
    env = os.environ.get(LPIPS_ENV)
    if env:
        return Path(env)
    from torchvision.models import AlexNet_Weights

    name = Path(AlexNet_Weights.IMAGENET1K_V1.url).name
    return Path(torch.hub.get_dir()) / "checkpoints" / name


class LPIPSMetric:
    """LPIPS (AlexNet) that is either available or says why not.

    ``metric.available``: bool; ``metric.reason``: why not (None when available);
    ``metric(pred, target, mask)`` -> [B] tensor, or None when unavailable.
    Nothing is downloaded: the backbone must already be on disk.
    """

    def __init__(self, device="cpu", weights: str | Path | None = None):
        self.device = torch.device(device)
        self.net = None
        self.reason = None
        path = Path(weights) if weights is not None else alexnet_weights_file()
        try:
            import lpips  # noqa: F401
        except ImportError:
            self.reason = "the 'lpips' package is not installed (pip install lpips)"
            return
        if not path.is_file():
            self.reason = (f"LPIPS backbone weights (torchvision AlexNet, ImageNet) not found at {path}; "
                           f"they are not downloaded by bevgs. Put the file there (or set ${LPIPS_ENV}) "
                           "to report LPIPS")
            return
        try:
            self.net = self._build(path).to(self.device).eval()
        except Exception as e:  # a corrupt or mismatching file
            self.reason = f"could not load the LPIPS backbone from {path} ({type(e).__name__}: {e})"
            self.net = None

    @staticmethod
    def _build(path: Path):
        import lpips

        # pnet_rand: build AlexNet without asking torchvision for weights (no download);
        # the ImageNet weights are then copied in from the local file, the linear heads
        # come from the lpips package itself.
        with warnings.catch_warnings():  # torchvision's deprecation notes on lpips' call
            warnings.simplefilter("ignore", UserWarning)
            net = lpips.LPIPS(net="alex", pnet_rand=True, verbose=False)
        state = torch.load(path, map_location="cpu", weights_only=True)
        loaded = 0
        for slice_name, block in net.net.named_children():
            for idx, module in block.named_children():
                for pname, p in module.named_parameters(recurse=False):
                    key = f"features.{idx}.{pname}"
                    if key not in state or state[key].shape != p.shape:
                        raise ValueError(f"{key} missing or of the wrong shape")
                    with torch.no_grad():
                        p.copy_(state[key])
                    loaded += 1
        if loaded != 10:  # 5 convolutions, weight and bias each
            raise ValueError(f"expected 10 AlexNet feature tensors, loaded {loaded}")
        for p in net.parameters():
            p.requires_grad_(False)
        return net

    @property
    def available(self) -> bool:
        return self.net is not None

    @torch.no_grad()
    def __call__(self, pred: Tensor, target: Tensor, mask: Tensor) -> Tensor | None:
        if self.net is None:
            return None
        pred, target, mask = _bchw(pred).float().clamp(0, 1), _bchw(target).float(), _bhw(mask).bool()
        out = []
        for p, t, m in zip(pred, target, mask):
            if not m.any():
                out.append(float("nan"))
                continue
            rows, cols = torch.nonzero(m.any(1)).squeeze(1), torch.nonzero(m.any(0)).squeeze(1)
            r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
            # LPIPS' AlexNet needs at least ~32 px per side.
            r0, r1 = _widen(r0, r1, 32, m.shape[0])
            c0, c1 = _widen(c0, c1, 32, m.shape[1])
            mm = m[r0:r1, c0:c1].float()[None]
            a = p[:, r0:r1, c0:c1] * mm + LPIPS_FILL * (1 - mm)
            b = t[:, r0:r1, c0:c1] * mm + LPIPS_FILL * (1 - mm)
            d = self.net(a[None].to(self.device) * 2 - 1, b[None].to(self.device) * 2 - 1)
            out.append(float(d.reshape(-1)[0]))
        return torch.tensor(out)


def _widen(lo: int, hi: int, n: int, size: int) -> tuple[int, int]:
    if hi - lo >= n or size < n:
        return lo, hi
    lo = max(0, min(lo - (n - (hi - lo)) // 2, size - n))
    return lo, lo + n


class NovelViewMetrics:
    """Accumulates per-image PSNR / SSIM / LPIPS of rendered views, per view name.

    ``update(view, pred, target, mask, names)`` with pred, target [B, 3, H, W],
    mask [B, H, W]; ``summary()`` -> {view: {psnr, ssim, lpips, [lpips_unavailable],
    n_samples}}; ``rows[view]`` the per-image table.
    """

    def __init__(self, lpips: LPIPSMetric | None = None, views=("right", "next")):
        self.lpips = lpips
        self.rows = {v: [] for v in views}

    def update(self, view: str, pred: Tensor, target: Tensor, mask: Tensor, names=None) -> None:
        psnr = masked_psnr(pred, target, mask)
        ssim = masked_ssim_metric(pred, target, mask)
        lp = self.lpips(pred, target, mask) if self.lpips is not None else None
        frac = _bhw(mask).float().mean(dim=(1, 2))
        rows = self.rows.setdefault(view, [])
        for i in range(psnr.shape[0]):
            rows.append({"name": str(names[i]) if names is not None else str(len(rows)),
                         "psnr": float(psnr[i]), "ssim": float(ssim[i]),
                         "lpips": None if lp is None else float(lp[i]), "splat_fraction": float(frac[i])})

    def summary(self) -> dict:
        out = {}
        for view, rows in self.rows.items():
            used = [r for r in rows if math.isfinite(r["psnr"]) or r["psnr"] == math.inf]
            d = {"psnr": _mean([r["psnr"] for r in used]), "ssim": _mean([r["ssim"] for r in used]),
                 "lpips": None, "n_samples": len(used), "n_skipped_empty": len(rows) - len(used),
                 "splat_fraction": _mean([r["splat_fraction"] for r in used])}
            if self.lpips is not None and self.lpips.available:
                d["lpips"] = _mean([r["lpips"] for r in used])
            else:
                d["lpips_unavailable"] = self.lpips.reason if self.lpips is not None else "LPIPS not computed"
            out[view] = d
        return out


def _mean(values) -> float | None:
    a = np.asarray([v for v in values if v is not None], dtype=np.float64)
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None

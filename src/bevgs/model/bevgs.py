"""The full BEV-GS model: geometry branch + texture branch -> grid Gaussians.

    out = BEVGS(cfg.model, image_size)(image, K, R_vert2cam)
    out["elevation"]    [B, 164, 64] cm       (geometry branch)
    out["uncertainty"]  [B, 164, 64] cm
    out["gaussians"]    GridGaussians, batched [B, N, ...] on the Gaussian grid, in the
                        vertical frame; render with ``render_views`` or ``.render(camera)``

Variants (``TEXTURE_ARCHS``), recorded in texture checkpoints as ``texture_arch``:

* ``bevgs``   the paper's model: separate E_t, elevation-guided query;
* ``shared``  ablation a: the texture branch reads E_g's features (no E_t);
* ``anchors`` ablation b: no elevation guidance (height anchors + softmax fusion).

The geometry branch is trained first and frozen for texture training
(``freeze_geometry``): it then stays in eval mode even under ``model.train()``,
so its BatchNorm statistics never move, and runs without autograd.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..config import ModelConfig
from ..frames import StereoCamera
from ..render import GridGaussians, opencv_to_pixel_centre_K, rasterize
from .texture import TextureNet

TEXTURE_ARCHS = {
    "bevgs": "separate E_t (EfficientNet-Lite0 or MobileNetV3), elevation-guided query (the paper's model)",
    "shared": "ablation: E_g's features drive the texture branch (shared backbone)",
    "anchors": "ablation: no elevation guidance (features over the height anchors, softmax fusion)",
}


class BEVGS(nn.Module):
    """Geometry + texture -> elevation, uncertainty and ``GridGaussians``.

    ``geometry``: a geometry model (e.g. loaded from a geometry run); a fresh
    ``GeometryNet`` when None. The texture grid, Gaussian grid, SH degree, scale
    and opacity all come from ``cfg``.
    """

    def __init__(self, cfg: ModelConfig, image_size: tuple[int, int], geometry: nn.Module | None = None,
                 texture_arch: str = "bevgs", freeze_geometry: bool = True):
        super().__init__()
        if texture_arch not in TEXTURE_ARCHS:
            raise ValueError(f"unknown texture architecture {texture_arch!r}; expected one of {sorted(TEXTURE_ARCHS)}")
        if geometry is None:
            from .geometry import GeometryNet

            geometry = GeometryNet(cfg, image_size)
        if texture_arch == "shared" and not hasattr(geometry, "encoder"):
            raise ValueError("the shared-backbone ablation needs a geometry model with an image encoder")
        self.cfg = cfg
        self.image_size = tuple(int(s) for s in image_size)
        self.texture_arch = texture_arch
        self.geometry = geometry
        self.texture = TextureNet(cfg, image_size, query="anchors" if texture_arch == "anchors" else "elevation",
                                  encoder=texture_arch != "shared")
        self.freeze_geometry = freeze_geometry
        if freeze_geometry:
            for p in self.geometry.parameters():
                p.requires_grad_(False)
            self.geometry.eval()

    @property
    def gaussian_grid(self):
        return self.texture.gaussian_grid

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_geometry:
            self.geometry.eval()
        return self

    @property
    def extra_inputs(self) -> tuple[str, ...]:
        """Batch keys the geometry branch reads beyond image, K and R_vert2cam (``model.inputs``)."""
        return tuple(getattr(self.geometry, "extra_inputs", ()))

    @property
    def optional_inputs(self) -> tuple[str, ...]:
        """Batch keys the geometry branch reads where a batch has them (``model.inputs``)."""
        return tuple(getattr(self.geometry, "optional_inputs", ()))

    def forward(self, image, K, R_vert2cam, **geometry_inputs) -> dict:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_geometry):
            geo = self.geometry(image, K, R_vert2cam, **geometry_inputs)
            feats = self.geometry.encoder(image) if self.texture_arch == "shared" else None
        elevation = geo["elevation"].float()
        tex = self.texture(image, K, R_vert2cam, elevation, features=feats)
        gaussians = GridGaussians.from_elevation(elevation, tex["sh"], grid=self.gaussian_grid,
                                                 scale=self.cfg.gaussian_scale, opacity=self.cfg.gaussian_opacity,
                                                 antialiased=self.cfg.gaussian_antialiased)
        return {"elevation": elevation, "uncertainty": geo.get("uncertainty", torch.zeros_like(elevation)),
                "gaussians": gaussians, "sh": tex["sh"], "query_valid": tex["query_valid"],
                **{k: tex[k] for k in ("base_rgb", "base_valid") if k in tex}}  # the colour skip's base


# ------------------------------------------------------------------ views


def camera_of(batch: dict, i: int) -> StereoCamera:
    """The StereoCamera of sample ``i`` of a batch (image size from ``batch['image']``)."""
    H, W = batch["image"].shape[-2:]
    t = lambda k: batch[k][i].detach().double().cpu().numpy()  # noqa: E731
    return StereoCamera(t("K"), t("R_vert2cam"), float(batch["baseline"][i]), int(W), int(H))


def view_matrices(batch: dict, views=("left", "right")) -> torch.Tensor:
    """[B, V, 4, 4] vertical-frame -> camera matrices of each sample's ``views``:
    "left", "right" (stereo partner) or "next" (the next frame's left camera, from
    ``next_R``, ``next_T``; the relative pose of docs/formulas.md)."""
    B = batch["image"].shape[0]
    mats = []
    for i in range(B):
        cam = camera_of(batch, i)
        row = []
        for v in views:
            if v == "left":
                row.append(cam.viewmat_left())
            elif v == "right":
                row.append(cam.viewmat_right())
            elif v == "next":
                row.append(cam.viewmat_other(batch["next_R"][i].double().cpu().numpy(),
                                             batch["next_T"][i].double().cpu().numpy()))
            else:
                raise ValueError(f"unknown view {v!r}; expected left, right or next")
        mats.append(np.stack(row))
    return torch.as_tensor(np.stack(mats), dtype=torch.float32)


def render_views(gaussians: GridGaussians, batch: dict, views=("left", "right"), backend: str = "auto"):
    """Render batched Gaussians [B, N, ...] into each sample's ``views``.

    Returns (rgb [B, V, 3, H, W], alpha [B, V, H, W]) at the batch's image size.
    """
    H, W = batch["image"].shape[-2:]
    dev = gaussians.means.device
    V = view_matrices(batch, views).to(dev)
    K = opencv_to_pixel_centre_K(batch["K"].float().to(dev))[:, None]  # [B, 1, 3, 3]
    g = gaussians
    rgb, alpha = rasterize(g.means[:, None], g.quats[:, None], g.scales[:, None], g.opacities[:, None],
                           g.sh[:, None], V, K, int(W), int(H), backend=backend, antialiased=g.antialiased)
    return rgb.movedim(-1, -3), alpha


def target_views(batch: dict, views=("left", "right")) -> torch.Tensor:
    """[B, V, 3, H, W] real images of ``views`` (left = ``image``, right, next)."""
    keys = {"left": "image", "right": "right_image", "next": "next_image"}
    return torch.stack([batch[keys[v]] for v in views], dim=1)

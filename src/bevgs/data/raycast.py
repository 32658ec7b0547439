"""An independent renderer of the synthetic road: per-pixel ray casting of the height field.

It shares nothing with the Gaussian rasteriser (so novel-view scores measure
something): each pixel's ray is intersected with the surface by Newton's method on
f(t) = Z_ray(t) - Z_surface(X(t), Y(t)), shaded with Lambert + cast shadows + a
wet-surface Fresnel reflection of the sky, then exposed, white-balanced, gamma
encoded, blurred and noised like a camera. Anti-aliasing: texture octaves are
clamped to the pixel footprint, paint edges are filtered over it, and optional
supersampling averages s x s rays per pixel.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F

from .scene import RoadScene

NEWTON_STEPS = 4
MAX_DISTANCE = 150.0  # m: farther hits are sky/haze


@functools.lru_cache(maxsize=8)
def _pixel_rays(K: tuple, width: int, height: int, supersample: int) -> torch.Tensor:
    return pixel_rays(np.array(K).reshape(3, 3), width, height, supersample)


def pixel_rays(K: np.ndarray, width: int, height: int, supersample: int = 1) -> torch.Tensor:
    """Camera-frame ray directions [H*s, W*s, 3] (z = 1) through sub-pixel centres.

    OpenCV convention: pixel (row i, col j) has its centre at (u, v) = (j, i)."""
    s = supersample
    offs = (torch.arange(s, dtype=torch.float64) + 0.5) / s - 0.5
    u = (torch.arange(width, dtype=torch.float64)[:, None] + offs[None]).reshape(-1)
    v = (torch.arange(height, dtype=torch.float64)[:, None] + offs[None]).reshape(-1)
    V, U = torch.meshgrid(v, u, indexing="ij")
    Kt = torch.as_tensor(K, dtype=torch.float64)
    y = (V - Kt[1, 2]) / Kt[1, 1]
    x = (U - Kt[0, 2] - Kt[0, 1] * y) / Kt[0, 0]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def intersect(scene: RoadScene, origin: torch.Tensor, dirs: torch.Tensor, t0_height: float):
    """Ray-surface distances t [...] (inf for rays that miss) for rays ``origin + t dirs``
    in the road frame (``dirs`` [..., 3], float32), and the surface gradient (dZ/dX,
    dZ/dY) at the hits (from the last Newton step, less than a millimetre away)."""
    dz = dirs[..., 2]
    down = dz < -1e-4
    t = torch.where(down, (t0_height - origin[2]) / dz.clamp(max=-1e-4), torch.full_like(dz, MAX_DISTANCE))
    t = t.clamp(0.0, MAX_DISTANCE)
    for _ in range(NEWTON_STEPS):
        X = origin[0] + t * dirs[..., 0]
        Y = origin[1] + t * dirs[..., 1]
        Z = origin[2] + t * dz
        S, gx, gy = scene.surface(X, Y)
        f = Z - S
        df = (dz - gx * dirs[..., 0] - gy * dirs[..., 1]).clamp(max=-1e-3)
        t = (t - f / df).clamp(0.0, MAX_DISTANCE * 1.5)
    t = torch.where(down & (t < MAX_DISTANCE), t, torch.full_like(t, float("inf")))
    return t, gx, gy


def render(scene: RoadScene, K: np.ndarray, cam_from_road: np.ndarray, centre: np.ndarray,
           width: int, height: int, supersample: int = 1, exposure: float = 1.0,
           gen: torch.Generator | None = None) -> np.ndarray:
    """Render one camera -> uint8 [H, W, 3].

    ``cam_from_road`` [3, 3] rotates road-frame vectors into the camera frame;
    ``centre`` [3] is the camera centre in the road frame."""
    look = scene.look
    R = torch.as_tensor(cam_from_road, dtype=torch.float64)
    d_cam = _pixel_rays(tuple(np.asarray(K, dtype=np.float64).ravel()), width, height, supersample)
    norm = d_cam.norm(dim=-1)
    dirs = (d_cam @ R).float()  # road-frame directions: R^T d
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    o = torch.as_tensor(centre, dtype=torch.float32)
    t0 = float(scene.base_height(torch.tensor(float(centre[0])), torch.tensor(float(centre[1]))))
    t, gx, gy = intersect(scene, o, dirs, t0)
    hit = torch.isfinite(t)
    th = torch.where(hit, t, torch.zeros_like(t))
    X = o[0] + th * dirs[..., 0]
    Y = o[1] + th * dirs[..., 1]
    n = torch.stack([-gx, -gy, torch.ones_like(gy)], dim=-1)
    n = n / n.norm(dim=-1, keepdim=True)
    cos_view = (-(n * dirs).sum(-1)).clamp(0.02, 1.0)
    # pixel footprint on the surface: distance x angular pixel size, stretched by incidence
    pixel_angle = 1.0 / (float(K[0, 0]) * supersample) / (norm.float() ** 2)
    footprint = th * pixel_angle / cos_view.sqrt()
    albedo, wet = scene.albedo(X, Y, footprint)
    sun = torch.as_tensor(look.sun_dir, dtype=torch.float32)
    lambert = (n @ sun).clamp(min=0.0)
    light = look.ambient + look.sun * lambert * (1.0 - scene.shadow(X, Y))
    colour = albedo * light[None]
    sky = torch.tensor(look.sky, dtype=torch.float32).view(3, 1, 1)
    # wet patches reflect the sky, more at grazing angles (Schlick Fresnel)
    fresnel = 0.02 + 0.98 * (1.0 - cos_view) ** 5
    colour = colour + sky * (wet * fresnel * 0.8)[None]
    haze = torch.exp(-th / 120.0)[None]
    colour = colour * haze + sky * 0.9 * (1 - haze)
    elevation = (-dirs[..., 2]).clamp(min=0)  # sky gradient for rays that miss
    sky_img = sky * (1.0 - 0.3 * (1 - elevation))[None]
    colour = torch.where(hit[None], colour, sky_img)
    if supersample > 1:
        colour = F.avg_pool2d(colour[None], supersample)[0]
    return _camera_response(colour, look, exposure, gen)


def _camera_response(linear: torch.Tensor, look, exposure: float, gen) -> np.ndarray:
    wb = torch.tensor(look.white_balance, dtype=torch.float32).view(3, 1, 1)
    img = (linear * wb * look.gain * exposure).clamp(0.0, 1.0) ** (1.0 / 2.2)
    if look.blur_sigma > 0.05:
        r = max(1, int(3 * look.blur_sigma + 0.5))
        x = torch.arange(-r, r + 1, dtype=torch.float32)
        k = torch.exp(-x ** 2 / (2 * look.blur_sigma ** 2))
        k = k / k.sum()
        img = F.conv2d(F.pad(img[:, None], (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
        img = F.conv2d(F.pad(img, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))[:, 0]
    if look.noise_std > 0:
        img = img + look.noise_std * torch.randn(img.shape, generator=gen)
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()

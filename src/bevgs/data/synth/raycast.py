"""An independent renderer of the synthetic road: per-pixel ray casting of the height field.

It shares nothing with the Gaussian rasteriser (so novel-view scores measure
something): each pixel's ray is intersected with the surface by Newton's method on
f(t) = Z_ray(t) - Z_surface(X(t), Y(t)), shaded with Lambert + cast shadows + a
wet-surface Fresnel reflection of the sky, then exposed, white-balanced, gamma
encoded, blurred and noised like a camera. Anti-aliasing: texture octaves are
clamped to the pixel footprint, paint edges are filtered over it, and optional
supersampling averages s x s rays per pixel.

The ``broad`` look (``Appearance.material`` and the fields after it) adds, only
when set: materials with multi-scale albedo, a sun specular lobe (Blinn-Phong,
stronger and tighter on wet and sealed surface), coloured sun and ambient light,
vignetting, filmic / contrast tone curves with a black level, signal-dependent
noise, and the right camera's exposure and colour mismatch (``camera="right"``).
"""

from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn.functional as F

from .scene import RoadScene

CAMERAS = ("left", "right")

NEWTON_STEPS = 4
MAX_DISTANCE = 150.0  # m: farther hits are sky/haze
MISS_FOOTPRINT = 1e3  # m, the footprint the broad look's textures see for rays that miss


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


@functools.lru_cache(maxsize=8)
def _radius2(K: tuple, width: int, height: int) -> torch.Tensor:
    """Squared distance [H, W] of each pixel from the principal point, 1 at the farthest corner."""
    cx, cy = K[2], K[5]
    v, u = torch.meshgrid(torch.arange(height, dtype=torch.float32), torch.arange(width, dtype=torch.float32),
                          indexing="ij")
    far2 = max((x - cx) ** 2 + (y - cy) ** 2 for x in (0, width - 1) for y in (0, height - 1))
    return ((u - cx) ** 2 + (v - cy) ** 2) / far2


def render(scene: RoadScene, K: np.ndarray, cam_from_road: np.ndarray, centre: np.ndarray,
           width: int, height: int, supersample: int = 1, exposure: float = 1.0,
           gen: torch.Generator | None = None, camera: str = "left") -> np.ndarray:
    """Render one camera -> uint8 [H, W, 3].

    ``cam_from_road`` [3, 3] rotates road-frame vectors into the camera frame;
    ``centre`` [3] is the camera centre in the road frame. ``camera`` ("left" or
    "right") picks the camera response: the right camera's differs from the left's
    by ``look.right_gain`` and ``look.right_white_balance``."""
    if camera not in CAMERAS:
        raise ValueError(f"camera must be one of {CAMERAS}, got {camera!r}")
    look = scene.look
    Kt = tuple(np.asarray(K, dtype=np.float64).ravel())
    R = torch.as_tensor(cam_from_road, dtype=torch.float64)
    d_cam = _pixel_rays(Kt, width, height, supersample)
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
    sun = torch.as_tensor(look.sun_dir, dtype=torch.float32)
    lambert = (n @ sun).clamp(min=0.0)
    if look.material is None and look.sun_colour == (1.0, 1.0, 1.0) and look.ambient_tint == (1.0, 1.0, 1.0):
        albedo, wet = scene.albedo(X, Y, footprint)
        light = look.ambient + look.sun * lambert * (1.0 - scene.shadow(X, Y))
        colour = albedo * light[None]
    else:  # misses get a footprint that fades every texture (nothing is computed for them)
        footprint = torch.where(hit, footprint, torch.full_like(footprint, MISS_FOOTPRINT))
        colour, wet = _shade_broad(scene, X, Y, footprint, n, dirs, sun, lambert, cos_view)
    sky = torch.tensor(look.sky, dtype=torch.float32).view(3, 1, 1)
    # wet patches reflect the sky, more at grazing angles (Schlick Fresnel)
    fresnel = 0.02 + 0.98 * (1.0 - cos_view) ** 5
    colour = colour + sky * (wet * fresnel * 0.8)[None]
    haze = torch.exp(-th / look.haze_distance)[None]
    colour = colour * haze + sky * 0.9 * (1 - haze)
    elevation = (-dirs[..., 2]).clamp(min=0)  # sky gradient for rays that miss
    sky_img = sky * (1.0 - 0.3 * (1 - elevation))[None]
    colour = torch.where(hit[None], colour, sky_img)
    if supersample > 1:
        colour = F.avg_pool2d(colour[None], supersample)[0]
    if look.vignette > 0:
        colour = colour * (1.0 - look.vignette * _radius2(Kt, width, height))[None]
    return _camera_response(colour, look, exposure, gen, camera)


def _shade_broad(scene: RoadScene, X, Y, footprint, n, dirs, sun, lambert, cos_view):
    """Diffuse light in the sun's and the ambient colour, plus the sun's specular
    lobe where the look has a material -> (linear RGB [3, ...], wetness [...]).
    ``cos_view``: n . (towards the camera)."""
    look = scene.look
    view = [1] * X.dim()
    if look.material is None:
        albedo, wet = scene.albedo(X, Y, footprint)
        spec = None
    else:
        albedo, wet, spec, shininess = scene.material_albedo(X, Y, footprint)
    lit = 1.0 - scene.low_res(scene.shadow, X, Y)  # soft blobs metres wide: smooth at the pixel scale
    sun_rgb = torch.tensor(look.sun_colour, dtype=torch.float32).view(3, *view) * look.sun
    ambient = torch.tensor(look.ambient_tint, dtype=torch.float32).view(3, *view) * look.ambient
    direct = lambert * lit
    if spec is not None:
        # normalised Blinn-Phong: (e + 8) / 8 (n.h)^e (n.l), with h between the sun and the viewer;
        # n.h = (n.l + n.v) / |l + v| with v = -dirs, and |l + v|^2 = 2 - 2 l.dirs (unit vectors);
        # where n.l < 0, direct = 0 and so is the lobe
        nh = ((lambert + cos_view) * torch.rsqrt((2.0 - 2.0 * (dirs @ sun)).clamp_(min=1e-6))).clamp_(1e-6, 1.0)
        lobe = nh.log_().mul_(shininess).exp_().mul_(spec * (shininess + 8.0) / 8.0).mul_(direct)
        # the albedo reflects the diffuse part, the lobe adds to it: albedo (amb + sun d) + sun lobe
        light = sun_rgb * direct[None]
        light.add_(ambient)
        colour = albedo.mul_(light).add_(sun_rgb * lobe[None])
    else:
        colour = albedo * (ambient + sun_rgb * direct[None])
    return colour, wet


def _tone(x: torch.Tensor, look) -> torch.Tensor:
    """Linear [0, inf) -> encoded [0, 1]: the look's tone curve (gamma, or a filmic
    shoulder that maps 4 to white before the gamma), S-curve contrast and black level."""
    if look.tone_curve == "filmic":
        white2 = 16.0
        x = x * (x / white2 + 1.0) / (x + 1.0)
    elif look.tone_curve != "gamma":
        raise ValueError(f"unknown tone curve {look.tone_curve!r}")
    y = x.clamp_(0.0, 1.0).pow_(1.0 / look.gamma)
    if look.contrast != 0:  # y + c (smoothstep(y) - y) = y (1 - c) + c y^2 (3 - 2 y)
        y = y * (1.0 - look.contrast) + (y * y).mul_(y * (-2.0 * look.contrast) + 3.0 * look.contrast)
    if look.black_level > 0:
        y = y.mul_(1.0 - look.black_level).add_(look.black_level)
    return y


def _blur_separable(img: torch.Tensor, k: torch.Tensor, r: int) -> torch.Tensor:
    """[C, H, W] convolved with the 2r + 1 tap kernel ``k`` along both axes (edges
    replicated), as shifted in-place sums: several times faster than conv2d here."""
    H, W = img.shape[-2:]
    p = F.pad(img[None], (r, r, 0, 0), mode="replicate")[0]
    out = p[..., 0:W] * k[0]
    for i in range(1, 2 * r + 1):
        out.add_(p[..., i:i + W], alpha=float(k[i]))
    p = F.pad(out[None], (0, 0, r, r), mode="replicate")[0]
    out = p[..., 0:H, :] * k[0]
    for i in range(1, 2 * r + 1):
        out.add_(p[..., i:i + H, :], alpha=float(k[i]))
    return out


def _camera_response(linear: torch.Tensor, look, exposure: float, gen, camera: str = "left") -> np.ndarray:
    gain, balance = look.gain, look.white_balance
    if camera == "right" and (look.right_gain != 1.0 or tuple(look.right_white_balance) != (1.0, 1.0, 1.0)):
        gain = gain * look.right_gain
        balance = tuple(b * r for b, r in zip(balance, look.right_white_balance))
    wb = torch.tensor(balance, dtype=torch.float32).view(3, 1, 1)
    if (look.tone_curve, look.gamma, look.contrast, look.black_level) == ("gamma", 2.2, 0.0, 0.0):
        img = (linear * wb * gain * exposure).clamp(0.0, 1.0) ** (1.0 / 2.2)
    else:
        img = _tone(linear * wb * gain * exposure, look)
    if look.blur_sigma > 0.05:
        r = max(1, int(3 * look.blur_sigma + 0.5))
        x = torch.arange(-r, r + 1, dtype=torch.float32)
        k = torch.exp(-x ** 2 / (2 * look.blur_sigma ** 2))
        k = k / k.sum()
        if look.material is None:  # the original looks keep their convolution (and bytes)
            img = F.conv2d(F.pad(img[:, None], (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
            img = F.conv2d(F.pad(img, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))[:, 0]
        else:
            img = _blur_separable(img, k, r)
    if look.shot_noise > 0:  # read noise plus shot noise, whose variance grows with the signal
        std = (look.noise_std ** 2 + look.shot_noise * img.clamp(min=0.0)).sqrt()
        img = img + std * torch.randn(img.shape, generator=gen)
    elif look.noise_std > 0:
        img = img + look.noise_std * torch.randn(img.shape, generator=gen)
    return (img.clamp(0, 1) * 255 + 0.5).to(torch.uint8).permute(1, 2, 0).numpy()

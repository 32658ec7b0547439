"""A procedural road: height field, materials and lighting in the road frame.

The road frame L: X right, Y forward (along the road), Z up, metres. The surface is
Z = base(X, Y) + detail(X, Y): ``base`` is analytic (cross-fall, slope, vertical
curvature); ``detail`` holds the damage and furniture (potholes, cracks, bumps,
speed humps, ruts, manholes, patches) rasterised at 1 cm over the strip of road
the cameras look at. Appearance is evaluated where a ray hits: material rasters
for the features plus procedural, tileable noise for the aggregate, filtered by
the pixel footprint (frequency clamping) so that distant road does not alias.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

DETAIL_RES = 0.01  # m, raster resolution of the detail height and material maps
DETAIL_LIMITS = (-0.15, 0.12)  # m, detail height is clipped to this (GT stays inside +-20 cm)
#: Noise textures repeat every this many feature sizes (128 texels, ~2 texels a feature).
NOISE_TEXELS_PER_FEATURE = 64.0


def _smoothstep(e0, e1, x):
    t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class NoiseBank:
    """Tileable smooth noise textures (zero mean, unit std) sampled by world position."""

    def __init__(self, gen: torch.Generator, count: int = 4, size: int = 128):
        self.size = size
        white = torch.randn(count, size, size, generator=gen)
        freq = torch.fft.fftfreq(size)
        f2 = freq[:, None] ** 2 + freq[None, :] ** 2
        smooth = torch.fft.ifft2(torch.fft.fft2(white) * torch.exp(-f2 / (2 * 0.08 ** 2))).real
        smooth = (smooth - smooth.mean(dim=(1, 2), keepdim=True)) / smooth.std(dim=(1, 2), keepdim=True)
        # one texel of circular padding so bilinear sampling wraps seamlessly
        self.tex = F.pad(smooth[:, None], (1, 1, 1, 1), mode="circular")  # [count, 1, S+2, S+2]

    def sample(self, k: int, X: torch.Tensor, Y: torch.Tensor, period: float) -> torch.Tensor:
        """Noise ``k`` at world points (any shape), repeating every ``period`` metres."""
        S = self.size
        # texel coordinate in [1, S + 1) of the padded texture, mapped to grid_sample's [-1, 1]
        scale = 2.0 * S / (S + 1)
        offset = 2.0 / (S + 1) - 1.0
        grid = torch.stack([torch.remainder(X / period, 1.0) * scale + offset,
                            torch.remainder(Y / period, 1.0) * scale + offset], dim=-1).reshape(1, 1, -1, 2)
        out = F.grid_sample(self.tex[k:k + 1], grid, mode="bilinear", align_corners=True)
        return out.reshape(X.shape)


@dataclass
class Appearance:
    """Per-sequence look: material, lighting, camera response."""

    albedo: tuple[float, float, float]  # linear RGB of the base material
    aggregate: float  # contrast of the mm-scale aggregate
    grain: float  # m, size of the finest aggregate
    tone_var: float  # large-scale tone variation
    sun_dir: np.ndarray  # unit vector towards the sun, road frame
    sun: float  # sun irradiance
    ambient: float  # sky irradiance
    sky: tuple[float, float, float]
    shadow_amount: float  # 0 = no cast shadows
    shadow_period: float  # m, size of the shadow blobs
    gain: float  # exposure
    white_balance: tuple[float, float, float]
    noise_std: float  # sensor noise (on [0, 1] values)
    blur_sigma: float  # px
    markings: list = field(default_factory=list)  # (x_centre, width, dash_len, gap_len, rgb, wear)
    markers: list = field(default_factory=list)  # (X, Y, radius, rgb): test targets


class RoadScene:
    """One sequence's road. ``detail`` rasters cover X in [x0, x0 + W res], Y in [y0, y0 + H res]."""

    def __init__(self, x0: float, y0: float, width: int, length: int, base: tuple[float, float, float],
                 appearance: Appearance, gen: torch.Generator):
        self.x0, self.y0 = x0, y0
        self.W, self.H = width, length
        self.crossfall, self.slope, self.curvature = base
        self.look = appearance
        self.noise = NoiseBank(gen)
        self.height = torch.zeros(length, width)  # detail height (m)
        # material channels: tone multiplier, wetness, paint alpha, paint grey level
        self.tone = torch.ones(length, width)
        self.wet = torch.zeros(length, width)
        self.paint = torch.zeros(length, width)
        self._maps: torch.Tensor | None = None

    # ----------------------------------------------------------- raster helpers
    def raster_xy(self, rows: slice | None = None, cols: slice | None = None):
        """(X, Y) of raster cell centres, optionally of a window."""
        rows = rows or slice(0, self.H)
        cols = cols or slice(0, self.W)
        ys = self.y0 + (torch.arange(rows.start, rows.stop) + 0.5) * DETAIL_RES
        xs = self.x0 + (torch.arange(cols.start, cols.stop) + 0.5) * DETAIL_RES
        Y, X = torch.meshgrid(ys, xs, indexing="ij")
        return X, Y

    def window(self, cx: float, cy: float, rx: float, ry: float):
        """Raster slices covering the box centred (cx, cy) with half sizes (rx, ry), or None."""
        c0 = max(int((cx - rx - self.x0) / DETAIL_RES), 0)
        c1 = min(int((cx + rx - self.x0) / DETAIL_RES) + 1, self.W)
        r0 = max(int((cy - ry - self.y0) / DETAIL_RES), 0)
        r1 = min(int((cy + ry - self.y0) / DETAIL_RES) + 1, self.H)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), slice(c0, c1)

    def finalise(self) -> None:
        """Clip the detail and build the sampled maps (height, gradients, materials)."""
        self.height.clamp_(*DETAIL_LIMITS)
        h = self.height
        gx = torch.zeros_like(h)
        gy = torch.zeros_like(h)
        gx[:, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * DETAIL_RES)
        gy[1:-1, :] = (h[2:, :] - h[:-2, :]) / (2 * DETAIL_RES)
        self._maps = torch.stack([h, gx, gy, self.tone, self.wet, self.paint])[None]

    # --------------------------------------------------------------- sampling
    def sample_maps(self, X: torch.Tensor, Y: torch.Tensor, channels: slice = slice(0, 6)) -> torch.Tensor:
        """Bilinear samples of the maps at world points -> [C, *X.shape]; zero detail and
        neutral material outside the raster."""
        gx = (X - self.x0) / (self.W * DETAIL_RES) * 2 - 1
        gy = (Y - self.y0) / (self.H * DETAIL_RES) * 2 - 1
        grid = torch.stack([gx, gy], dim=-1).reshape(1, 1, -1, 2)
        maps = self._maps[:, channels]
        out = F.grid_sample(maps, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        out = out.reshape(maps.shape[1], *X.shape)
        if channels.start <= 3 < channels.stop:  # tone defaults to 1 outside the raster
            inside = (gx.abs() <= 1) & (gy.abs() <= 1)
            k = 3 - channels.start
            out[k] = torch.where(inside, out[k], torch.ones_like(out[k]))
        return out

    def base_height(self, X, Y):
        return self.crossfall * X + self.slope * Y + self.curvature * Y * Y

    def base_gradient(self, X, Y):
        return self.crossfall, self.slope + 2 * self.curvature * Y

    def surface(self, X: torch.Tensor, Y: torch.Tensor):
        """(Z, dZ/dX, dZ/dY) of the true surface at world points."""
        m = self.sample_maps(X, Y, slice(0, 3))
        bx, by = self.base_gradient(X, Y)
        return self.base_height(X, Y) + m[0], bx + m[1], by + m[2]

    # --------------------------------------------------------------- shading
    def albedo(self, X: torch.Tensor, Y: torch.Tensor, footprint: torch.Tensor):
        """Linear RGB albedo [3, ...] and wetness [...] at surface points seen with a
        pixel ``footprint`` (m). Octaves finer than the footprint fade to their mean."""
        look = self.look
        m = self.sample_maps(X, Y, slice(3, 6))
        tone, wet, paint = m[0], m[1], m[2]
        grain = torch.zeros_like(X)
        period, amp = look.grain, look.aggregate
        for k in range(4):  # aggregate octaves: grain, 2.5x, 6x, 16x
            weight = 1.0 - _smoothstep(0.35, 1.0, footprint / period)
            grain = grain + amp * weight * self.noise.sample(k, X, Y, period * NOISE_TEXELS_PER_FEATURE)
            period, amp = period * 2.5, amp * 0.6
        large = look.tone_var * self.noise.sample(1, X * 0.37, Y * 0.37, 1.5 * NOISE_TEXELS_PER_FEATURE)
        shade = (1.0 + grain.clamp(-2.5, 2.5) * 0.5) * (1.0 + large) * tone
        rgb = torch.stack([c * shade for c in look.albedo]).clamp(0.0, 1.0)
        rgb = self._paint(rgb, X, Y, footprint, paint)
        rgb = rgb * (1.0 - 0.45 * wet)
        return rgb, wet

    def _paint(self, rgb, X, Y, footprint, paint_raster):
        look = self.look
        for xc, width, dash, gap, colour, wear in look.markings:
            half = width / 2 + 0.5 * footprint
            across = 1.0 - _smoothstep(half - footprint, half, (X - xc).abs())
            if dash > 0:
                phase = torch.remainder(Y, dash + gap)
                along = _smoothstep(-footprint, 0.0, phase) * (1.0 - _smoothstep(dash - footprint, dash, phase))
            else:
                along = torch.ones_like(Y)
            worn = (self.noise.sample(2, X, Y, 0.05 * NOISE_TEXELS_PER_FEATURE) * 0.5 + 0.5 - wear).clamp(0, 1) * 2
            alpha = (across * along * worn.clamp(0, 1))
            rgb = rgb * (1 - alpha) + torch.tensor(colour).view(3, *([1] * X.dim())) * alpha
        grey = torch.full_like(rgb, 0.75)
        rgb = rgb * (1 - paint_raster) + grey * paint_raster
        for mx, my, radius, colour in look.markers:
            r = torch.sqrt((X - mx) ** 2 + (Y - my) ** 2)
            alpha = 1.0 - _smoothstep(radius - 0.5 * footprint, radius + 0.5 * footprint, r)
            rgb = rgb * (1 - alpha) + torch.tensor(colour).view(3, *([1] * X.dim())) * alpha
        return rgb

    def shadow(self, X, Y):
        """Cast shadow amount in [0, 1] (world-fixed soft blobs, e.g. trees)."""
        look = self.look
        if look.shadow_amount <= 0:
            return torch.zeros_like(X)
        n = self.noise.sample(3, X, Y, look.shadow_period * NOISE_TEXELS_PER_FEATURE)
        return look.shadow_amount * _smoothstep(0.3, 0.8, n)

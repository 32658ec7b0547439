"""A procedural road: height field, materials and lighting in the road frame.

The road frame L: X right, Y forward (along the road), Z up, metres. The surface is
Z = base(X, Y) + detail(X, Y): ``base`` is analytic (cross-fall, slope, vertical
curvature); ``detail`` holds the damage and furniture (potholes, cracks, bumps,
speed humps, ruts, manholes, patches) rasterised at 1 cm over the strip of road
the cameras look at. Appearance is evaluated where a ray hits: material rasters
for the features plus procedural, tileable noise for the aggregate, filtered by
the pixel footprint so that distant road does not alias. Two filters
(``TEXTURE_FILTERS``): ``prefilter`` (the default) averages each noise octave over
the footprint, a mip pyramid of the noise texture sampled at the footprint's level,
so that a pixel keeps the variance a camera records of texture finer than itself
(the std of a feature-sized noise falls as feature / footprint, and stays surface-
fixed: two views of a point see the same value); ``fade`` (the generator before
the option) fades an octave to its mean where the footprint reaches its period,
which leaves distant road smooth. The ``rsrd`` and ``wide`` looks always fade.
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
#: How the ``broad`` look's noise octaves meet a pixel footprint larger than their features
#: (see the module docstring); ``fade`` is what datasets written before the option hold.
TEXTURE_FILTERS = ("prefilter", "fade")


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
        self._pyramids: dict[int, list[torch.Tensor]] = {}

    def sample(self, k: int, X: torch.Tensor, Y: torch.Tensor, period: float) -> torch.Tensor:
        """Noise ``k`` at world points (any shape), repeating every ``period`` metres."""
        return self._sample_texture(self.tex[k:k + 1], X, Y, period)

    @staticmethod
    def _sample_texture(tex: torch.Tensor, X, Y, period: float) -> torch.Tensor:
        """Bilinear samples of a circularly padded [1, 1, S + 2, S + 2] texture tiled every ``period`` m."""
        S = tex.shape[-1] - 2
        # texel coordinate in [1, S + 1) of the padded texture, mapped to grid_sample's [-1, 1]
        scale = 2.0 * S / (S + 1)
        offset = 2.0 / (S + 1) - 1.0
        grid = torch.stack([torch.remainder(X / period, 1.0) * scale + offset,
                            torch.remainder(Y / period, 1.0) * scale + offset], dim=-1).reshape(1, 1, -1, 2)
        out = F.grid_sample(tex, grid, mode="bilinear", align_corners=True)
        return out.reshape(X.shape)

    def pyramid(self, k: int) -> list[torch.Tensor]:
        """Noise ``k``'s mip levels, circularly padded: level l is the texture averaged over
        2^l x 2^l texels (S / 2^l texels a side), down to one texel."""
        if k not in self._pyramids:
            t = self.tex[k:k + 1, :, 1:-1, 1:-1]
            levels = [F.pad(t, (1, 1, 1, 1), mode="circular")]
            while t.shape[-1] > 1:
                t = F.avg_pool2d(t, 2)
                levels.append(F.pad(t, (1, 1, 1, 1), mode="circular"))
            self._pyramids[k] = levels
        return self._pyramids[k]

    def sample_filtered(self, k: int, X: torch.Tensor, Y: torch.Tensor, period: float,
                        footprint: torch.Tensor) -> torch.Tensor:
        """Noise ``k`` averaged over a ``footprint`` (m) at each point: its mip level log2
        (footprint / texel) (0 where the footprint is under a texel), linear between levels."""
        levels = self.pyramid(k)
        texel = period / self.size
        level = torch.log2((footprint / texel).clamp(min=1.0)).clamp(max=len(levels) - 1)
        out = torch.zeros_like(X)
        for lv in range(int(level.min().floor()), int(level.max().ceil()) + 1):
            w = (1.0 - (level - lv).abs()).clamp(min=0.0)
            if float(w.max()) > 0.0:
                out = out + w * self._sample_texture(levels[lv], X, Y, period)
        return out


@dataclass
class Material:
    """A road surface material of the ``broad`` look (``looks.py`` draws them).

    Albedo = ``albedo`` x (1 + 0.5 aggregate) x (1 + macro) x feature tone, where
    aggregate and macro are sums of noise octaves (``octaves``: (period m, weight);
    periods under ``AGGREGATE_PERIOD`` are aggregate, the rest macro mottling), each
    filtered over the pixel footprint (``TEXTURE_FILTERS``: averaged over it, or faded to
    its mean where the footprint exceeds its period). On top:
    exposed bright stones, dark voids, concrete joints, brushing, patches and
    crack sealant; ``specular`` / ``shininess`` set the sun's specular lobe."""

    family: str
    albedo: tuple[float, float, float]  # linear RGB of the binder / base
    octaves: tuple[tuple[float, float], ...]  # (period m, weight), finest first
    stones: float = 0.0  # 0..1: share of the aggregate that shows as bright exposed stones
    stone_albedo: tuple[float, float, float] = (0.35, 0.34, 0.32)
    voids: float = 0.0  # 0..1: darkness of the voids between stones (open-graded)
    joints: tuple[float, float, float, float] | None = None  # (spacing along m, spacing across m, width m, darkness)
    brushed: float = 0.0  # contrast of transverse brushing / tining grooves (concrete)
    patches: tuple[float, float, float] | None = None  # (cell size m, share of cells patched, tone factor)
    sealant: float = 0.0  # density (0..1) of dark glossy crack-sealant lines
    wetness: float = 0.0  # wetness of the whole surface (0 dry .. 1 soaked), added to the wet patches
    specular: float = 0.0  # strength of the sun's specular reflection on the dry surface
    shininess: float = 10.0  # Blinn-Phong exponent of the dry lobe (higher: tighter, glossier)


#: Octaves with a shorter period are "aggregate" (stones, voids), longer "macro" (mottling).
AGGREGATE_PERIOD = 0.03  # m
#: Specular strength and Blinn-Phong exponent of fully wet or sealed surface.
WET_SPECULAR, WET_SHININESS = 0.6, 120.0
SEALANT_SPECULAR, SEALANT_SHININESS = 0.3, 60.0
#: Octaves of this period and longer (and the broad look's cast shadows) are evaluated
#: every ``MACRO_SUBSAMPLE`` pixels of an image and interpolated.
MACRO_PERIOD = 0.08  # m
MACRO_SUBSAMPLE = 4


@dataclass
class Appearance:
    """Per-sequence look: material, lighting, camera response.

    The fields after ``markers`` are those of the ``broad`` look; their defaults
    reproduce the original renderer exactly (the ``rsrd`` and ``wide`` looks
    leave them alone, so their datasets keep their bytes)."""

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
    material: Material | None = None  # None: the original model (albedo, aggregate, grain, tone_var)
    sun_colour: tuple[float, float, float] = (1.0, 1.0, 1.0)  # RGB factor of the sun irradiance
    ambient_tint: tuple[float, float, float] = (1.0, 1.0, 1.0)  # RGB factor of the ambient irradiance
    shadow_edges: tuple[float, float] = (0.3, 0.8)  # noise levels where a cast shadow begins / is full
    haze_distance: float = 120.0  # m, distance of 1/e haze
    vignette: float = 0.0  # linear darkening of the image corners (0: none, 0.3: corners at 70 %)
    tone_curve: str = "gamma"  # "gamma" or "filmic" (a highlight shoulder before the gamma)
    gamma: float = 2.2
    contrast: float = 0.0  # S-curve on the encoded values: > 0 more contrast, < 0 flatter
    black_level: float = 0.0  # encoded value of black (lifted shadows)
    shot_noise: float = 0.0  # signal-dependent noise: variance shot_noise x value, on top of noise_std
    jpeg_quality: int | None = None  # None: the writer's setting
    right_gain: float = 1.0  # right camera's exposure relative to the left
    right_white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)  # right camera's RGB relative to the left


class RoadScene:
    """One sequence's road. ``detail`` rasters cover X in [x0, x0 + W res], Y in [y0, y0 + H res]."""

    def __init__(self, x0: float, y0: float, width: int, length: int, base: tuple[float, float, float],
                 appearance: Appearance, gen: torch.Generator, texture_filter: str = "fade"):
        if texture_filter not in TEXTURE_FILTERS:
            raise ValueError(f"unknown texture filter {texture_filter!r}; expected one of {TEXTURE_FILTERS}")
        self.texture_filter = texture_filter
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

    # ------------------------------------------------- materials of the broad look
    def _octave(self, k: int, X, Y, footprint, period: float, stretch: float = 1.0, faded: bool = False):
        """Noise octave ``k`` (unit std) with features of ``period`` metres (``stretch``
        times longer across the road) as the footprint filters it -> (rows, noise, fade or
        None for 1) on ``rows`` of the points. ``prefilter`` (unless ``faded``): averaged over
        the footprint, on every point, fade None. ``fade``: faded to zero where the footprint
        exceeds the period (noise x fade); for an image-shaped [H, W] point set, ``rows``
        are those where the octave is not faded out everywhere (the fine octaves cost only
        where they are seen). The stones and voids threshold the faded octave."""
        shift = 17.31 * (k // len(self.noise.tex)) + 3.7 * k
        if self.texture_filter == "prefilter" and not faded:
            n = self.noise.sample_filtered(k % len(self.noise.tex), X / stretch + shift, Y - shift,
                                           period * NOISE_TEXELS_PER_FEATURE, footprint)
            return slice(None), n, None
        ratio = footprint / period
        rows = slice(None)
        if X.dim() == 2:
            live = torch.nonzero((ratio < 1.0).any(dim=1)).flatten()
            if live.numel() == 0:
                return None, None, None
            rows = slice(int(live[0]), int(live[-1]) + 1)
            ratio = ratio[rows]
        # decorrelate octaves that share one of the bank's textures (``shift``)
        n = self.noise.sample(k % len(self.noise.tex), X[rows] / stretch + shift, Y[rows] - shift,
                              period * NOISE_TEXELS_PER_FEATURE)
        if float(ratio.max()) <= 0.35:
            return rows, n, None
        fade = 1.0 - _smoothstep(0.35, 1.0, ratio)
        return rows, n * fade, fade

    @staticmethod
    def low_res(fn, X, Y, footprint=None):
        """``fn(X, Y[, footprint])`` of an image-shaped [H, W] point set evaluated every
        ``MACRO_SUBSAMPLE`` pixels (with that much larger a footprint) and interpolated
        bilinearly: for what is smooth at the pixel scale. Other shapes: evaluated as is."""
        s = MACRO_SUBSAMPLE
        extra = () if footprint is None else (footprint,)
        if X.dim() != 2 or min(X.shape) < 4 * s:
            return fn(X, Y, *extra)
        c = slice(s // 2, None, s)
        extra = () if footprint is None else (footprint[c, c] * s,)
        low = fn(X[c, c], Y[c, c], *extra)
        return F.interpolate(low[None, None], size=tuple(X.shape), mode="bilinear", align_corners=False)[0, 0]

    def _mean_coverage(self, k: int, lo: float, hi: float) -> float:
        """Mean of smoothstep(lo, hi, noise k) over the texture: what a thresholded
        octave averages to where the footprint has faded it."""
        return float(_smoothstep(lo, hi, self.noise.tex[k % len(self.noise.tex)]).mean())

    def _octave_sum(self, X, Y, footprint, octaves, keep: int | None = None):
        """Sum of weighted octaves ((k, period, weight), ...) at the points, and the
        ``_octave`` result of octave ``keep`` (None if not asked for)."""
        out = torch.zeros_like(X)
        kept = None
        for k, period, weight in octaves:
            rows, n, fade = self._octave(k, X, Y, footprint, period)
            if k == keep:
                kept = (rows, n, fade) if self.texture_filter == "fade" else \
                    self._octave(k, X, Y, footprint, period, faded=True)
            if rows is not None:
                out[rows] += weight * n
        return out, kept

    def material_albedo(self, X: torch.Tensor, Y: torch.Tensor, footprint: torch.Tensor):
        """The ``broad`` look's surface (``look.material``): linear RGB albedo [3, ...],
        wetness [...], specular strength [...] and Blinn-Phong exponent [...] at surface
        points seen with a pixel ``footprint`` (m); see ``Material``. On an image-shaped
        [H, W] point set the octaves of ``MACRO_PERIOD`` and longer (smooth at the pixel
        scale) are evaluated every ``MACRO_SUBSAMPLE`` pixels and interpolated."""
        mat = self.look.material
        m = self.sample_maps(X, Y, slice(3, 6))
        tone, wet, paint = m[0], m[1], m[2]
        fine = [(k, p, w) for k, (p, w) in enumerate(mat.octaves) if w > 0 and p < AGGREGATE_PERIOD]
        mid = [(k, p, w) for k, (p, w) in enumerate(mat.octaves) if w > 0 and AGGREGATE_PERIOD <= p < MACRO_PERIOD]
        coarse = [(k, p, w) for k, (p, w) in enumerate(mat.octaves) if w > 0 and p >= MACRO_PERIOD]
        # the dominant aggregate octave also makes the stones and voids
        stone_k = max(fine, key=lambda o: o[2])[0] if fine and (mat.stones > 0 or mat.voids > 0) else None
        agg, kept = self._octave_sum(X, Y, footprint, fine, keep=stone_k)
        macro, _ = self._octave_sum(X, Y, footprint, mid)
        macro = macro + self.low_res(lambda x, y, f: self._octave_sum(x, y, f, coarse)[0], X, Y, footprint)
        shade = (1.0 + 0.5 * agg.clamp(-2.5, 2.5)) * (1.0 + macro.clamp(-0.8, 2.0)) * tone
        rgb = torch.stack([c * shade for c in mat.albedo])
        if kept is not None:  # stones and voids; beyond the octave's fade, their mean
            k = stone_k
            rows, n, fade = kept
            if rows is not None:
                if fade is None:
                    fade = torch.ones_like(n)
                n = n / fade.clamp(min=1e-3)  # the unfaded noise where the octave is visible
                sub = rgb[:, rows]
                if mat.stones > 0:  # bright exposed stones
                    st = fade * _smoothstep(0.4, 1.2, n) + (1 - fade) * self._mean_coverage(k, 0.4, 1.2)
                    st = mat.stones * st
                    stones = torch.tensor(mat.stone_albedo).view(3, *([1] * X.dim())) * tone[rows][None]
                    sub = sub * (1 - st) + stones * st
                if mat.voids > 0:  # dark voids between the stones (open-graded)
                    v = fade * _smoothstep(0.3, 1.1, -n) + (1 - fade) * self._mean_coverage(k, -1.1, -0.3)
                    sub = sub * (1 - 0.8 * mat.voids * v)
                rgb[:, rows] = sub
        if mat.brushed > 0:  # transverse grooves: 1 cm along the road, 6 x longer across
            rows, n, _ = self._octave(len(mat.octaves), X, Y, footprint, 0.01, stretch=6.0)
            if rows is not None:
                rgb[:, rows] *= 1.0 + mat.brushed * n.clamp(-2.5, 2.5)
        if mat.patches is not None:
            rgb = rgb * self._patches(X, Y, footprint, *mat.patches)[None]
        glossy = torch.zeros_like(X)  # sealed joints and cracks: dark and shiny
        if mat.joints is not None:
            along, across, width, dark = mat.joints
            a = torch.maximum(self._lines(Y, along, width, footprint),
                              self._lines(X - 0.37 * across, across, width, footprint))
            rgb = rgb * (1 - dark * a)
            glossy = torch.maximum(glossy, a * dark)
        if mat.sealant > 0:
            a = self._sealant(X, Y, footprint, mat.sealant)
            rgb = rgb * (1 - 0.75 * a)
            glossy = torch.maximum(glossy, a)
        rgb = rgb.clamp(0.0, 1.0)
        rgb = self._paint(rgb, X, Y, footprint, paint, sparse=True)
        if mat.wetness > 0:
            wet = (wet + mat.wetness).clamp(0.0, 1.0)
        rgb = rgb * (1.0 - 0.45 * wet)
        spec = mat.specular + SEALANT_SPECULAR * glossy + WET_SPECULAR * wet
        shininess = mat.shininess + (SEALANT_SHININESS - mat.shininess) * glossy
        shininess = shininess + (WET_SHININESS - shininess) * wet
        return rgb, wet, spec, shininess

    @staticmethod
    def _lines(coord, spacing: float, width: float, footprint):
        """Coverage of lines of ``width`` every ``spacing`` m along ``coord``, filtered
        over the footprint (wider and fainter when unresolved, same mean)."""
        r = torch.remainder(coord, spacing)
        dist = torch.minimum(r, spacing - r)
        eff = torch.clamp(footprint, min=width)
        return (width / eff) * (1.0 - _smoothstep(0.5 * (eff - footprint), 0.5 * (eff + footprint), dist))

    def _patches(self, X, Y, footprint, cell: float, share: float, tone: float):
        """Tone factor of rectangular patches: a share of the cells of a cell x 1.7 cell
        grid holds a patch inset by a random margin, each with its own tone around ``tone``."""
        u, v = X / cell + 0.5, Y / (1.7 * cell)
        iu, iv = torch.floor(u), torch.floor(v)

        def hash01(salt):
            return torch.frac(torch.sin(iu * 127.1 + iv * 311.7 + salt) * 43758.5453).abs()

        fu, fv = u - iu, v - iv
        mu, mv = 0.05 + 0.3 * hash01(1.3), 0.05 + 0.3 * hash01(2.9)
        eu, ev = footprint / cell, footprint / (1.7 * cell)
        inside = ((_smoothstep(mu - eu, mu, fu) * (1 - _smoothstep(1 - mu, 1 - mu + eu, fu)))
                  * (_smoothstep(mv - ev, mv, fv) * (1 - _smoothstep(1 - mv, 1 - mv + ev, fv))))
        alpha = inside * (hash01(0.0) < share).float()
        return 1.0 + alpha * (tone * (0.8 + 0.4 * hash01(4.1)) - 1.0)

    def _sealant(self, X, Y, footprint, density: float):
        """Coverage of winding crack-sealant lines (2.5 cm wide along the zero set of a
        0.7 m noise), present where a 4 m noise exceeds a level set by ``density``."""
        feature, width = 0.7, 0.025
        n = self.noise.sample(2, X + 5.3, Y - 2.1, feature * NOISE_TEXELS_PER_FEATURE)
        eff = torch.clamp(footprint, min=width)
        line = (width / eff) * torch.exp(-(n * feature / eff) ** 2)
        where = self.noise.sample(0, X * 0.5 - 11.0, Y * 0.5 + 7.0, 2.0 * NOISE_TEXELS_PER_FEATURE)
        return line * _smoothstep(1.0 - 2.0 * density, 1.4 - 2.0 * density, where)

    def _marking_alpha(self, X, Y, footprint, xc, width, dash, gap, wear):
        half = width / 2 + 0.5 * footprint
        across = 1.0 - _smoothstep(half - footprint, half, (X - xc).abs())
        if dash > 0:
            phase = torch.remainder(Y, dash + gap)
            along = _smoothstep(-footprint, 0.0, phase) * (1.0 - _smoothstep(dash - footprint, dash, phase))
        else:
            along = torch.ones_like(Y)
        worn = (self.noise.sample(2, X, Y, 0.05 * NOISE_TEXELS_PER_FEATURE) * 0.5 + 0.5 - wear).clamp(0, 1) * 2
        return across * along * worn.clamp(0, 1)

    def _paint(self, rgb, X, Y, footprint, paint_raster, sparse: bool = False):
        """Lane markings, the paint raster and test markers over ``rgb``. ``sparse``:
        evaluate each marking only where it can cover (the same values, less work)."""
        look = self.look
        for xc, width, dash, gap, colour, wear in look.markings:
            if sparse:
                idx = ((X - xc).abs() < width / 2 + 0.5 * footprint).flatten().nonzero().squeeze(1)
                if idx.numel() == 0:
                    continue
                pick = [t.flatten().index_select(0, idx) for t in (X, Y, footprint)]
                alpha = self._marking_alpha(*pick, xc, width, dash, gap, wear)
                flat = rgb.view(3, -1)
                painted = flat.index_select(1, idx) * (1 - alpha) + torch.tensor(colour)[:, None] * alpha
                flat.index_copy_(1, idx, painted)
                continue
            alpha = self._marking_alpha(X, Y, footprint, xc, width, dash, gap, wear)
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
        return look.shadow_amount * _smoothstep(*look.shadow_edges, n)

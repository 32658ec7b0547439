"""Inference copies of bevgs models: the same weights and maths, arranged for CPU speed.

    fast = fuse_for_inference(model)     # a copy in eval mode; ``model`` is left as it is
    out = fast(image, K, R_vert2cam, R_l2c=R_l2c)   # the model's outputs, to float rounding
    fast = inference_model(model)        # the same copy, made once per state of the weights

The copy computes what the model computes in eval mode; only the order of the float
operations changes. What it changes, with the shipped model's prediction time after each
step, measured side by side (CPU time, 2 threads, a shared machine, ``bench/model.py``):

* every BatchNorm is folded into the convolution before it (``fold_batchnorm``): the
  running statistics and the affine become the convolution's weight and bias (x1.04);
* the 2D convolutions' weights are channels_last (``channels_last``), so the encoders and
  decoders run without a layout change between layers (x1.16 in all);
* the height fusion's 1x1x1 convolutions are matrix products and its weighted sum over the
  anchors an einsum (``LeanHeightFusion``; x1.21);
* with the colour skip, the texture branch assembles the decoder's input channels_last and
  never forms the SH head's 59-channel concatenation on the Gaussian grid: the head's first
  convolution is split into one over the up-sampled features and one over the skip's
  patches (``SplitConv2d``: a convolution of a concatenation is the sum of the
  convolutions of its parts); the SH come out of the channels_last head already in the
  Gaussians' order (``InferenceTexture``; x1.46).

The plain modules stay the reference: ``tests/test_inference.py`` holds every fast part
and the whole copy to them. A training model is never changed (the copy's BatchNorms
are gone, so it has nothing to train).
"""

from __future__ import annotations

import copy
import itertools
import weakref

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from ..render import SH_C0
from .bevgs import BEVGS
from .geometry import HeightFusion
from .texture import KERNEL_GAIN, MODULATION_GAIN, SHHead, TextureNet, colour_dc

#: Convolution -> BatchNorm pairs inside timm's EfficientNet and MobileNetV3 blocks, in forward order.
TIMM_PAIRS = {
    "InvertedResidual": (("conv_s2d", "bn_s2d"), ("conv_pw", "bn1"), ("conv_dw", "bn2"), ("conv_pwl", "bn3")),
    "DepthwiseSeparableConv": (("conv_s2d", "bn_s2d"), ("conv_dw", "bn1"), ("conv_pw", "bn2")),
    "EfficientNetFeatures": (("conv_stem", "bn1"),),
    "MobileNetV3Features": (("conv_stem", "bn1"),),
}
#: A convolution folds into the BatchNorm of its own dimension only.
FOLDABLE = ((nn.Conv2d, nn.BatchNorm2d), (nn.Conv3d, nn.BatchNorm3d))

# ------------------------------------------------------------ BatchNorm folding


def conv_bn_pairs(module: nn.Module) -> list[tuple[str, str]]:
    """Names of the (convolution, BatchNorm) children of ``module`` that run one after the
    other: consecutive children of an ``nn.Sequential``, the known pairs of timm's blocks."""
    if isinstance(module, nn.Sequential):
        names = list(module._modules)
        return list(zip(names, names[1:]))
    return [p for p in TIMM_PAIRS.get(type(module).__name__, ()) if all(n in module._modules for n in p)]


def after_norm(bn: nn.Module) -> nn.Module:
    """What is left of a BatchNorm once folded: timm's ``BatchNormAct2d`` keeps its activation
    (its dropout is the identity in eval mode), a plain BatchNorm nothing."""
    act = getattr(bn, "act", None)
    return act if isinstance(act, nn.Module) else nn.Identity()


def fold_batchnorm(module: nn.Module) -> int:
    """Fold every BatchNorm of ``module`` into the convolution before it, in place (eval
    statistics: give it a copy in eval mode, ``fuse_for_inference`` does). Returns how many."""
    if module.training:
        raise ValueError("fold_batchnorm folds the running statistics: put the module in eval mode first")
    folded = 0
    for parent in module.modules():
        for conv_name, bn_name in conv_bn_pairs(parent):
            conv, bn = parent._modules[conv_name], parent._modules[bn_name]
            if not any(isinstance(conv, c) and isinstance(bn, b) for c, b in FOLDABLE):
                continue
            if not bn.track_running_stats or bn.running_mean is None or conv.out_channels != bn.num_features:
                continue
            parent._modules[conv_name] = fuse_conv_bn_eval(conv, bn)
            parent._modules[bn_name] = after_norm(bn)
            folded += 1
    return folded


# ------------------------------------------------------------ layout


def channels_last(module: nn.Module) -> nn.Module:
    """Every 2D convolution's weight channels_last (in place): convolutions then keep their
    activations channels_last from the first layer on."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
    return module


def channels_last_cat(parts: list[torch.Tensor]) -> torch.Tensor:
    """``torch.cat(parts, dim=1)`` of [B, C_i, h, w] maps, written channels_last (the layout
    the convolution that reads it wants) in one pass. Traced (ONNX), the plain concatenation:
    a graph has no memory layout, and the exporter takes no ``out=``."""
    if torch.jit.is_tracing():
        return torch.cat(parts, dim=1)
    B, _, h, w = parts[0].shape
    out = torch.empty((B, sum(p.shape[1] for p in parts), h, w), dtype=parts[0].dtype, device=parts[0].device,
                      memory_format=torch.channels_last)
    return torch.cat(parts, dim=1, out=out)


def channels_last_shift(x: torch.Tensor, value: float) -> torch.Tensor:
    """``x + value`` for a [B, C, h, w] map, written channels_last in one pass (traced: ``x + value``)."""
    if torch.jit.is_tracing():
        return x + value
    return torch.add(x, value, out=torch.empty_like(x, memory_format=torch.channels_last))


# ------------------------------------------------------------ split convolution


class SplitConv2d(nn.Module):
    """A convolution over ``cat([a, b], dim=1)`` as conv_a(a) + conv_b(b): the same weights,
    split at channel ``split``, without the concatenation (the bias goes with ``a``)."""

    def __init__(self, conv: nn.Conv2d, split: int):
        super().__init__()
        if conv.groups != 1 or not 0 < split < conv.in_channels:
            raise ValueError(f"cannot split a convolution of {conv.in_channels} channels (groups "
                             f"{conv.groups}) at {split}")
        self.a, self.b = (self.part(conv, sl, bias) for sl, bias in ((slice(0, split), True),
                                                                     (slice(split, None), False)))

    @staticmethod
    def part(conv: nn.Conv2d, channels: slice, bias: bool) -> nn.Conv2d:
        w = conv.weight.detach()[:, channels]
        out = nn.Conv2d(w.shape[1], conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                        conv.dilation, bias=bias and conv.bias is not None, padding_mode=conv.padding_mode)
        out = out.to(w)
        out.weight.data = w.clone()
        if out.bias is not None:
            out.bias.data = conv.bias.detach().clone()
        return out

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return self.a(a) + self.b(b)


# ------------------------------------------------------------ height fusion


def pointwise(conv: nn.Conv3d) -> tuple[torch.Tensor, torch.Tensor | None]:
    """A 1x1x1 convolution's (weight [out, in], bias [out] or None)."""
    if conv.kernel_size != (1, 1, 1) or conv.groups != 1 or conv.stride != (1, 1, 1):
        raise ValueError(f"not a pointwise convolution: {conv}")
    b = conv.bias
    return conv.weight.detach().flatten(1).clone(), None if b is None else b.detach().clone()


class LeanHeightFusion(nn.Module):
    """``HeightFusion`` with its 1x1x1 convolutions as matrix products over the voxels and its
    weighted sum over the anchors an einsum (the same weights, the same maths).

    F_vox [B, C, 164, 64, N_z], valid [B, 164, 64, N_z] -> (F_bev [B, C, 164, 64], weights).
    """

    def __init__(self, fusion: HeightFusion):
        super().__init__()
        layers = list(fusion.score)
        w_in, b_in = pointwise(layers[0])
        w_out, b_out = pointwise(layers[-1])
        self.register_buffer("w_in", w_in)
        self.register_buffer("b_in", b_in)
        self.register_buffer("w_out", w_out)
        self.register_buffer("b_out", b_out)
        self.body = nn.Sequential(*layers[1:-1])  # norm, ReLU, 3x3x3 convolutions

    @staticmethod
    def project(w: torch.Tensor, b: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        """[B, C_in, *S] -> [B, C_out, *S]: w @ x (+ b) at every voxel."""
        y = torch.matmul(w, x.reshape(x.shape[0], x.shape[1], -1))
        if b is not None:
            y = y + b[:, None]
        return y.reshape(x.shape[0], w.shape[0], *x.shape[2:])

    def forward(self, f_vox, valid):
        hidden = self.body(self.project(self.w_in, self.b_in, f_vox))
        weights = HeightFusion.anchor_weights(self.project(self.w_out, self.b_out, hidden).squeeze(1), valid)
        B, C, nz, nx, n = f_vox.shape
        f_bev = torch.einsum("bcpn,bpn->bcp", f_vox.reshape(B, C, nz * nx, n),
                             weights.to(f_vox.dtype).reshape(B, nz * nx, n))
        return f_bev.reshape(B, C, nz, nx), weights


# ------------------------------------------------------------ texture branch


class InferenceSHHead(nn.Module):
    """``SHHead`` with its first convolution split at the up-sampled features / colour-skip
    boundary (``SplitConv2d``): the 59-channel concatenation on the Gaussian grid is never
    formed. Returns the head's raw output (before the DC reparameterisation, which the
    texture branch's tail applies)."""

    def __init__(self, head: SHHead, extra: int):
        super().__init__()
        first = head.conv[0]
        self.first = SplitConv2d(first, first.in_channels - extra)
        self.rest = head.conv[1:]
        self.upsample, self.n_coeffs = head.upsample, head.n_coeffs

    def forward(self, x: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        """[B, C, nz_t, nx_t], extra [B, extra, nz_g, nx_g] -> [B, 3 (L+1)^2 + k^2, nz_g, nx_g]."""
        if self.upsample > 1:
            x = F.interpolate(x, scale_factor=self.upsample, mode="bilinear", align_corners=False)
        return self.rest(self.first(x, extra.to(x.dtype)))


class InferenceTexture(nn.Module):
    """``TextureNet.forward`` with the elevation query and the colour skip, for inference: the
    decoder's input assembled channels_last, the ``InferenceSHHead``, the SH read from the
    channels_last head output in the Gaussians' order. The same outputs as the branch; the
    branch itself stays inside (``.texture``), whole."""

    def __init__(self, texture: TextureNet):
        super().__init__()
        if texture.skip != "colour" or texture.query_mode != "elevation" or not isinstance(texture.head, SHHead):
            raise ValueError("InferenceTexture takes a texture branch with the colour skip, the elevation "
                             "query and an SHHead")
        self.texture = texture
        self.head = InferenceSHHead(texture.head, extra=3 * texture.patch ** 2)
        self.gaussian_grid, self.texture_grid = texture.gaussian_grid, texture.texture_grid
        self.skip, self.query_mode, self.patch = texture.skip, texture.query_mode, texture.patch

    def base_colour(self, patch: torch.Tensor, modulation: torch.Tensor) -> torch.Tensor:
        """``TextureNet.base_colour``, accumulated one patch offset at a time (the order of the
        sum it takes, without its [B, 3, k^2, nz, nx] product)."""
        t = self.texture
        B, _, nz, nx = patch.shape
        k2 = self.patch ** 2
        w = t.kernel_delta[:, None, None] + KERNEL_GAIN * t.kernel[:, None, None] + MODULATION_GAIN * modulation
        p = patch.reshape(B, 3, k2, nz, nx)
        rgb = p[:, :, 0] * w[:, None, 0]
        for i in range(1, k2):
            rgb += p[:, :, i] * w[:, None, i]
        return rgb

    def outputs(self, raw: torch.Tensor, gauss: torch.Tensor, base_valid: torch.Tensor, valid: torch.Tensor) -> dict:
        """The branch's output dict from the head's raw output (``TextureNet.forward``'s tail)."""
        B, _, nz, nx = raw.shape
        K = self.head.n_coeffs
        n = 3 * K
        rgb = self.base_colour(gauss, raw[:, n:].contiguous())  # channel-major, as the patches
        base = torch.where(base_valid[:, None], rgb, torch.full_like(rgb, 0.5)).permute(0, 2, 3, 1)  # [B, nz, nx, 3]
        point_major = raw.permute(0, 2, 3, 1)  # [B, nz, nx, channels]: a view of a channels_last map
        dc = point_major[..., :3] / SH_C0 + colour_dc(base).to(raw.dtype)
        sh = torch.cat([dc, point_major[..., 3:n]], dim=-1).reshape(B, nz * nx, K, 3)
        return {"sh": sh, "query_valid": valid, "base_rgb": base.reshape(B, nz * nx, 3),
                "base_valid": base_valid.reshape(B, nz * nx)}

    def forward(self, image, K, R_vert2cam, elevation, features=None):
        t = self.texture
        features = t.image_features(image, features)
        f_bev, valid = t.query(features, K, R_vert2cam, elevation)
        cells, gauss, base_valid = t.colour_skip(image, K, R_vert2cam, elevation)
        dtype = f_bev.dtype
        x = t.decoder(channels_last_cat([f_bev, valid[:, None].to(dtype), cells.to(dtype) - 0.5]))
        raw = self.head(x, channels_last_shift(gauss, -0.5))
        return self.outputs(raw, gauss, base_valid, valid)


# ------------------------------------------------------------ the copy


def replace_modules(root: nn.Module, cls: type, make) -> int:
    """Replace every submodule of type ``cls`` under ``root`` by ``make(it)``, in place."""
    targets = [(parent, name) for parent in root.modules() for name, child in parent._modules.items()
               if type(child) is cls]
    for parent, name in targets:
        parent._modules[name] = make(parent._modules[name])
    return len(targets)


def fuse_for_inference(model: nn.Module) -> nn.Module:
    """An inference copy of ``model`` (eval mode, no gradients): BatchNorms folded, 2D
    convolutions channels_last, the lean height fusion, and for a full model with the colour
    skip the ``InferenceTexture``. The copy traces to ONNX too (``export_onnx`` takes it;
    onnxruntime, which makes its own fusions, ran it no faster than the model's own graph).
    ``model`` itself is not changed."""
    fast = copy.deepcopy(model).eval()
    fast.requires_grad_(False)
    fold_batchnorm(fast)
    replace_modules(fast, HeightFusion, LeanHeightFusion)
    if isinstance(fast, BEVGS) and fast.texture.skip == "colour" and fast.texture.query_mode == "elevation":
        fast.texture = InferenceTexture(fast.texture)
    return channels_last(fast)


def weights_stamp(model: nn.Module) -> tuple:
    """Where every parameter and buffer of ``model`` lives and how often it was written (a
    step of training, ``load_state_dict`` or ``.to`` changes it; a tensor made in inference
    mode keeps no count, so only its place is compared)."""
    return tuple((t.data_ptr(), None if t.is_inference() else t._version, t.dtype, t.device)
                 for t in itertools.chain(model.parameters(), model.buffers()))


_COPIES: "weakref.WeakKeyDictionary[nn.Module, tuple]" = weakref.WeakKeyDictionary()


def inference_model(model):
    """``fuse_for_inference(model)``, made once and reused while ``model``'s weights stay as
    they are (a model trained on, reloaded or moved gets a fresh copy). What is not a torch
    module (an ``OnnxModel``) is returned as it is."""
    if not isinstance(model, nn.Module):
        return model
    stamp = weights_stamp(model)
    kept = _COPIES.get(model)
    if kept is None or kept[0] != stamp:
        kept = (stamp, fuse_for_inference(model))
        _COPIES[model] = kept
    return kept[1]

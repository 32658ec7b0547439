"""The inference copy (``bevgs.model.inference``) against the plain modules: every fast part
on its own, then whole models, the shipped one included, and the paths that use it."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from bevgs.config import get_preset
from bevgs.deploy.onnx_export import check_inputs
from bevgs.model import BEVGS, FeatureEncoder, TextureNet
from bevgs.model.geometry import HeightFusion
from bevgs.model.inference import (InferenceTexture, LeanHeightFusion, SplitConv2d, channels_last, channels_last_cat,
                                   channels_last_shift, fold_batchnorm, fuse_for_inference, inference_model)

torch.set_num_threads(2)


def close(a, b, atol, rtol=0.0):
    torch.testing.assert_close(a, b, atol=atol, rtol=rtol)


def randomise_norms(model: nn.Module, seed: int = 0) -> nn.Module:
    """Running statistics and affines far from the identity, so that folding them is tested."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d, nn.GroupNorm)):
                n = m.weight.shape[0]
                m.weight.copy_(0.5 + torch.rand(n, generator=g))
                m.bias.copy_(0.2 * torch.randn(n, generator=g))
                if isinstance(m, nn.modules.batchnorm._BatchNorm):
                    m.running_mean.copy_(0.3 * torch.randn(n, generator=g))
                    m.running_var.copy_(0.5 + torch.rand(n, generator=g))
    return model


def small_cfg(**model):
    torch.manual_seed(0)  # the networks built from it start from the same weights every run
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    for k, v in model.items():
        setattr(cfg.model, k, v)
    return cfg


def camera_inputs(cfg, batch: int = 1) -> dict:
    return check_inputs(tuple(cfg.data.input_size), batch=batch)


# ------------------------------------------------------------------ parts


@pytest.mark.parametrize("act", [nn.SiLU(), nn.ReLU(), nn.ReLU6(), nn.Identity()])
def test_folded_batchnorm_gives_the_outputs_of_conv_then_norm(act):
    net = nn.Sequential(nn.Conv2d(5, 7, 3, padding=1, bias=False), nn.BatchNorm2d(7), act,
                        nn.Conv2d(7, 4, 1), nn.BatchNorm2d(4))
    net = randomise_norms(net).eval()
    x = torch.randn(2, 5, 9, 11)
    folded = copy.deepcopy(net)
    assert fold_batchnorm(folded) == 2
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules())
    with torch.no_grad():
        close(folded(x), net(x), atol=1e-5)
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(copy.deepcopy(net).train())


def test_folding_holds_for_timm_blocks_and_3d_convolutions():
    enc = randomise_norms(FeatureEncoder("tf_efficientnet_lite0", 16, pretrained=False)).eval()
    fusion = randomise_norms(nn.Sequential(nn.Conv3d(6, 4, 1, bias=False), nn.BatchNorm3d(4), nn.ReLU())).eval()
    x = torch.rand(1, 3, 66, 120)
    v = torch.randn(1, 6, 5, 4, 3)
    f_enc, f_fusion = copy.deepcopy(enc), copy.deepcopy(fusion)
    assert fold_batchnorm(f_enc) == sum(isinstance(m, nn.BatchNorm2d) for m in enc.modules())  # every one
    assert fold_batchnorm(f_fusion) == 1
    with torch.no_grad():
        close(f_enc(x), enc(x), atol=1e-4, rtol=1e-4)
        close(f_fusion(v), fusion(v), atol=1e-5)


def test_a_split_convolution_is_the_convolution_of_the_concatenation():
    conv = nn.Conv2d(9, 5, 3, padding=1)
    a, b = torch.randn(2, 6, 8, 7), torch.randn(2, 3, 8, 7)
    with torch.no_grad():
        close(SplitConv2d(conv, 6)(a, b), conv(torch.cat([a, b], 1)), atol=1e-5)
    with pytest.raises(ValueError, match="cannot split"):
        SplitConv2d(conv, 9)


def test_channels_last_helpers_keep_the_values():
    parts = [torch.randn(2, c, 5, 6) for c in (3, 1, 4)]
    cat = channels_last_cat(parts)
    assert cat.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(cat, torch.cat(parts, 1))
    shifted = channels_last_shift(parts[0], -0.5)
    assert shifted.is_contiguous(memory_format=torch.channels_last) and torch.equal(shifted, parts[0] - 0.5)


@pytest.mark.parametrize("norm", ["group", "batch"])
def test_lean_height_fusion_matches_height_fusion(norm):
    fusion = randomise_norms(HeightFusion(16, norm=norm)).eval()
    g = torch.Generator().manual_seed(1)
    f_vox = torch.randn(2, 16, 12, 7, 5, generator=g)
    valid = torch.rand(2, 12, 7, 5, generator=g) > 0.3
    valid[0, 0, 0] = False  # a cell with no visible anchor: uniform weights
    lean = copy.deepcopy(fusion)
    if norm == "batch":
        fold_batchnorm(lean)
    lean = LeanHeightFusion(lean)
    with torch.no_grad():
        (a, wa), (b, wb) = lean(f_vox, valid), fusion(f_vox, valid)
    close(a, b, atol=1e-5)
    close(wa, wb, atol=1e-6)


@pytest.mark.slow
def test_inference_texture_matches_the_texture_branch():
    cfg = small_cfg(channels=8)
    cfg.data.image_scale = 0.25
    H, W = cfg.data.input_size
    net = randomise_norms(TextureNet(cfg.model, (H, W))).eval()
    with torch.no_grad():  # a head far from its zero start, so the SH and the kernel modulation matter
        net.head.conv[-1].weight.normal_(std=0.1)
        net.kernel.normal_(std=0.02)
    inp = camera_inputs(cfg, batch=2)
    elevation = 2.0 * torch.randn(2, 164, 64)
    fast = copy.deepcopy(net)
    fold_batchnorm(fast)
    fast = channels_last(InferenceTexture(fast))
    with torch.no_grad():
        a = fast(inp["image"], inp["K"], inp["R_vert2cam"], elevation)
        b = net(inp["image"], inp["K"], inp["R_vert2cam"], elevation)
    assert set(a) == set(b)
    for k in ("sh", "base_rgb"):
        close(a[k], b[k], atol=1e-5, rtol=1e-5)
    for k in ("query_valid", "base_valid"):
        assert torch.equal(a[k], b[k])
    with pytest.raises(ValueError, match="colour skip"):
        InferenceTexture(TextureNet(small_cfg(channels=8, texture_skip="none").model, (H, W)))


# ------------------------------------------------------------------ whole models


@pytest.mark.slow
def test_the_shipped_model_fused_gives_its_outputs(shipped):
    """The issue allows 0.01 cm of AAE; the copy stays four orders of magnitude inside."""
    model = shipped.model
    before = {k: v.clone() for k, v in model.state_dict().items()}
    fast = fuse_for_inference(model)
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    assert any(isinstance(m, nn.BatchNorm2d) for m in model.modules())  # the model itself is left alone
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    inp = camera_inputs(shipped.config, batch=2)
    with torch.no_grad():
        a = fast(inp["image"], inp["K"], inp["R_vert2cam"], R_l2c=inp["R_l2c"])
        b = model(inp["image"], inp["K"], inp["R_vert2cam"], R_l2c=inp["R_l2c"])
    assert set(a) == set(b)
    close(a["elevation"], b["elevation"], atol=1e-4)  # cm
    close(a["uncertainty"], b["uncertainty"], atol=1e-4)
    close(a["sh"], b["sh"], atol=1e-4)
    close(a["gaussians"].means, b["gaussians"].means, atol=1e-6)
    close(a["base_rgb"], b["base_rgb"], atol=1e-5)
    assert torch.equal(a["base_valid"], b["base_valid"]) and torch.equal(a["query_valid"], b["query_valid"])


def max_diff(a: dict, b: dict, key: str) -> float:
    return float((a[key] - b[key]).abs().max())


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["anchors", "shared"])
def test_the_ablations_fuse_too(arch):
    """An untrained network amplifies rounding (the channels_last layout alone moves its
    elevation by ~1e-4 cm), so it is held to that: the copy differs by rounding, no more."""
    cfg = small_cfg(channels=8, n_anchors=4)
    model = randomise_norms(BEVGS(cfg.model, cfg.data.input_size, texture_arch=arch)).eval()
    fast = fuse_for_inference(model)
    assert isinstance(fast.texture, InferenceTexture) == (arch == "shared")  # anchors: the plain branch, folded
    inp = camera_inputs(cfg)
    with torch.no_grad():
        a, b, c = (m(inp["image"], inp["K"], inp["R_vert2cam"], R_l2c=inp["R_l2c"])
                   for m in (fast, model, channels_last(copy.deepcopy(model))))
    for key in ("elevation", "sh"):
        assert max_diff(a, b, key) <= 10 * max_diff(c, b, key) + 1e-6, key


@pytest.mark.slow
def test_inference_model_is_made_once_per_state_of_the_weights():
    cfg = small_cfg(channels=8, n_anchors=4)
    model = BEVGS(cfg.model, cfg.data.input_size).eval()
    fast = inference_model(model)
    assert inference_model(model) is fast
    with torch.no_grad():
        next(model.texture.parameters()).add_(1.0)  # what a training step does
    assert inference_model(model) is not fast
    other = object()
    assert inference_model(other) is other  # an OnnxModel runs as it is


@pytest.mark.slow
def test_predict_runs_the_inference_copy_made_once(shipped, monkeypatch):
    import numpy as np

    import bevgs.model.inference as inference
    from bevgs.frames import StereoCamera
    from bevgs.infer.reconstruct import predict

    made = []
    real = inference.fuse_for_inference
    monkeypatch.setattr(inference, "fuse_for_inference", lambda m, **k: made.append(m) or real(m, **k))
    inp = camera_inputs(shipped.config)
    H, W = shipped.config.data.input_size
    cam = StereoCamera(inp["K"][0].double().numpy(), inp["R_vert2cam"][0].double().numpy(), 0.12, W, H)
    R_l2c = inp["R_l2c"][0].double().numpy()
    recs = [predict(shipped.model, inp["image"], cam, R_l2c=R_l2c) for _ in range(2)]
    # once: by the first call, or already by an earlier test of the run (the shipped model is shared)
    assert len(made) <= 1 and all(m is shipped.model for m in made)
    with torch.no_grad():
        ref = shipped.model(inp["image"], inp["K"], inp["R_vert2cam"], R_l2c=inp["R_l2c"])
    seen = np.isfinite(recs[1].elevation)
    assert seen.sum() > 1000
    np.testing.assert_allclose(recs[1].elevation[seen], ref["elevation"][0].numpy()[seen], atol=1e-4)
    torch.testing.assert_close(recs[1].gaussians.sh, ref["sh"][0], atol=1e-4, rtol=0)


@pytest.mark.slow
def test_the_copy_exports_to_onnx(shipped, tmp_path):
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    pytest.importorskip("onnx", reason="the onnx extra is not installed")
    from bevgs.deploy import OnnxModel
    from bevgs.deploy.onnx_export import export_onnx

    export_onnx(fuse_for_inference(shipped.model), shipped.config, tmp_path / "fast.onnx")
    inp = camera_inputs(shipped.config)
    got = OnnxModel(tmp_path / "fast.onnx").run(*(inp[k].numpy() for k in ("image", "K", "R_vert2cam", "R_l2c")))
    with torch.no_grad():
        ref = shipped.model(inp["image"], inp["K"], inp["R_vert2cam"], R_l2c=inp["R_l2c"])
    close(torch.from_numpy(got["elevation"]), ref["elevation"], atol=1e-4)
    close(torch.from_numpy(got["sh"]), ref["sh"], atol=1e-4)

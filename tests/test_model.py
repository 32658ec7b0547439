"""Geometry branch: shapes, the view transform against a NumPy pinhole, weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevgs.config import get_preset
from bevgs.frames import GEOMETRY_GRID, anchor_ys, backproject, project, scale_intrinsics, vert2cam
from bevgs.model import (BackboneError, FlatRoad, GeometryNet, RoadBEVNet, build_geometry_model,
                         create_timm_backbone, feature_intrinsics, sample_features)
from bevgs.model.geometry import HeightFusion, anchor_points, bin_centres, soft_argmax
from bevgs.rig import RSRD_RIG

torch.set_num_threads(2)

RSRD_K = RSRD_RIG.K


def frames_batch(image_scale: float, pitches_deg=(18.0, 21.0), rolls_deg=(0.5, -1.5)):
    """K [B, 3, 3] (RSRD intrinsics scaled) and R_vert2cam [B, 3, 3] of different poses."""
    K = scale_intrinsics(RSRD_K, image_scale)
    Ks = torch.tensor(np.stack([K] * len(pitches_deg)), dtype=torch.float32)
    Rs = torch.tensor(np.stack([vert2cam(np.deg2rad(p), np.deg2rad(r)) for p, r in zip(pitches_deg, rolls_deg)]),
                      dtype=torch.float32)
    return Ks, Rs


# ------------------------------------------------------------------ shapes


@pytest.mark.slow
@pytest.mark.parametrize("preset", ["cpu", "paper"])
def test_geometry_net_shapes_at_both_presets(preset):
    cfg = get_preset(preset)
    cfg.model.pretrained = False
    H, W = cfg.data.input_size
    assert (H, W) == {"cpu": (264, 480), "paper": (528, 960)}[preset]
    net = GeometryNet(cfg.model, (H, W)).eval()
    K, R = frames_batch(cfg.data.image_scale, pitches_deg=(18.0,), rolls_deg=(0.5,))
    with torch.no_grad():
        feats = net.encoder(torch.rand(1, 3, H, W))
        out = net(torch.rand(1, 3, H, W), K, R)
    assert feats.shape == (1, cfg.model.channels, H // 4, W // 4)
    assert out["elevation"].shape == (1, *GEOMETRY_GRID.shape) == (1, 164, 64)
    assert out["uncertainty"].shape == (1, 164, 64)
    assert out["anchor_weights"].shape == (1, 164, 64, cfg.model.n_anchors)
    assert out["offset_logits"].shape == (1, cfg.model.offset_bins, 164, 64)
    r = cfg.model.offset_range_cm
    assert out["h_ref"].abs().max() <= r and out["h_off"].abs().max() <= r
    torch.testing.assert_close(out["elevation"], out["prior"] + out["h_ref_map"] + out["h_off"])
    torch.testing.assert_close(out["h_ref"], out["h_ref_map"].mean(dim=(1, 2)))
    assert (out["uncertainty"] >= 0).all()
    # The RSRD camera sees the whole ROI at every anchor height.
    assert out["visible"].all()


def test_batch_of_different_cameras_matches_one_by_one():
    """Each frame of a batch is projected with its own K and R_vert2cam."""
    torch.manual_seed(0)
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    cfg.model.channels, cfg.model.n_anchors = 8, 4  # small: this is about cameras, not sizes
    H, W = 64, 120
    net = GeometryNet(cfg.model, (H, W)).eval()
    K, R = frames_batch(W / 960, pitches_deg=(16.0, 22.0), rolls_deg=(2.0, -2.0))
    K[1, 0, 2] += 3.0  # another calibration too
    img = torch.rand(2, 3, H, W)
    with torch.no_grad():
        both = net(img, K, R)["elevation"]
        one = torch.cat([net(img[i:i + 1], K[i:i + 1], R[i:i + 1])["elevation"] for i in range(2)])
        swapped = net(img, K.flip(0), R.flip(0))["elevation"]
    # a batch's convolutions sum in another order than one frame's: 2e-5 to 3e-4 cm apart over
    # random weights; another frame's camera moves the map by centimetres
    torch.testing.assert_close(both, one, rtol=0, atol=1e-3)
    assert float((both - swapped).abs().max()) > 1.0


def test_wrong_image_size_is_a_clear_error():
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    net = GeometryNet(cfg.model, (64, 120))
    K, R = frames_batch(0.125, (18.0,), (0.0,))
    with pytest.raises(ValueError, match="64x120"):
        net(torch.rand(1, 3, 128, 240), K, R)


@pytest.mark.parametrize("name", ["roadbev", "flat"])
def test_baselines_return_elevation_maps(name):
    cfg = get_preset("cpu")
    cfg.model.pretrained = False
    net = build_geometry_model(name, cfg.model, (64, 120)).eval()
    assert isinstance(net, {"roadbev": RoadBEVNet, "flat": FlatRoad}[name])
    K, R = frames_batch(0.125)
    with torch.no_grad():
        out = net(torch.rand(2, 3, 64, 120), K, R)
    assert out["elevation"].shape == (2, 164, 64)
    if name == "flat":
        assert (out["elevation"] == 0).all()
    else:
        assert out["elevation"].abs().max() <= 20.0
        assert out["elevation"].std() > 0


# ---------------------------------------------------------- view transform


def test_feature_intrinsics_is_frames_scale_intrinsics():
    K = torch.tensor(RSRD_K, dtype=torch.float64)[None]
    got = feature_intrinsics(K, (528, 960), (132, 240))[0].numpy()
    np.testing.assert_allclose(got, scale_intrinsics(RSRD_K, 0.25), rtol=0, atol=1e-12)


def test_projection_samples_feature_at_pixel_where_point_appears():
    """A 3D point placed on the ray of a known pixel samples exactly that pixel;
    a linear ramp checks fractional positions against frames.project."""
    h, w = 66, 120
    K_img = scale_intrinsics(RSRD_K, 0.5)  # a 264 x 480 image
    K_feat = scale_intrinsics(K_img, 0.25)
    R = vert2cam(np.deg2rad(19.0), np.deg2rad(1.0))
    # A point whose camera-frame position is depth * ray(pixel (37, 21)).
    u0, v0 = 37, 21
    p_cam = backproject(K_feat, np.array([u0, v0], dtype=np.float64)) * 4.3
    p_vert = R.T @ p_cam  # p_cam = R_vert2cam p_vert, same origin
    feats = torch.zeros(1, 1, h, w, dtype=torch.float64)
    feats[0, 0, v0, u0] = 1.0
    Kt = torch.tensor(K_feat)[None]
    Rt = torch.tensor(R)[None]
    val, valid = sample_features(feats, torch.tensor(p_vert)[None, None], Kt, Rt)
    assert valid.item()
    assert val.item() == pytest.approx(1.0, abs=1e-9)

    # Ramp features f = (u, v): bilinear sampling is exact on linear functions.
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    ramp = torch.stack([uu, vv])[None]
    x, z = GEOMETRY_GRID.centres()
    y = anchor_ys(5)
    pts = np.stack(np.broadcast_arrays(x[::7, ::5, None], y[None, None], z[::7, ::5, None]), -1)  # [24, 13, 5, 3]
    val, valid = sample_features(ramp, torch.tensor(pts)[None], Kt, Rt)
    uv_ref, depth = project(K_feat, pts @ R.T)
    inside = (uv_ref[..., 0] >= 0) & (uv_ref[..., 0] <= w - 1) & (uv_ref[..., 1] >= 0) & (uv_ref[..., 1] <= h - 1)
    assert inside.all()
    assert valid.all()
    np.testing.assert_allclose(val[0].permute(1, 2, 3, 0).numpy(), uv_ref, atol=1e-9)


def test_out_of_image_points_are_masked_not_clamped():
    h, w = 20, 30
    K = np.array([[20.0, 0, 14.5], [0, 20.0, 9.5], [0, 0, 1]])
    feats = torch.full((1, 2, h, w), 7.0)
    pts = torch.tensor([[[0.0, 0.0, 2.0],  # image centre
                         [5.0, 0.0, 2.0],  # far right of the image
                         [0.0, 0.0, -2.0],  # behind the camera
                         [0.0, -3.0, 2.0],  # above the image
                         [14.9 / 20 * 2, 0, 2.0]]])  # u = 29.4: inside the last half pixel
    val, valid = sample_features(feats, pts, torch.tensor(K, dtype=torch.float32)[None], torch.eye(3)[None])
    assert valid.tolist() == [[True, False, False, False, True]]
    assert (val[0, :, 0] == 7.0).all() and (val[0, :, 4] == 7.0).all()
    assert (val[0, :, 1:4] == 0.0).all()


def test_anchor_points_follow_frames():
    pts = anchor_points(10).numpy()
    x, z = GEOMETRY_GRID.centres()
    assert pts.shape == (164, 64, 10, 3)
    np.testing.assert_allclose(pts[..., 0], np.broadcast_to(x[..., None], (164, 64, 10)), atol=1e-6)
    np.testing.assert_allclose(pts[0, 0, :, 1], anchor_ys(10), atol=1e-6)
    assert pts[0, 0, 0, 2] > pts[-1, 0, 0, 2]  # row 0 is the far edge


def test_height_fusion_gives_masked_anchors_no_weight():
    fusion = HeightFusion(8).eval()
    f_vox = torch.randn(1, 8, 6, 4, 5)
    valid = torch.ones(1, 6, 4, 5, dtype=torch.bool)
    valid[0, 0, 0, :2] = False  # two anchors of one cell out of view
    valid[0, 1, 1, :] = False  # a cell with no anchor in view
    f_vox = f_vox * valid.unsqueeze(1)
    with torch.no_grad():
        bev, wts = fusion(f_vox, valid)
    torch.testing.assert_close(wts.sum(-1), torch.ones(1, 6, 4))
    assert (wts[0, 0, 0, :2] == 0).all()
    assert torch.isfinite(bev).all() and (bev[0, :, 1, 1] == 0).all()
    torch.testing.assert_close(bev[0, :, 2, 3], (f_vox[0, :, 2, 3] * wts[0, 2, 3]).sum(-1))


def test_soft_argmax_and_spread():
    c = bin_centres(40, -10.0, 10.0)
    assert c[0].item() == pytest.approx(-9.75) and c[-1].item() == pytest.approx(9.75)
    peaked = torch.full((1, 40, 1, 1), -50.0)
    peaked[0, 7] = 50.0
    mean, spread = soft_argmax(peaked, c)
    assert mean.item() == pytest.approx(c[7].item(), abs=1e-4) and spread.item() < 1e-3
    two = torch.full((1, 40, 1, 1), -50.0)
    two[0, 10] = two[0, 30] = 50.0  # half the mass at -4.75, half at +5.25
    mean, spread = soft_argmax(two, c)
    assert mean.item() == pytest.approx(0.25, abs=1e-4) and spread.item() == pytest.approx(5.0, abs=1e-4)


# -------------------------------------------------------------------- weights


def test_packaged_lite0_weights_load_strictly_and_classify():
    """The offline weights fill every timm entry, and the classifier built from
    them recognises matplotlib's sample photo (Grace Hopper: 'military uniform')."""
    from pathlib import Path

    import matplotlib
    from PIL import Image

    feat = create_timm_backbone("tf_efficientnet_lite0", pretrained=True)
    rand = create_timm_backbone("tf_efficientnet_lite0", pretrained=False)
    assert not torch.equal(feat.conv_stem.weight, rand.conv_stem.weight)
    clf = create_timm_backbone("tf_efficientnet_lite0", pretrained=True, features_only=False).eval()
    photo = Path(matplotlib.get_data_path()) / "sample_data" / "grace_hopper.jpg"
    img = np.asarray(Image.open(photo).convert("RGB").resize((224, 224)), dtype=np.float32) / 255.0
    x = (torch.from_numpy(img).permute(2, 0, 1)[None] - 0.5) / 0.5
    with torch.no_grad():
        top = clf(x).argmax(-1).item()
    assert top == 652  # ImageNet class 'military uniform'


def test_pretrained_other_backbone_without_weights_is_a_clear_error(monkeypatch):
    import timm

    real = timm.create_model

    def offline(name, pretrained=False, **kw):
        if pretrained:
            raise OSError("offline")
        return real(name, pretrained=False, **kw)

    monkeypatch.setattr(timm, "create_model", offline)
    with pytest.raises(BackboneError, match="pretrained to false"):
        create_timm_backbone("resnet18", pretrained=True)
    with pytest.raises(BackboneError, match="unknown timm backbone"):
        create_timm_backbone("no_such_net_xyz", pretrained=False)

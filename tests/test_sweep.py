"""The BEV plane sweep (``bevgs.sweep``) and the no-learning baseline built on it.

Scenes are rendered here by a tiny ray caster of their own (a height field in the vertical
frame, a sum-of-sinusoids texture), independent of the sweep's code, on a small crop of the
grid so that each test takes seconds.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from bevgs import frames as F
from bevgs import sweep as SW
from bevgs.metrics.geometry import GeometryMetrics, relief_regression, relief_sums
from bevgs.model.baselines import SweepRoad
from bevgs.model.geometry import bin_centres
from bevgs.sweep._reference import cost_volume_reference

#: RSRD's published half-resolution camera (dates 0317/0321) and a typical mount.
K_RSRD = np.array([[1004.77867, 0.0, 498.22071], [0.0, 1004.77867, 259.51755], [0.0, 0.0, 1.0]])
BASELINE_M = 0.118809
H, W = 528, 960
PITCH, ROLL = np.deg2rad(19.0), np.deg2rad(0.8)
#: A crop of the geometry grid at 3.2-3.8 m (12 x 20 cells) and the image box it projects into.
CROP = F.Grid(-0.1, 3.2, F.CELL, 12, 20)
BOX = (350, 150, 650, 320)
#: The geometry head's offset bins: 40 of 0.5 cm over [-10, 10] cm.
OFFSETS = bin_centres(40, -10.0, 10.0)
STEP = 0.5


# ----------------------------------------------------------------- the renderer


def texture(x, z, seed=0, n=24, lam=(0.03, 0.12), footprint=None):
    """[3, ...] RGB in [0, 1] of a random sum of sinusoids over the road (x, z in m). With
    ``footprint`` ((dx/du, dz/du, dx/dv, dz/dv), each like x: the road's step per pixel), each
    sinusoid is filtered to what a pixel resolves (a Gaussian of half a pixel): the far road
    does not alias."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(3):
        acc = np.zeros_like(x)
        for _ in range(n):
            k = 2 * np.pi / rng.uniform(*lam)
            th, ph = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
            kx, kz = k * np.cos(th), k * np.sin(th)
            gain = 1.0
            if footprint is not None:
                xu, zu, xv, zv = footprint
                gain = np.exp(-0.125 * ((kx * xu + kz * zu) ** 2 + (kx * xv + kz * zv) ** 2))
            acc += gain * np.sin(kx * x + kz * z + ph)
        out.append(0.5 + 0.14 * acc / np.sqrt(n / 2))
    return np.clip(np.stack(out), 0, 1)


def render(R, t, height_cm, box=BOX, ss=2, seed=0, prefilter=False):
    """[3, H, W] image of the surface ``y = elevation_to_y(height_cm(x, z))`` seen by the
    camera p_cam = R p + t (K_RSRD), inside ``box`` = (u0, v0, u1, v1) (zeros elsewhere),
    ``ss`` x ``ss`` rays per pixel: each ray is cut with the surface by fixed-point steps.
    ``prefilter``: the texture filtered to each pixel's footprint (``texture``)."""
    u0, v0, u1, v1 = box
    c = -R.T @ t
    o = (np.arange(ss) + 0.5) / ss - 0.5
    u = (np.arange(u0, u1)[:, None] + o[None]).reshape(-1)
    v = (np.arange(v0, v1)[:, None] + o[None]).reshape(-1)
    V, U = np.meshgrid(v, u, indexing="ij")
    d = F.backproject(K_RSRD, np.stack([U, V], -1)) @ R  # ray directions in the vertical frame
    s = (F.REF_PLANE_Y - c[1]) / d[..., 1]
    for _ in range(40):
        s = (F.elevation_to_y(height_cm(c[0] + s * d[..., 0], c[2] + s * d[..., 2])) - c[1]) / d[..., 1]
    X, Z = c[0] + s * d[..., 0], c[2] + s * d[..., 2]
    footprint = None
    if prefilter:  # the road's step per pixel, from the neighbouring rays (ss of them a pixel)
        footprint = tuple(ss * np.gradient(a, axis=ax) for ax in (1, 0) for a in (X, Z))
    col = texture(X, Z, seed, footprint=footprint)
    col = col.reshape(3, v1 - v0, ss, u1 - u0, ss).mean((2, 4))
    out = torch.zeros(3, H, W)
    out[:, v0:v1, u0:u1] = torch.tensor(col, dtype=torch.float32)
    return out


def cell_means(height_cm, grid=CROP, n=8):
    """[nz, nx] the surface's mean over each cell (n x n samples): what the GT holds."""
    x, z = grid.centres()
    o = ((np.arange(n) + 0.5) / n - 0.5) * grid.cell
    return np.mean([[height_cm(x + a, z + b) for a in o] for b in o], axis=(0, 1))


def tensors(*arrays, dtype=torch.float32):
    return [torch.as_tensor(np.asarray(a), dtype=dtype)[None] for a in arrays]


R_VERT2CAM = F.vert2cam(PITCH, ROLL)


def stereo_sweep(height_cm, window=3, prior_cm=None, right_t=(-BASELINE_M, 0.0, 0.0), same_image=False):
    """(estimate, volume) of a right-camera sweep of a rendered scene over ``CROP``."""
    left = render(R_VERT2CAM, np.zeros(3), height_cm)
    right = left.clone() if same_image else render(R_VERT2CAM, np.array(right_t), height_cm)
    K, R = tensors(K_RSRD, R_VERT2CAM)
    prior = torch.zeros(1, *CROP.shape) if prior_cm is None else prior_cm
    vol = SW.cost_volume(left[None], [right[None]], K, R, K[:, None], torch.eye(3)[None, None],
                         torch.tensor(right_t, dtype=torch.float32).view(1, 1, 3), prior, OFFSETS, CROP, window=window)
    score, seen, n, _ = SW.combine_sources(vol)
    return SW.select_heights(score, seen, OFFSETS, n), vol


# ----------------------------------------------------------- reference vs fast


@pytest.mark.parametrize("window,fine", [(1, 3), (3, 2)])
def test_fast_sweep_matches_the_plain_reference_in_values_and_gradients(window, fine):
    g = torch.Generator().manual_seed(window * 10 + fine)
    f64 = dict(dtype=torch.float64)
    grid = F.Grid(-0.3, 3.0, F.CELL, 3, 4)
    K = torch.tensor([[300.0, 0.0, 80.0], [0.0, 300.0, 35.0], [0.0, 0.0, 1.0]], **f64)[None].repeat(2, 1, 1)
    K[1, 0, 2] = 200.0  # the second frame sees the crop's left part outside its image: partial windows
    R = torch.tensor(F.vert2cam(PITCH, 0.01), **f64)[None].repeat(2, 1, 1)
    ref = torch.rand(2, 2, 100, 160, generator=g, **f64).requires_grad_()
    srcs = [torch.rand(2, 2, 100, 160, generator=g, **f64).requires_grad_() for _ in range(2)]
    sR = torch.tensor(np.stack([np.eye(3), F.rot_x(0.002) @ F.rot_y(-0.001)]), **f64)[None].repeat(2, 1, 1, 1)
    sT = torch.tensor([[-0.12, 0.0, 0.0], [0.01, 0.02, -0.4]], **f64)[None].repeat(2, 1, 1).requires_grad_()
    prior = (torch.randn(2, 4, 3, generator=g, **f64) * 0.5).requires_grad_()
    offs = torch.tensor([-1.0, 0.0, 1.5], **f64)
    present = torch.tensor([[True, True], [True, False]])
    args = (ref, srcs, K, R, K[:, None].repeat(1, 2, 1, 1), sR, sT, prior, offs, grid)
    fast = SW.cost_volume(*args, fine=fine, window=window, min_coverage=0.5, source_present=present)
    plain = cost_volume_reference(*args, fine=fine, window=window, min_coverage=0.5, source_present=present)
    assert torch.equal(fast.valid, plain.valid)
    assert fast.valid.any() and not fast.valid.all()  # both kinds of cell are tested
    torch.testing.assert_close(fast.score, plain.score, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(fast.energy, plain.energy, rtol=1e-9, atol=1e-12)
    w = torch.randn(fast.score.shape, generator=g, **f64)
    inputs = [ref, *srcs, sT, prior]
    g_fast = torch.autograd.grad((fast.score * w).sum(), inputs)
    g_plain = torch.autograd.grad((plain.score * w).sum(), inputs)
    for a, b in zip(g_fast, g_plain):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    assert float(g_fast[-1].abs().sum()) > 0  # the prior's gradient flows


def test_the_fine_prior_keeps_a_plane_a_plane_past_the_grid_edge():
    x, z = CROP.centres()
    plane = torch.tensor(1.0 + 2.0 * x - 0.5 * z, dtype=torch.float64)[None]
    fg = SW.fine_grid(CROP, 4, margin=2)
    xf, zf = fg.centres()
    np.testing.assert_allclose(SW.fine_prior(plane, 4, margin=2)[0].numpy(), 1.0 + 2.0 * xf - 0.5 * zf, atol=1e-12)


# ----------------------------------------------------------- what it measures


def test_a_planar_scene_gives_its_plane_back():
    def plane(x, z):
        return 1.3 + 0.4 * x - 0.2 * (z - 4.0)

    est, vol = stereo_sweep(plane)
    err = est.offset_cm[0].numpy() - cell_means(plane)
    assert est.seen.all()
    assert np.abs(err).max() < 0.06 and np.abs(err).mean() < 0.02  # an eighth and a twenty-fifth of a step
    assert float(est.peak.min()) > 0.99


def test_a_bump_s_height_comes_back_within_a_tenth_of_a_step():
    def bump(x, z):  # a 4.2 cm plateau 36 cm across, with 20 cm smooth flanks, on a tilted plane
        t = np.clip((0.38 - np.hypot(x - 0.08, z - 3.5)) / 0.2, 0, 1)
        return 0.3 * x + 4.2 * t * t * (3 - 2 * t)

    est, _ = stereo_sweep(bump)
    gt = cell_means(bump)
    x, z = CROP.centres()
    top = np.hypot(x - 0.08, z - 3.5) < 0.18 - 0.045 * np.sqrt(2)  # cells whose 3 x 3 window is on the plateau
    assert top.sum() >= 4
    assert np.abs(est.offset_cm[0].numpy()[top] - gt[top]).max() < STEP / 10
    assert est.offset_cm[0].numpy()[top].mean() > 4.0  # the bump shows: it is not the plane


def test_zero_baseline_gives_a_flat_volume_and_no_confidence():
    est, vol = stereo_sweep(lambda x, z: 0.5 * x, right_t=(0.0, 0.0, 0.0), same_image=True)
    score = vol.score[0, 0]  # [D, nz, nx]
    assert vol.valid.all()
    assert float((score - score.mean(0)).abs().max()) < 1e-5  # the same for every hypothesis
    assert float(est.confidence.max()) < 1e-4
    assert float(est.spread_cm.min()) > 5.0  # spread over the whole range: nothing is known


def test_the_volume_s_best_plane_is_found_with_its_sd():
    x, z = (torch.tensor(v, dtype=torch.float32) for v in F.GEOMETRY_GRID.centres())
    xc, zc = x - x.mean(), z - z.mean()
    plane = 1.3 + 0.8 * xc - 0.4 * zc
    g = torch.Generator().manual_seed(1)
    score = torch.exp(-(OFFSETS.view(1, -1, 1, 1) - plane) ** 2 / 2) + 0.01 * torch.randn(1, 40, 164, 64, generator=g)
    weight = torch.rand(1, 164, 64, generator=g)
    seen = torch.ones(1, 164, 64, dtype=torch.bool)
    seen[0, :20] = False  # cells nobody sees do not count
    score[0, :, :20] = 5.0
    fit = SW.fit_plane(score, weight, seen, OFFSETS, x, z)
    assert bool(fit.found[0])
    np.testing.assert_allclose(fit.coef[0].numpy(), [1.3, 0.8, -0.4], atol=0.02)
    torch.testing.assert_close(fit.plane_cm[0], plane, atol=0.03, rtol=0)
    sd = fit.sd_cm[0]
    assert bool(torch.isfinite(sd).all()) and float(sd[0, 0]) > float(sd[82, 32])  # a corner is less sure
    none = SW.fit_plane(score, weight, torch.zeros_like(seen), OFFSETS, x, z)
    assert not bool(none.found[0]) and float(none.plane_cm.abs().max()) == 0


# ---------------------------------------------------------------- temporal poses


def _true_relative_pose(cur, ref):
    """p_ref = R p_cur + T from the generator's camera poses in its road frame."""
    Rc, Rr = cur.cam_from_road(), ref.cam_from_road()
    return Rr @ Rc.T, Rr @ (cur.centre - ref.centre)


def test_the_ins_relative_pose_is_the_generator_s_truth_when_noise_is_off():
    from bevgs.data.synth import SynthConfig, calibration_for, ins_record, make_sequence

    cfg = SynthConfig(sequences=1, frames=3, seed=11, ins_noise=0.0)
    seq = make_sequence(0, cfg)
    calib = calibration_for(seq.date_index, cfg.seed, cfg)
    recs = [ins_record(seq, p, calib) for p in seq.poses]
    for i, j in ((1, 0), (1, 2), (0, 2)):
        R, T = F.frame_relative_pose(recs[i], recs[j], calib["R"], calib["T"])
        R_true, T_true = _true_relative_pose(seq.poses[i], seq.poses[j])
        angle = np.degrees(np.arccos(np.clip((np.trace(R @ R_true.T) - 1) / 2, -1, 1)))
        assert angle < 1e-3  # degrees (the records' float precision)
        assert np.abs(T - T_true).max() < 2e-3  # m: mm (latitude and longitude in float degrees)
        assert np.linalg.norm(T_true) > 0.3  # the car moved


#: A wider crop (the ROI's width, 1.2 m deep) for the temporal tests: a rotation about the
#: optical axis needs the width to show.
WIDE = F.Grid(F.ROI_X[0], 3.0, F.CELL, 64, 40)


def _temporal_scene(forward=1.0, whole=False):
    """(left, next image, R, T, surface) of a textured tilted plane seen from the current frame
    and one ``forward`` m ahead (pitched 0.3 deg more, yawed 0.2 deg), over ``WIDE``. ``whole``:
    both images whole, their texture filtered to each pixel (``render``'s ``prefilter``), as a
    free temporal view is aligned on more road than the grid (``sweep.free_pose.pose_roi``)."""
    def plane(x, z):
        return 0.4 * x - 0.3 * (z - 4.0)

    R_rel = F.rot_x(np.deg2rad(-0.3)) @ F.rot_y(np.deg2rad(0.2))
    c_next = np.array([0.02, 0.0, forward])  # camera centre of the next frame, current camera frame
    T_rel = -R_rel @ c_next  # p_next = R_rel p_cur + T_rel
    boxes = ((0, 0, W, H), (0, 0, W, H)) if whole else ((180, 140, 820, 340), (20, 150, 960, 500))
    ss = 1 if whole else 2  # filtered to the pixel, the whole images need no supersampling
    left = render(R_VERT2CAM, np.zeros(3), plane, box=boxes[0], ss=ss, prefilter=whole)
    nxt = render(R_rel @ R_VERT2CAM, T_rel, plane, box=boxes[1], ss=ss, prefilter=whole)
    return left, nxt, R_rel, T_rel, plane


@pytest.mark.slow
def test_the_refinement_recovers_an_injected_pitch_error():
    left, nxt, R_rel, T_rel, plane = _temporal_scene()
    err = F.rot_x(np.deg2rad(0.1))
    K, Rv, R_bad, R_true, T = tensors(K_RSRD, R_VERT2CAM, err @ R_rel, R_rel, T_rel)
    prior = torch.tensor(cell_means(plane, WIDE), dtype=torch.float32)[None]
    out = SW.refine_rotation(left[None], nxt[None], K, Rv, K, R_bad, T, prior, WIDE, vertical=False)
    resid = out.R[0].double().numpy() @ R_true[0].double().numpy().T
    angle = np.degrees(np.arccos(np.clip((np.trace(resid) - 1) / 2, -1, 1)))
    assert angle < 0.01
    assert abs(float(out.correction_deg[0, 0]) + 0.1) < 0.01  # a pitch, about the camera's x axis
    assert float(out.score_after[0]) > float(out.score_before[0])


def _temporal_plane_error(left, nxt, K, Rv, R, T, plane):
    """Mean (cm) of the temporal sweep's per-cell heights less the true surface's."""
    vol = SW.cost_volume(left[None], [nxt[None]], K, Rv, K[:, None], R[:, None], T[:, None],
                         torch.zeros(1, *WIDE.shape), OFFSETS, WIDE)
    score, seen, n, _ = SW.combine_sources(vol)
    est = SW.select_heights(score, seen, OFFSETS, n)
    return float(np.mean(est.offset_cm[0].numpy() - cell_means(plane, WIDE)))


@pytest.mark.slow
def test_the_refinement_takes_an_injected_vertical_error_out_of_the_temporal_plane():
    """5 mm of the next camera's height wrong in its INS record moves the temporal sweep's
    plane by centimetres; the refinement's vertical translation takes it out."""
    left, nxt, R_rel, T_rel, plane = _temporal_scene()
    K, Rv, R, T = tensors(K_RSRD, R_VERT2CAM, R_rel, T_rel)
    up = R @ Rv @ torch.tensor([0.0, -1.0, 0.0])  # the vertical frame's up axis in the next camera
    T_bad = T + 0.005 * up  # the next camera 5 mm lower than the record says
    prior = torch.tensor(cell_means(plane, WIDE), dtype=torch.float32)[None]
    assert abs(_temporal_plane_error(left, nxt, K, Rv, R, T, plane)) < 0.1
    assert abs(_temporal_plane_error(left, nxt, K, Rv, R, T_bad, plane)) > 3.0
    out = SW.refine_rotation(left[None], nxt[None], K, Rv, K, R, T_bad, prior, WIDE)
    assert float(out.vertical_mm[0]) > 0.5 and float(out.score_after[0]) > float(out.score_before[0])
    assert abs(_temporal_plane_error(left, nxt, K, Rv, out.R, out.T, plane)) < 0.1
    # without it, a pitch takes most of the error (the two are nearly one motion on this patch)
    rot = SW.refine_rotation(left[None], nxt[None], K, Rv, K, R, T_bad, prior, WIDE, vertical=False)
    assert torch.equal(rot.T, T_bad) and float(rot.vertical_mm[0]) == 0.0


@pytest.mark.slow
def test_a_temporal_sweep_gives_the_plane():
    left, nxt, R_rel, T_rel, plane = _temporal_scene()
    K, Rv, R, T = tensors(K_RSRD, R_VERT2CAM, R_rel, T_rel)
    vol = SW.cost_volume(left[None], [nxt[None]], K, Rv, K[:, None], R[:, None], T[:, None],
                         torch.zeros(1, *WIDE.shape), OFFSETS, WIDE)
    score, seen, n, _ = SW.combine_sources(vol)
    est = SW.select_heights(score, seen, OFFSETS, n)
    err = np.abs(est.offset_cm[0].numpy() - cell_means(plane, WIDE))
    assert seen.all()
    # a few cells whose texture runs along the parallax match ambiguously; the rest are exact
    assert np.median(err) < 0.05 and np.mean(err < 0.25) > 0.95


# ---------------------------------------------------------- the baseline's inputs


def _batch(B=2, sources=("right", "prev"), size=(48, 64)):
    h, w = size
    g = torch.Generator().manual_seed(0)
    R_v2c = torch.tensor(R_VERT2CAM, dtype=torch.float32)[None].repeat(B, 1, 1)
    batch = {"image": torch.rand(B, 3, h, w, generator=g), "K": torch.tensor(F.scale_intrinsics(K_RSRD, w / 960),
                                                                             dtype=torch.float32)[None].repeat(B, 1, 1),
             "R_vert2cam": R_v2c, "R_l2c": R_v2c @ torch.tensor(F.LEVEL_CAR_FROM_VERTICAL, dtype=torch.float32),
             "time": [f"2023031703154{i}.046" for i in range(B)], "right_image": torch.rand(B, 3, h, w, generator=g),
             "baseline": torch.full((B,), BASELINE_M)}
    for name in ("prev", "next"):
        batch.update({f"has_{name}": torch.tensor([i > 0 for i in range(B)]), f"{name}_image": torch.rand(B, 3, h, w),
                      f"{name}_R": torch.eye(3).repeat(B, 1, 1),
                      f"{name}_T": torch.tensor([0.0, 0.0, 1.5 if name == "prev" else -1.5]).repeat(B, 1)})
    return batch


def _run(model, batch):
    from bevgs.model.inputs import run_model

    with torch.no_grad():
        return run_model(model, batch)


def test_a_frame_without_its_previous_frame_falls_back_and_says_why():
    model = SweepRoad(sources=("right", "prev"), refine_pose=False, span_cm=4.0, step_cm=1.0)
    batch = _batch()
    batch["prev_T"][1, 2] = 6.0  # the second frame's neighbour is 6 m off: not the neighbouring frame
    out = _run(model, batch)
    first, second = out["sweep_frames"]
    assert first["time"] == batch["time"][0] and "prev" in first["fallback"]
    assert "no previous frame" in first["fallback"]["prev"]
    assert "6.0 m away" in second["fallback"]["prev"]
    assert "prev" not in first["sources_used"] and "right" in first["sources_used"]
    assert model.log == [first, second]
    # with no source at all a frame is its car plane, and says so
    model = SweepRoad(sources=("prev",), refine_pose=False, span_cm=4.0, step_cm=1.0)
    out = _run(model, _batch(B=1))
    assert out["sweep_frames"][0]["sources_used"] == [] and "all" in out["sweep_frames"][0]["fallback"]
    torch.testing.assert_close(out["elevation"], out["prior"])
    assert float(out["uncertainty"].min()) > 1.0


def test_a_right_image_of_another_size_is_refused_clearly():
    batch = _batch()
    batch["right_image"] = torch.rand(2, 3, 24, 32)
    with pytest.raises(ValueError, match="the right image is 32x24 .* and the left 64x48"):
        _run(SweepRoad(sources=("right",), span_cm=4.0, step_cm=1.0), batch)
    with pytest.raises(ValueError, match="unknown sweep source"):
        SweepRoad(sources=("left",))
    with pytest.raises(ValueError, match="odd"):
        SweepRoad(window=4)


def test_the_dataset_gives_each_frame_its_previous_frame(synth_root):
    from bevgs.config import DataConfig
    from bevgs.data.rsrd import RSRDDataset

    ds = RSRDDataset(synth_root, "train", DataConfig(image_scale=0.25, with_prev=True, with_next=True))
    by_time = {f.record["time"]: i for i, f in enumerate(ds.frames)}
    checked = 0
    for i, frame in enumerate(ds.frames):
        s = ds[i]
        if frame.prev_record is None:
            assert not bool(s["has_prev"]) and float(s["prev_image"].abs().sum()) == 0
            continue
        before = ds[by_time[frame.prev_record["time"]]]
        torch.testing.assert_close(s["prev_image"], before["image"])
        # the previous frame's pose of this one is the inverse of this one's pose of it
        R, T = before["next_R"].double(), before["next_T"].double()
        torch.testing.assert_close(s["prev_R"].double(), R.T, atol=1e-6, rtol=0)
        torch.testing.assert_close(s["prev_T"].double(), -R.T @ T, atol=1e-5, rtol=0)
        checked += 1
    assert checked >= 1


def test_eval_records_the_frames_that_fell_back(synth_root, tmp_path):
    from bevgs.cli import main

    out = tmp_path / "sweep"
    assert main(["eval", "--data", str(synth_root), "--baseline", "sweep", "--sources", "prev", "--limit", "1",
                 "--sweep-span", "4", "--sweep-step", "1", "--no-examples", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    sw = m["sweep"]
    assert sw["sources"] == ["prev"] and sw["n_frames_fallback"] == 1
    assert "no previous frame" in sw["fallback_frames"][0]["fallback"]["prev"]
    assert m["arch"] == "sweep" and "relief_gain" in m and "relief_corr" in m


@pytest.mark.slow
def test_compare_has_a_row_per_sweep_source_set(synth_root, tmp_path):
    from bevgs.cli import main

    out = tmp_path / "cmp"
    assert main(["compare", "--data", str(synth_root), "--out", str(out), "--baselines", "car-plane,sweep",
                 "--sweep-sources", "prev", "--sweep-sources", "right,prev", "--no-examples"]) == 0
    rows = json.loads((out / "comparison.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["car-plane", "sweep-prev", "sweep-right+prev"]
    assert rows[1]["sweep_frames_fallback"] == 1 and "relief_gain" in rows[0]
    assert "| plane sweep over right+prev (no learning) |" in (out / "comparison.md").read_text()
    assert main(["compare", "--data", str(synth_root), "--out", str(tmp_path / "x"), "--baselines", "flat",
                 "--sweep-sources", "right"]) != 0  # sources without the sweep row


# ------------------------------------------------------------- relief metrics


def test_relief_gain_and_correlation_by_hand():
    x, z = F.GEOMETRY_GRID.centres()
    plane = 1.0 + 2.0 * x - 0.7 * z
    feature = np.zeros(x.shape)
    feature[40:50, 20:30] = -3.0  # a pothole
    feature[100:104, 10:60] = 2.0  # a hump
    valid = np.ones(x.shape, bool)
    gt = plane + feature
    # a prediction on another plane, with the features at 60 %: gain 0.6, correlation 1
    pred = 0.5 - 1.0 * x + 0.2 * z + 0.6 * feature
    gain, corr = relief_regression(relief_sums(pred, gt, valid))
    assert gain == pytest.approx(0.6, abs=1e-9) and corr == pytest.approx(1.0, abs=1e-9)
    # the plane alone: no relief, gain 0, no correlation to speak of
    gain, corr = relief_regression(relief_sums(plane, gt, valid))
    assert gain == pytest.approx(0.0, abs=1e-9) and corr is None
    # pooled over samples; a flat GT has no qualifying cell
    acc = GeometryMetrics()
    acc.update(np.stack([pred, plane]), np.stack([gt, plane]), np.stack([valid, valid]))
    s = acc.summary()
    assert s["relief_gain"] == pytest.approx(0.6, abs=1e-9) and s["relief_cells"] == 300
    empty = GeometryMetrics()
    empty.update(plane, plane, valid)
    assert empty.summary()["relief_gain"] is None and empty.summary()["relief_corr"] is None


# ------------------------------------------- a single-image model on the sweep's plane


class _StubMono(torch.nn.Module):
    """A 'network' whose prediction is a tilted plane with a 3 cm hump, whatever the image;
    it records the input size it was given."""

    extra_inputs = ("R_l2c",)

    def __init__(self):
        super().__init__()
        self.sizes = []

    def forward(self, image, K, R_vert2cam, R_l2c=None):
        self.sizes.append(tuple(image.shape[-2:]))
        x, z = (torch.as_tensor(v, dtype=torch.float32) for v in F.GEOMETRY_GRID.centres())
        e = 2.0 + 0.5 * x - 0.8 * z + 3.0 * torch.exp(-((x - 0.3) ** 2 + (z - 4.0) ** 2) / 0.02)
        B = image.shape[0]
        return {"elevation": e.expand(B, -1, -1).clone(), "uncertainty": torch.full((B, *e.shape), 0.7),
                "visible": torch.ones(B, *e.shape, dtype=torch.bool)}


def _grid_plane(e):
    from bevgs.model.baselines import fit_planes

    return fit_planes(e, torch.ones_like(e, dtype=torch.bool))


def test_plane_coefficients_give_a_plane_back_and_ignore_what_is_not_valid():
    from bevgs.model.baselines import fit_planes, plane_coefficients

    x, z = (torch.as_tensor(v, dtype=torch.float32) for v in F.GEOMETRY_GRID.centres())
    plane = (1.5 - 0.4 * x + 0.7 * z)[None]
    valid = torch.rand(plane.shape, generator=torch.Generator().manual_seed(0)) > 0.3
    holed = torch.where(valid, plane, torch.full_like(plane, float("nan")))
    coef = plane_coefficients(holed, valid)
    torch.testing.assert_close(coef[0], torch.tensor([1.5, -0.4, 0.7], dtype=torch.float64), atol=1e-5, rtol=0)
    torch.testing.assert_close(fit_planes(holed, valid), plane, atol=1e-4, rtol=0)
    assert torch.equal(plane_coefficients(plane, torch.zeros_like(valid)), torch.zeros(1, 3, dtype=torch.float64))


def test_the_sweep_plane_model_keeps_the_mono_shape_on_the_sweep_s_plane():
    from bevgs.model.sweep_plane import SweepPlaneGeometry

    mono = _StubMono()
    model = SweepPlaneGeometry(mono, (24, 32), sources=("right", "prev"), refine_pose=False, span_cm=4.0,
                               step_cm=1.0, readout="plane")  # the score volume's plane, outright
    batch = _batch(B=1)
    out = _run(model, batch)
    assert mono.sizes == [(24, 32)]  # the frame resized to the mono net's input
    sweep = _run(SweepRoad(sources=("right", "prev"), refine_pose=False, span_cm=4.0, step_cm=1.0), batch)
    e = mono(batch["image"], batch["K"], batch["R_vert2cam"])["elevation"]
    # its shape is the network's; its plane is the sweep's
    torch.testing.assert_close(out["elevation"] - _grid_plane(out["elevation"]), e - _grid_plane(e), atol=1e-3, rtol=0)
    torch.testing.assert_close(_grid_plane(out["elevation"]), sweep["elevation"], atol=1e-3, rtol=0)
    assert bool((out["uncertainty"] >= 0.7 - 1e-6).all())
    assert out["sweep_frames"][0]["sources_used"] == ["right"] and "prev" in out["sweep_frames"][0]["fallback"]
    with pytest.raises(ValueError, match="per-cell read-out"):
        SweepPlaneGeometry(mono, (24, 32), readout="cells")


def test_a_frame_no_source_measures_keeps_the_mono_prediction_exactly():
    from bevgs.model.sweep_plane import SweepPlaneGeometry

    mono = _StubMono()
    model = SweepPlaneGeometry(mono, (48, 64), sources=("prev",), span_cm=4.0, step_cm=1.0)
    out = _run(model, _batch(B=1))  # the first frame has no previous frame
    ref = mono(torch.zeros(1, 3, 48, 64), None, None)
    assert torch.equal(out["elevation"], ref["elevation"]) and torch.equal(out["uncertainty"], ref["uncertainty"])
    assert "all" in model.log[-1]["fallback"] and model.log[-1]["fallback"]["all"].endswith("the model's own prediction")


@pytest.mark.slow
def test_eval_with_sources_and_no_model_puts_the_shipped_model_on_the_sweep_s_plane(synth_root, tmp_path):
    from bevgs.cli import main

    out = tmp_path / "e"
    assert main(["eval", "--data", str(synth_root), "--sources", "right", "--limit", "1", "--no-examples",
                 "--threads", "1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert "plane of the sweep over right" in m["label"] and m["sweep"]["sources"] == ["right"]
    assert m["sweep"]["frames"][0]["sources_used"] == ["right"] and np.isfinite(m["aae_cm"])

"""Test-time optimisation: it lowers the loss on its own frame, keeps parameters valid, reports a curve."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bevgs.frames import GEOMETRY_GRID, StereoCamera, scale_intrinsics, vert2cam
from bevgs.infer.refine import RefineConfig, loss_on, refine
from bevgs.render import GridGaussians
from bevgs.rig import RSRD_RIG

torch.set_num_threads(2)

RSRD_K = RSRD_RIG.K


def _scene(seed=0):
    """A road of 10k Gaussians (geometry grid, 16 mm) with a striped texture, seen at 66 x 120."""
    g = torch.Generator().manual_seed(seed)
    grid = GEOMETRY_GRID
    n = grid.nz * grid.nx
    rows = torch.arange(grid.nz)[:, None].expand(grid.nz, grid.nx).reshape(-1)
    cols = torch.arange(grid.nx)[None, :].expand(grid.nz, grid.nx).reshape(-1)
    colour = torch.stack([0.3 + 0.4 * ((rows // 8) % 2), 0.4 + 0.3 * ((cols // 6) % 2), 0.5 + 0.0 * rows], -1)
    sh_true = torch.zeros(n, 4, 3)
    sh_true[:, 0] = (colour - 0.5) / 0.28209479177387814
    sh_true[:, 1:] = 0.02 * torch.randn(n, 3, 3, generator=g)
    elev = torch.zeros(1, 164, 64)
    truth = GridGaussians.from_elevation(elev[0], sh_true, grid=grid, scale=0.016)
    start = GridGaussians.from_elevation(elev[0], torch.zeros(n, 4, 3), grid=grid, scale=0.016)
    cam = StereoCamera(scale_intrinsics(RSRD_K, 0.125), vert2cam(np.deg2rad(19), 0.0), 0.12, 120, 66)
    with torch.no_grad():
        left = truth.render(cam, "left")[0].movedim(-1, 0)
        right = truth.render(cam, "right")[0].movedim(-1, 0)
    return start, cam, left, right


@pytest.mark.slow
def test_refine_lowers_the_loss_on_its_own_frame_and_keeps_parameters_valid():
    start, cam, left, right = _scene()
    before = loss_on(start, cam, left)
    seen = []
    res = refine(start, cam, left, RefineConfig(iterations=12), eval_views={"right": (cam.viewmat_right(), right)},
                 callback=seen.append)
    after = loss_on(res.gaussians, cam, left)
    assert after < 0.7 * before, (before, after)
    # The curve: record k is the state after k updates; record 0 the prediction.
    assert [r["iteration"] for r in res.curve] == list(range(13)) and len(seen) == 13
    assert res.curve[0]["loss"] == pytest.approx(before, rel=1e-5)
    assert res.curve[-1]["loss"] == pytest.approx(after, rel=1e-5)
    assert res.curve[-1]["psnr_right"] > res.curve[0]["psnr_right"] + 1.0  # the held-out view improves too
    assert res.ms_per_iteration > 0 and math.isfinite(res.ms_per_iteration)
    g = res.gaussians
    torch.testing.assert_close(g.means, start.means)  # geometry is not optimised
    torch.testing.assert_close(g.scales, start.scales)
    torch.testing.assert_close(g.quats.norm(dim=-1), torch.ones(len(g)))
    assert ((g.opacities > 0) & (g.opacities < 1)).all()
    assert not torch.equal(g.sh[:, 0], start.sh[:, 0])


def test_refine_uses_the_papers_learning_rates_per_group():
    start, cam, left, _ = _scene(1)
    # Only DC moves noticeably at lr 0.05; with every lr zero nothing changes at all.
    frozen = refine(start, cam, left, iterations=3, lr_sh0=0.0, lr_sh_rest=0.0, lr_rotation=0.0, lr_opacity=0.0)
    torch.testing.assert_close(frozen.gaussians.sh, start.sh)
    torch.testing.assert_close(frozen.gaussians.opacities, start.opacities.clamp(max=1 - 1e-6))
    res = refine(start, cam, left, iterations=3)
    dc = (res.gaussians.sh[:, 0] - start.sh[:, 0]).abs().max()
    rest = (res.gaussians.sh[:, 1:] - start.sh[:, 1:]).abs().max()
    assert dc > 0.05 and rest <= 3.5e-3  # Adam moves each parameter by at most about lr per step
    assert RefineConfig() == RefineConfig(60, 0.05, 0.001, 0.001, 0.001)


def test_refine_refuses_a_batch_and_writes_a_ply(tmp_path):
    from bevgs.render import load_ply, save_ply

    start, cam, left, _ = _scene(2)
    batched = GridGaussians(start.means[None], start.quats[None], start.scales[None], start.opacities[None],
                            start.sh[None], start.grid)
    with pytest.raises(ValueError, match="one scene"):
        refine(batched, cam, left, iterations=1)
    res = refine(start, cam, left, iterations=2)
    save_ply(tmp_path / "refined.ply", res.gaussians)
    back = load_ply(tmp_path / "refined.ply")
    torch.testing.assert_close(back.sh, res.gaussians.sh, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_refine_command_uses_the_shipped_model_without_ckpt(synth_root, tmp_path):
    import json

    from bevgs.cli import main
    from bevgs.model import shipped_model_path

    out = tmp_path / "tto"
    assert main(["refine", "--data", str(synth_root), "--split", "test", "--index", "0", "--frames", "1",
                 "--iterations", "2", "--report-at", "1,2", "--no-ply", "--out", str(out), "--threads", "2"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["checkpoint"] == str(shipped_model_path()) and summary["iterations"] == 2
    left = summary["mean_psnr_curve"]["left"]
    assert len(left) == 3 and all(math.isfinite(v) for v in left)

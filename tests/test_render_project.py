"""Projection, covariance and SH against gsplat's pure-PyTorch functions (values and gradients).

``gsplat.cuda._torch_impl`` is gsplat's own CPU reference of its CUDA kernels; matching
it is what makes our backends interchangeable with ``gsplat.rasterization``.
"""

import pytest
import torch

from bevgs.render import _cpu_project  # numba kernels compile once, cached
from bevgs.render._project import (covariance_3d, eval_sh, project_gaussians, quat_to_rotmat,
                                   sh_basis, sh_degree_of)
from bevgs.render.testing import random_scene

gs_ref = pytest.importorskip("gsplat.cuda._torch_impl", reason="gsplat is not installed")


def _grads(out, inputs, seed=1):
    """Gradients of a random linear function of ``out`` (so every element is tested)."""
    w = torch.randn(out.shape, generator=torch.Generator().manual_seed(seed), dtype=out.dtype)
    return torch.autograd.grad((out * w).sum(), inputs, allow_unused=True, retain_graph=True)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_covariance_matches_gsplat(dtype):
    g = torch.Generator().manual_seed(0)
    quats = torch.randn(50, 4, generator=g, dtype=dtype).requires_grad_()
    scales = (torch.rand(50, 3, generator=g, dtype=dtype) + 0.1).requires_grad_()
    ours = covariance_3d(quats, scales)
    ref, _ = gs_ref._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    torch.testing.assert_close(ours, ref)
    torch.testing.assert_close(quat_to_rotmat(quats), gs_ref._quat_to_rotmat(quats))
    for a, b in zip(_grads(ours, [quats, scales]), _grads(ref, [quats, scales])):
        torch.testing.assert_close(a, b)


@pytest.mark.parametrize("seed,depth,width,height", [(0, 4.0, 48, 40), (1, 1.5, 64, 32),
                                                      (2, 0.6, 40, 56)])
def test_projection_matches_gsplat(seed, depth, width, height):
    params, viewmat, K, _, _ = random_scene(80, seed=seed, depth=depth)
    means, quats, scales, opacities, sh = params
    # A camera that is not the identity: rotated and shifted.
    angle = torch.tensor(0.2)
    R = torch.tensor([[1.0, 0, 0], [0, torch.cos(angle), -torch.sin(angle)],
                      [0, torch.sin(angle), torch.cos(angle)]])
    viewmat = viewmat.clone()
    viewmat[:3, :3] = R
    viewmat[:3, 3] = torch.tensor([0.1, -0.2, 0.3])
    for t in (means, quats, scales):
        t.requires_grad_()
    p = project_gaussians(means[None], quats[None], scales[None], torch.ones_like(opacities)[None],
                          sh[None], viewmat[None], K[None], width, height, sh_degree=1)
    covars, _ = gs_ref._quat_scale_to_covar_preci(quats, scales, compute_preci=False)
    radii, means2d, depths, conics, _ = gs_ref._fully_fused_projection(
        means, covars, viewmat[None], K[None], width, height, eps2d=0.3, near_plane=0.01)
    valid = (radii[0] > 0).all(-1)
    ours_valid = (p.radii[0] > 0).all(-1)
    assert valid.sum() > 20, "scene should have many visible Gaussians"
    assert (valid != ours_valid).sum() <= 1  # ceil(3.329 s) vs ceil(3.33 s) may differ once
    both = valid & ours_valid
    torch.testing.assert_close(p.means2d[0][both], means2d[0][both])
    torch.testing.assert_close(p.depths[0][both], depths[0][both])
    torch.testing.assert_close(p.conics[0][both], conics[0][both], rtol=1e-4, atol=1e-6)
    inputs = [means, quats, scales]
    for name, ours, ref in [("means2d", p.means2d[0][both], means2d[0][both]),
                            ("conics", p.conics[0][both], conics[0][both])]:
        for x, a, b in zip(inputs, _grads(ours, inputs), _grads(ref, inputs)):
            a = torch.zeros_like(x) if a is None else a
            b = torch.zeros_like(x) if b is None else b
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * b.abs().max(), msg=name)


@pytest.mark.parametrize("degree", [0, 1, 2, 3])
def test_sh_matches_gsplat(degree):
    g = torch.Generator().manual_seed(degree)
    dirs = torch.randn(200, 3, generator=g, dtype=torch.float64).requires_grad_()
    coeffs = torch.randn(200, 16, 3, generator=g, dtype=torch.float64).requires_grad_()
    ours = eval_sh(degree, dirs, coeffs)
    ref = gs_ref._spherical_harmonics(degree, dirs, coeffs)
    torch.testing.assert_close(ours, ref)
    for a, b in zip(_grads(ours, [dirs, coeffs]), _grads(ref, [dirs, coeffs])):
        torch.testing.assert_close(a, b)


@pytest.mark.slow
def test_sh_basis_is_orthonormal():
    """Monte-Carlo check that the constants are those of the real orthonormal SH basis."""
    d = torch.randn(400_000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    B = sh_basis(3, d)
    gram = 4 * torch.pi * B.T @ B / len(d)
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.03, rtol=0)


def test_sh_degree_of():
    assert [sh_degree_of(k) for k in (1, 4, 9, 16)] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        sh_degree_of(5)


def test_colour_uses_direction_from_camera_centre():
    """A degree-1 SH that is +x-facing: Gaussians right of the camera centre are brighter,
    whatever the camera's rotation (the direction is camera -> Gaussian, in world)."""
    means = torch.tensor([[1.0, 0.0, 3.0], [-1.0, 0.0, 3.0]])
    sh = torch.zeros(2, 4, 3)
    sh[:, 3, :] = -1.0  # basis 3 is -C1 x, so the SH value is +C1 x
    viewmat = torch.eye(4)
    viewmat[:3, 3] = torch.tensor([0.0, 0.0, 1.0])  # camera centre at z = -1
    K = torch.tensor([[50.0, 0, 32], [0, 50.0, 32], [0, 0, 1]])
    quats = torch.tensor([[[1.0, 0, 0, 0]] * 2])
    p = project_gaussians(means[None], quats, torch.full((1, 2, 3), 0.1), torch.ones(1, 2),
                          sh[None], viewmat[None], K[None], 64, 64, sh_degree=1)
    x_dir = 1.0 / torch.sqrt(torch.tensor(1.0 + 16.0))
    expect = 0.5 + 0.4886025119029199 * x_dir
    torch.testing.assert_close(p.colors[0, 0], torch.full((3,), float(expect)))
    torch.testing.assert_close(p.colors[0, 1], torch.full((3,), float(1 - expect)))


@pytest.mark.parametrize("seed", [0, 1])
def test_numba_projection_matches_torch(seed):
    """The no-grad fast projection of the cpu backend equals ``project_gaussians``."""
    params, viewmat, K, W, H = random_scene(300, seed=seed, sh_degree=3, depth=2.0)
    viewmat[:3, 3] = torch.tensor([0.05, 0.1, -0.2])
    p = project_gaussians(*(t[None] for t in params), viewmat[None], K[None], W, H, sh_degree=3)
    means2d, conics, colors, _, depths, radii = _cpu_project.project_no_grad(*params, viewmat, K, W, H, 3,
                                                                     0.3, 0.01, 1e10)
    radii = torch.from_numpy(radii)
    assert torch.equal(radii, p.radii[0])
    v = (radii > 0).all(-1)
    torch.testing.assert_close(torch.from_numpy(means2d)[v], p.means2d[0][v])
    torch.testing.assert_close(torch.from_numpy(conics)[v], p.conics[0][v], rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(torch.from_numpy(colors)[v], p.colors[0][v])
    torch.testing.assert_close(torch.from_numpy(depths)[v], p.depths[0][v])

"""kernels/transform.py: the centres into the camera frame against its torch twin, p @ R.T + t."""

import pytest
import torch

from panotaichi.kernels.transform import rigid


@pytest.mark.parametrize("n", [0, 1, 5, 31, 1000])
def test_rigid_against_its_twin_and_every_gradient(n):
    """Values and the gradients of points, R and t match float64 autograd through the twin,
    for sizes below, at and above the chunks the pose's gradient is summed in."""
    g = torch.Generator().manual_seed(n)
    p = (10 * torch.randn(n, 3, generator=g, dtype=torch.float64)).requires_grad_(True)
    R = torch.randn(3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    t = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    grad = torch.randn(n, 3, generator=g, dtype=torch.float64)
    got, want = rigid(p, R, t), p @ R.T + t
    assert torch.allclose(got, want, rtol=1e-15, atol=1e-13)
    got_g = torch.autograd.grad(got, (p, R, t), grad)
    want_g = torch.autograd.grad(want, (p, R, t), grad)
    for a, b in zip(got_g, want_g):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-12)


def test_rigid_gradcheck_and_float32():
    g = torch.Generator().manual_seed(3)
    p = torch.randn(40, 3, generator=g, dtype=torch.float64, requires_grad=True)
    R = torch.randn(3, 3, generator=g, dtype=torch.float64, requires_grad=True)
    t = torch.randn(3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rigid, (p, R, t))
    p32 = p.detach().float().requires_grad_(True)
    R32, t32 = R.detach().float(), t.detach().float()
    out = rigid(p32, R32, t32)
    assert out.dtype == torch.float32
    assert torch.allclose(out, p32 @ R32.T + t32, atol=1e-5)
    (gp,) = torch.autograd.grad(out.sum(), p32)
    assert torch.allclose(gp, torch.ones(40, 3) @ R32, atol=1e-5)


def test_rigid_only_the_gradients_asked_for():
    """A constant pose (mapping) gets no gradient and costs no sum; constant points (tracking's
    centres) give the pose's gradient alone."""
    p = torch.randn(7, 3, dtype=torch.float64, requires_grad=True)
    R, t = torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    out = rigid(p, R, t)
    out.sum().backward()
    assert torch.equal(p.grad, torch.ones(7, 3, dtype=torch.float64)) and R.grad is None
    R2 = torch.eye(3, dtype=torch.float64, requires_grad=True)
    rigid(p.detach(), R2, t).sum().backward()
    assert torch.allclose(R2.grad, torch.ones(3, 1, dtype=torch.float64) * p.detach().sum(0)[None])


def test_rigid_rejects_bad_shapes():
    with pytest.raises(ValueError, match="points"):
        rigid(torch.zeros(4, 2), torch.eye(3), torch.zeros(3))

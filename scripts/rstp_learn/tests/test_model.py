"""The energy parameterisation: hand VJP == autograd, curl-free field, masking."""
import pytest
import torch

from conftest import tiny_cfg
from rstp_learn.config import ModelConfig
from rstp_learn.model import RSTPModel
from rstp_learn.vjp import EpsModule, eps_vjp


def _inputs(cfg, b, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    tau = torch.randn((b, cfg.state_dim, cfg.horizon), generator=g).to(dtype)
    time = torch.randint(0, 100, (b,), generator=g)
    cond = (torch.rand((b, cfg.cond_dim, cfg.horizon), generator=g) * 2 - 1).to(dtype)
    mask = torch.ones(b, dtype=dtype)
    if b > 1:
        mask[1] = 0
    return tau, time, cond, mask


@pytest.mark.parametrize("conditional", [False, True])
def test_hand_vjp_matches_autograd_real_size(conditional):
    torch.manual_seed(1)
    cfg = ModelConfig(conditional=conditional)
    m = RSTPModel(cfg).eval()
    args = _inputs(cfg, 3)
    ref = m.eps(*args)
    got = eps_vjp(m, *args)
    assert got.shape == (3, 4, 128)
    assert (got - ref).abs().max() <= 1e-5 * max(1.0, ref.abs().max().item())


@pytest.mark.parametrize("conditional", [False, True])
def test_hand_vjp_matches_autograd_float64(conditional):
    torch.manual_seed(2)
    cfg = tiny_cfg(conditional=conditional)
    m = RSTPModel(cfg).double().eval()
    args = _inputs(cfg, 4, dtype=torch.float64)
    ref = m.eps(*args)
    got = eps_vjp(m, *args)
    assert torch.allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, ref.abs().max().item()))


def _jacobian(fn, x):
    """d fn(x) / dx for a single sample x [1, C, L], as an [n, n] matrix."""
    n = x.numel()
    return torch.autograd.functional.jacobian(lambda v: fn(v.view_as(x)).reshape(-1), x.reshape(-1)).reshape(n, n)


def test_energy_field_is_curl_free():
    """The Jacobian of eps = grad E w.r.t. tau is symmetric (a Hessian); a plain model's is not."""
    torch.manual_seed(3)
    cfg = tiny_cfg(conditional=True)
    m = RSTPModel(cfg).double().eval()
    tau, time, cond, mask = _inputs(cfg, 1, seed=5, dtype=torch.float64)
    # autograd eps (double backward) and the hand-written VJP module (differentiated by autograd)
    for fn in (lambda v: m.eps(v, time, cond, mask, create_graph=True),
               lambda v: EpsModule(m)(v, time, cond, mask)):
        j = _jacobian(fn, tau)
        asym = (j - j.T).norm() / j.norm()
        assert j.norm() > 0
        assert asym < 1e-10, asym
    # control: the same backbone without the energy parameterisation has a curl
    p = RSTPModel(tiny_cfg(param="plain", conditional=True)).double().eval()
    j = _jacobian(lambda v: p.eps(v, time, cond, mask), tau)
    assert (j - j.T).norm() / j.norm() > 1e-2


def test_curl_free_real_size_random_projection():
    """u^T J v == v^T J u on the real model (random projections, no full Jacobian)."""
    torch.manual_seed(4)
    cfg = ModelConfig(conditional=True)
    m = RSTPModel(cfg).double().eval()
    tau, time, cond, mask = _inputs(cfg, 1, seed=6, dtype=torch.float64)
    g = torch.Generator().manual_seed(7)
    u = torch.randn(tau.shape, generator=g, dtype=torch.float64)
    v = torch.randn(tau.shape, generator=g, dtype=torch.float64)
    x = tau.clone().requires_grad_(True)
    eps = m.eps(x, time, cond, mask, create_graph=True)
    (ju,) = torch.autograd.grad((eps * u).sum(), x, retain_graph=True)   # J^T u
    (jv,) = torch.autograd.grad((eps * v).sum(), x)                      # J^T v
    a, b = (ju * v).sum().item(), (jv * u).sum().item()
    assert abs(a - b) <= 1e-9 * max(abs(a), abs(b), 1.0)


def test_mask_zero_removes_the_condition_exactly():
    torch.manual_seed(5)
    cfg = tiny_cfg(conditional=True)
    m = RSTPModel(cfg).eval()
    tau, time, cond, _ = _inputs(cfg, 2)
    other = torch.rand_like(cond) * 2 - 1
    zero = torch.zeros(2)
    one = torch.ones(2)
    assert torch.equal(m.eps(tau, time, cond, zero), m.eps(tau, time, other, zero))
    assert not torch.allclose(m.eps(tau, time, cond, one), m.eps(tau, time, other, one))


def test_unconditional_model_ignores_cond_and_mask():
    torch.manual_seed(6)
    cfg = tiny_cfg(conditional=False)
    m = RSTPModel(cfg).eval()
    tau, time, cond, mask = _inputs(cfg, 2)
    a = m.eps(tau, time, cond, mask)
    b = m.eps(tau, time, torch.zeros_like(cond), 1 - mask)
    assert torch.equal(a, b)


def test_plain_eps_is_f_and_energy_eps_is_grad():
    torch.manual_seed(7)
    cfg = tiny_cfg(param="plain")
    p = RSTPModel(cfg).eval()
    args = _inputs(cfg, 2)
    assert torch.equal(p.eps(*args), p.f(*args))
    e = RSTPModel(tiny_cfg()).double().eval()
    tau, time, cond, mask = _inputs(cfg, 2, dtype=torch.float64)
    eps = e.eps(tau, time, cond, mask)
    # finite difference of E along a random direction
    d = torch.randn_like(tau)
    h = 1e-6
    fd = (e.energy(tau + h * d, time, cond, mask) - e.energy(tau - h * d, time, cond, mask)) / (2 * h)
    assert torch.allclose(fd, (eps * d).sum(dim=(1, 2)), rtol=1e-6, atol=1e-8)


def test_training_mode_builds_a_graph_through_the_gradient():
    torch.manual_seed(8)
    cfg = tiny_cfg()
    m = RSTPModel(cfg).train()
    eps = m(*_inputs(cfg, 2))
    assert eps.requires_grad
    eps.pow(2).mean().backward()
    assert all(p.grad is not None for p in m.unet.parameters())


def _with_random_endpoint_head(m):
    """The endpoint MLP's last layer starts at zero; give it weights so that the tests see it."""
    g = torch.Generator().manual_seed(11)
    with torch.no_grad():
        for p in m.endpoint_mlp[2].parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return m


@pytest.mark.parametrize("conditional", [False, True])
def test_endpoint_embedding_reads_the_start_and_goal_and_keeps_the_vjp_exact(conditional):
    torch.manual_seed(8)
    cfg = tiny_cfg(conditional=conditional, endpoint_embedding=True)
    m = _with_random_endpoint_head(RSTPModel(cfg).double().eval())
    tau, time, cond, mask = _inputs(cfg, 3, seed=9, dtype=torch.float64)
    ref = m.eps(tau, time, cond, mask)
    got = eps_vjp(m, tau, time, cond, mask)
    assert torch.allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, ref.abs().max().item()))
    moved = tau.clone()
    moved[:, :2, 0] += 0.25                                    # another start, same free states
    free = slice(1, cfg.horizon - 1)
    assert not torch.allclose(m.eps(moved, time, cond, mask)[:, :, free], ref[:, :, free])


def test_endpoint_embedding_field_is_curl_free_over_the_free_states():
    """Start and goal are conditions (inpainted): over the free states 1..L-2 eps is the gradient of
    an energy, so that block of the Jacobian is symmetric."""
    torch.manual_seed(9)
    cfg = tiny_cfg(conditional=True, endpoint_embedding=True)
    m = _with_random_endpoint_head(RSTPModel(cfg).double().eval())
    tau, time, cond, mask = _inputs(cfg, 1, seed=10, dtype=torch.float64)
    c, length = cfg.state_dim, cfg.horizon
    idx = torch.arange(c * length).reshape(c, length)[:, 1:length - 1].reshape(-1)
    for fn in (lambda v: m.eps(v, time, cond, mask, create_graph=True),
               lambda v: EpsModule(m)(v, time, cond, mask)):
        j = _jacobian(fn, tau)[idx][:, idx]
        assert j.norm() > 0
        assert (j - j.T).norm() / j.norm() < 1e-10


def test_endpoint_embedding_starts_as_the_model_without_it():
    """Warm start (train --init-from): the zero-initialised endpoint head leaves eps unchanged."""
    torch.manual_seed(10)
    old = RSTPModel(tiny_cfg(conditional=True)).eval()
    new = RSTPModel(tiny_cfg(conditional=True, endpoint_embedding=True)).eval()
    missing, unexpected = new.load_state_dict(old.state_dict(), strict=False)
    assert not unexpected and all(k.startswith("endpoint_mlp.") for k in missing)
    args = _inputs(tiny_cfg(conditional=True), 2, seed=12)
    assert torch.equal(new.eps(*args), old.eps(*args))


def _with_random_weights(m, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in m.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return m


def test_relative_obstacle_input_keeps_the_vjp_exact_and_the_field_curl_free():
    """cond_input "relative": the offset tau_xy - O depends on tau, so the hand VJP must carry its
    gradient back to x, y; the field stays a gradient (symmetric Jacobian over the free states)."""
    torch.manual_seed(11)
    cfg = tiny_cfg(conditional=True, endpoint_embedding=True, cond_input="relative")
    m = _with_random_weights(RSTPModel(cfg).double().eval(), 13)
    tau, time, cond, mask = _inputs(cfg, 3, seed=14, dtype=torch.float64)
    ref = m.eps(tau, time, cond, mask)
    got = eps_vjp(m, tau, time, cond, mask)
    assert torch.allclose(got, ref, rtol=0, atol=1e-12 * max(1.0, ref.abs().max().item()))
    c, length = cfg.state_dim, cfg.horizon
    idx = torch.arange(c * length).reshape(c, length)[:, 1:length - 1].reshape(-1)
    for b in (0, 1):                                          # mask 1 and mask 0
        args = (time[b:b + 1], cond[b:b + 1], mask[b:b + 1])
        for fn in (lambda v: m.eps(v, *args, create_graph=True), lambda v: EpsModule(m)(v, *args)):
            j = _jacobian(fn, tau[b:b + 1])[idx][:, idx]
            assert j.norm() > 0
            assert (j - j.T).norm() / j.norm() < 1e-10


def test_relative_obstacle_input_moves_eps_with_the_obstacle_and_mask_zero_removes_it():
    torch.manual_seed(12)
    cfg = tiny_cfg(conditional=True, cond_input="relative")
    m = _with_random_weights(RSTPModel(cfg).eval(), 15)
    tau, time, cond, _ = _inputs(cfg, 2, seed=16)
    other = cond + 0.3
    zero, one = torch.zeros(2), torch.ones(2)
    assert torch.equal(m.eps(tau, time, cond, zero), m.eps(tau, time, other, zero))
    assert not torch.allclose(m.eps(tau, time, cond, one), m.eps(tau, time, other, one))


def test_widening_the_input_for_the_relative_obstacle_starts_as_the_checkpoint():
    """train --init-from a model without the relative channels: the new input weights start at 0, so
    the widened model computes the checkpoint's eps."""
    from rstp_learn.train import widen_input_channels
    torch.manual_seed(13)
    old = _with_random_weights(RSTPModel(tiny_cfg(conditional=True)).eval(), 17)
    new = RSTPModel(tiny_cfg(conditional=True, cond_input="relative")).eval()
    new.load_state_dict(widen_input_channels(old.state_dict(), new.state_dict()), strict=True)
    tau, time, cond, mask = _inputs(tiny_cfg(conditional=True), 2, seed=18)
    assert torch.allclose(new.eps(tau, time, cond, mask), old.eps(tau, time, cond, mask), atol=1e-6)
    first = new.unet.downs[0][0]
    assert first.block0.conv.weight.shape[1] == 7 and torch.all(first.block0.conv.weight[:, 4:] == 0)

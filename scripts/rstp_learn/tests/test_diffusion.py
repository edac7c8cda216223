"""Schedule, loss weights, DDIM with inpainting, composition rules."""
import math

import numpy as np
import pytest
import torch

from conftest import tiny_cfg
from rstp_learn.diffusion import (Schedule, Term, TorchEps, composed_eps, cosine_schedule, ddim_sample, inpaint,
                                  ddim_timesteps, diffusion_loss)
from rstp_learn.model import RSTPModel


def test_cosine_schedule_and_ddim_indices():
    betas, ab = cosine_schedule(100)
    assert betas.shape == ab.shape == (100,)
    assert np.all(betas > 0) and np.all(betas <= 0.999)
    assert np.all(np.diff(ab) < 0) and 0 < ab[-1] < ab[0] < 1
    f = lambda i: math.cos((i / 100 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert abs(ab[0] - f(1) / f(0)) < 1e-15
    assert abs(ab[49] - f(50) / f(0)) < 1e-12
    assert ddim_timesteps(100, 8) == [84, 72, 60, 48, 36, 24, 12, 0]
    assert ddim_timesteps(100, 1) == [0]
    assert ddim_timesteps(100, 100) == list(range(99, -1, -1))
    co = Schedule(100).ddim_coefficients(8)
    assert [c.t for c in co] == [84, 72, 60, 48, 36, 24, 12, 0]
    assert co[-1].abar_prev == 1.0 and co[-1].c6 == 0.0
    assert all(c.t_prev == n.t for c, n in zip(co, co[1:]))


class _Zero(torch.nn.Module):
    """A fake eps model returning a fixed pattern: errors at the inpainted indices must not count."""
    conditional = False

    def __init__(self, value):
        super().__init__()
        self.value = value

    def eps(self, tau, time, cond, mask, create_graph=False):
        return self.value.expand_as(tau)


def test_loss_ignores_the_inpainted_states():
    sched = Schedule(100)
    x0 = torch.zeros(2, 4, 16)
    noise = torch.randn(2, 4, 16)
    time = torch.tensor([3, 50])
    mask = torch.ones(2)
    pred = noise.clone()
    pred[:, :, 0] += 100.0
    pred[:, :, -1] -= 7.0

    class M:
        def eps(self, tau, time, cond, mask, create_graph=False):
            return pred

    assert diffusion_loss(M(), sched, x0, None, time, noise, mask).item() == 0.0
    pred[:, :, 5] += 1.0
    got = diffusion_loss(M(), sched, x0, None, time, noise, mask).item()
    assert abs(got - 8 / (2 * 4 * 14)) < 1e-7


def _models():
    torch.manual_seed(0)
    base = TorchEps(RSTPModel(tiny_cfg(conditional=False)))
    cond = TorchEps(RSTPModel(tiny_cfg(conditional=True)))
    return base, cond


def _problem(b=3, length=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    x_T = torch.randn((b, 4, length), generator=g)
    start = torch.tensor([-0.5, -0.4, 1.0, 0.0])
    goal = torch.tensor([0.3, 0.6, math.cos(0.3), math.sin(0.3)])
    obs = torch.rand((2, 2, length), generator=g) * 2 - 1
    return x_T, start, goal, obs


@pytest.mark.parametrize("rule", ["shared", "per_model", "sum"])
def test_sampler_keeps_start_and_goal_exactly(rule):
    base, cond = _models()
    x_T, start, goal, obs = _problem()
    terms = [Term(cond, obs[0], 0.7), Term(cond, obs[1], 1.3)]
    x, trace = ddim_sample(base, terms, x_T, start, goal, Schedule(100), steps=8, rule=rule, return_trace=True)
    assert len(trace) == 9
    for xi in trace:
        assert torch.equal(xi[:, :, 0], start.expand(3, 4))
        assert torch.equal(xi[:, :, -1], goal.expand(3, 4))
    assert torch.isfinite(x).all()
    assert x[:, :, 1:-1].abs().max() <= 1.0 + 1e-6  # the last step returns the clipped x0


@pytest.mark.parametrize("rule", ["shared", "per_model"])
def test_zero_weights_reduce_to_the_base_model(rule):
    base, cond = _models()
    x_T, start, goal, obs = _problem()
    sched = Schedule(100)
    alone = ddim_sample(base, [], x_T, start, goal, sched)
    zero = ddim_sample(base, [Term(cond, obs[0], 0.0), Term(cond, obs[1], 0.0)], x_T, start, goal, sched, rule=rule)
    assert torch.equal(alone, zero)
    # a conditional model used as its own base (mask 0): weights 0 == the masked model alone. Its call
    # is batched with the term's, so compare one eps (the first DDIM step multiplies eps by
    # c2 = sqrt(1/abar_99 - 1) ~ 1e3, so whole samples are not compared here). float32 batch effects
    # (the convolutions pick other kernels for a batch of 6 than of 3) are ~1e-6 on some CPUs and
    # 1.3e-5 on an AMD EPYC build machine (|eps| up to 1.8); a weight that is not 0 moves eps by ~3.
    time = torch.full((3,), 99, dtype=torch.int64)
    alone_c = composed_eps(inpaint(x_T, start, goal), time, cond, [], rule)
    zero_c = composed_eps(inpaint(x_T, start, goal), time, cond, [Term(cond, obs[0], 0.0)], rule)
    one_c = composed_eps(inpaint(x_T, start, goal), time, cond, [Term(cond, obs[0], 1.0)], rule)
    assert (alone_c - zero_c).abs().max() <= 1e-4
    assert (alone_c - one_c).abs().max() > 0.1
    some = ddim_sample(base, [Term(cond, obs[0], 1.0)], x_T, start, goal, sched, rule=rule)
    assert not torch.allclose(alone, some)


def test_composition_formulas():
    """The three rules on fake eps functions with known outputs."""
    b, length = 2, 16
    x = torch.zeros(b, 4, length)
    time = torch.zeros(b, dtype=torch.int64)

    def make(vu, vc):
        def fn(tau, t, cond, mask):
            m = mask.view(-1, 1, 1)
            c = cond[:, :1, :1]  # the obstacle value identifies the term
            return (1 - m) * vu + m * (vc + c) * torch.ones_like(tau)
        return fn

    base = make(1.0, 100.0)      # unconditional prediction 1
    cm = make(2.0, 10.0)         # term model: unconditional 2, conditional 10 + O
    o1 = torch.full((2, length), 0.5)
    o2 = torch.full((2, length), 3.0)
    terms = [Term(cm, o1, 0.5), Term(cm, o2, 2.0)]
    e1, e2 = 10.5, 13.0
    shared = composed_eps(x, time, base, terms, "shared")
    assert torch.allclose(shared, torch.full_like(x, 1 + 0.5 * (e1 - 1) + 2.0 * (e2 - 1)))
    per = composed_eps(x, time, base, terms, "per_model")
    assert torch.allclose(per, torch.full_like(x, 1 + 0.5 * (e1 - 2) + 2.0 * (e2 - 2)))
    naive = composed_eps(x, time, base, terms, "sum", base_weight=0.25)
    assert torch.allclose(naive, torch.full_like(x, 0.25 * 1 + 0.5 * e1 + 2.0 * e2))
    naive_nobase = composed_eps(x, time, None, terms, "sum")
    assert torch.allclose(naive_nobase, torch.full_like(x, 0.5 * e1 + 2.0 * e2))
    with pytest.raises(ValueError):
        composed_eps(x, time, None, terms, "shared")


def test_batched_calls_match_separate_calls():
    base, cond = _models()
    x_T, start, goal, obs = _problem()
    time = torch.full((3,), 57, dtype=torch.int64)
    got = composed_eps(x_T, time, cond, [Term(cond, obs[0], 0.6)], "shared")
    z = torch.zeros(3)
    eu = cond(x_T, time, torch.zeros(3, 2, 16), z)
    ec = cond(x_T, time, obs[0].expand(3, -1, -1), torch.ones(3))
    assert torch.allclose(got, eu + 0.6 * (ec - eu), atol=1e-5)


def test_anchoring_ramps_and_the_anchored_sampler_keeps_start_and_goal():
    from rstp_learn.diffusion import anchor_weights, anchor_x0
    ws, wg = anchor_weights(128, 32.0)
    assert (ws[0], ws[1], ws[33], ws[127]) == (1.0, 1.0, 0.0, 0.0)
    assert (wg[127], wg[126], wg[94], wg[0]) == (1.0, 1.0, 0.0, 0.0)
    g = torch.Generator().manual_seed(0)
    x0 = torch.rand((3, 4, 128), generator=g) * 2 - 1
    start, goal = torch.tensor([0.1, -0.2, 0.6, 0.8]), torch.tensor([0.5, 0.4, 1.0, 0.0])
    y = anchor_x0(x0, start, goal, ws, wg)
    assert torch.allclose(y[:, :2, 1], start[:2].expand(3, -1), atol=1e-6)
    assert torch.allclose(y[:, :2, 126], goal[:2].expand(3, -1), atol=1e-6)
    assert torch.equal(y[:, :, 64], x0[:, :, 64]) and torch.equal(y[:, 2:], x0[:, 2:])
    with pytest.raises(ValueError):
        anchor_weights(128, 0.0)


def test_obstacle_loss_weights_emphasise_the_states_next_to_the_obstacle():
    from rstp_learn.config import Normalisation
    from rstp_learn.data import normalise_positions
    from rstp_learn.diffusion import obstacle_loss_weights
    norm = Normalisation()
    s = np.linspace(0.0, 3.0, 16)
    car = np.stack([s, 1.0 + 0 * s, 1 + 0 * s, 0 * s])[None]              # along y = 1 m
    box = np.stack([0 * s + 1.5, 1.0 + 0 * s])[None]                      # parked at (1.5, 1) m
    x0 = torch.from_numpy(normalise_positions(car, norm).astype(np.float32))
    cond = torch.from_numpy(normalise_positions(box, norm).astype(np.float32))
    w = obstacle_loss_weights(x0, cond, norm, weight=5.0, sigma_m=0.5)[0]
    d = np.abs(s - 1.5)
    assert torch.allclose(w, torch.from_numpy(1 + 4 * np.exp(-(d / 0.5) ** 2)).float(), atol=1e-4)
    assert w[0] < 1.001 and w.max() > 4.5


def test_per_sample_loss_weights_equal_the_shared_ones_when_rows_agree():
    from rstp_learn.diffusion import diffusion_loss, loss_weights
    torch.manual_seed(0)
    model = RSTPModel(tiny_cfg(conditional=True)).eval()
    sched = Schedule(100)
    x0 = torch.randn(3, 4, 16)
    args = (x0, torch.zeros(3, 2, 16), torch.tensor([5, 50, 90]), torch.randn(3, 4, 16), torch.ones(3))
    w = loss_weights(16)
    a = diffusion_loss(model, sched, *args, create_graph=False, weights=w)
    b = diffusion_loss(model, sched, *args, create_graph=False, weights=w.expand(3, 16))
    assert torch.allclose(a, b)

"""DDIM with inpainting and the x0 anchoring ramp."""
import pytest
import torch

from conftest import ddim_problem, eps_models
from rstp_learn.compose import Term, composed_eps
from rstp_learn.ddim import ddim_sample, inpaint
from rstp_learn.schedule import Schedule


@pytest.mark.parametrize("rule", ["shared", "per_model", "sum"])
def test_sampler_keeps_start_and_goal_exactly(rule):
    base, cond = eps_models()
    x_T, start, goal, obs = ddim_problem()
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
    base, cond = eps_models()
    x_T, start, goal, obs = ddim_problem()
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


def test_anchoring_ramps_and_the_anchored_sampler_keeps_start_and_goal():
    from rstp_learn.ddim import anchor_weights, anchor_x0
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

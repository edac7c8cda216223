"""Composition rules and the batching of calls to one model."""
import pytest
import torch

from conftest import ddim_problem, eps_models
from rstp_learn.compose import Term, composed_eps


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
    base, cond = eps_models()
    x_T, start, goal, obs = ddim_problem()
    time = torch.full((3,), 57, dtype=torch.int64)
    got = composed_eps(x_T, time, cond, [Term(cond, obs[0], 0.6)], "shared")
    z = torch.zeros(3)
    eu = cond(x_T, time, torch.zeros(3, 2, 16), z)
    ec = cond(x_T, time, obs[0].expand(3, -1, -1), torch.ones(3))
    assert torch.allclose(got, eu + 0.6 * (ec - eu), atol=1e-5)

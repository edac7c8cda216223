"""Diffusion composition: the eps of a base model and conditional terms (the Rust side's `compose`).

Composition (eps of every term evaluated at the same x, t; nu_i as float32; evaluated in this order):
    "shared"    (paper, eq. compose): eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_u)
                eps_u = the base model's unconditional prediction (StM, or a conditional model with mask 0)
    "per_model" (potential-based diffusion code): eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_i(0))
                eps_i(0) = term i's own model with mask 0
    "sum"       (naive): eps = nu_base eps_u + sum_i nu_i eps_i(O_i)
Calls to the same model are concatenated into one batch: the base (cond 0, mask 0), then the terms
(cond O_i, mask 1), then for "per_model" the terms' unconditional rows (cond 0, mask 0).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch

RULES = ("shared", "per_model", "sum")

EpsFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class TorchEps:
    """eps of an RSTPModel in eager PyTorch (autograd for energy models)."""

    def __init__(self, model, device=None):
        self.model = model.eval()
        self.conditional = model.conditional
        self.device = device or next(model.parameters()).device

    def __call__(self, tau, time, cond, mask):
        dev = self.device
        return self.model.eps(tau.to(dev), time.to(dev), cond.to(dev), mask.to(dev)).detach().to(tau.device)


@dataclass
class Term:
    """One conditional term of the composition: model i with obstacle O_i ([2, L] or [B, 2, L]) and nu_i."""

    eps: EpsFn
    cond: torch.Tensor
    weight: float


def _batched_calls(requests, x, time):
    """requests: list of (eps_fn, cond [B,2,L], mask [B]); one call per distinct eps_fn (concatenated)."""
    b = x.shape[0]
    groups: dict[int, list[int]] = {}
    for k, (fn, _, _) in enumerate(requests):
        groups.setdefault(id(fn), []).append(k)
    out: list[torch.Tensor | None] = [None] * len(requests)
    for ks in groups.values():
        fn = requests[ks[0]][0]
        n = len(ks)
        xs = x.repeat(n, 1, 1) if n > 1 else x
        ts = time.repeat(n) if n > 1 else time
        cs = torch.cat([requests[k][1] for k in ks], 0)
        ms = torch.cat([requests[k][2] for k in ks], 0)
        eps = fn(xs, ts, cs, ms)
        for j, k in enumerate(ks):
            out[k] = eps[j * b:(j + 1) * b]
    return out


def composed_eps(x: torch.Tensor, time: torch.Tensor, base: EpsFn | None, terms: Sequence[Term],
                 rule: str = "shared", base_weight: float = 1.0) -> torch.Tensor:
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    b, _, length = x.shape
    zeros_c = torch.zeros((b, 2, length), dtype=x.dtype)
    ones_m = torch.ones(b, dtype=x.dtype)
    zeros_m = torch.zeros(b, dtype=x.dtype)

    def c_of(term):
        c = term.cond.to(x.dtype)
        return c.unsqueeze(0).expand(b, -1, -1) if c.dim() == 2 else c

    requests = []
    if base is not None:
        requests.append((base, zeros_c, zeros_m))
    for term in terms:
        requests.append((term.eps, c_of(term), ones_m))
    if rule == "per_model":
        for term in terms:
            requests.append((term.eps, zeros_c, zeros_m))
    if base is None and rule != "sum":
        raise ValueError(f"rule {rule!r} needs a base (unconditional) model")
    res = _batched_calls(requests, x, time)
    nb = 1 if base is not None else 0
    cond_eps = res[nb:nb + len(terms)]
    if rule == "sum":
        eps = torch.zeros_like(x)
        if base is not None:
            eps = eps + torch.tensor(base_weight, dtype=torch.float32) * res[0]
        for term, e in zip(terms, cond_eps):
            eps = eps + torch.tensor(term.weight, dtype=torch.float32) * e
        return eps
    eps_u = res[0]
    eps = eps_u
    if rule == "shared":
        for term, e in zip(terms, cond_eps):
            eps = eps + torch.tensor(term.weight, dtype=torch.float32) * (e - eps_u)
    else:
        unc = res[nb + len(terms):]
        for term, e, u in zip(terms, cond_eps, unc):
            eps = eps + torch.tensor(term.weight, dtype=torch.float32) * (e - u)
    return eps

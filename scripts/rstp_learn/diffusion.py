"""Noise schedule, training loss, DDIM sampling with inpainting and diffusion composition.

Schedule (Nichol & Dhariwal cosine, as in Diffuser / potential-based diffusion), T = 100, s = 0.008,
all in float64:
    f(i) = cos(((i / T) + s) / (1 + s) * pi / 2) ** 2, i = 0..T;   abar_raw(i) = f(i) / f(0)
    beta_i = clip(1 - abar_raw(i+1) / abar_raw(i), 0, 0.999), i = 0..T-1
    alpha_bar[i] = prod_{j<=i} (1 - beta_j)                          (the table in the manifest)

DDIM step indices (steps = 8): (np.arange(steps) * (T // steps))[::-1]
    = [84, 72, 60, 48, 36, 24, 12, 0]; alpha_bar_prev of the last step is 1.

One DDIM step (eta = 0) at index t with next index t' (abar_prev = alpha_bar[t'] or 1 after the last),
coefficients computed in float64 and cast to float32, the tensor arithmetic in float32:
    x0   = c1 * x - c2 * eps,          c1 = sqrt(1 / abar_t), c2 = sqrt(1 / abar_t - 1)
    x0   = clamp(x0, -1, 1)
    eps' = (x - c3 * x0) * c4,         c3 = sqrt(abar_t),     c4 = 1 / sqrt(1 - abar_t)
    x    = c5 * x0 + c6 * eps',        c5 = sqrt(abar_prev),  c6 = sqrt(1 - abar_prev)
    x[:, :, 0] = start; x[:, :, L-1] = goal                (also done on x_T before the first step)
    with anchor R > 0 (ours, default R = DEFAULT_ANCHOR = 32 states; R = 0 is the paper's sampler),
    right after the clamp, the x0 prediction's positions (channels x, y) are pulled onto the start and
    the goal along linear ramps, first the start, then the goal (see `anchor_weights`):
        x0[:, c, j] += (start[c] - x0[:, c, 1])   * ws[j]     ws[j] = max(0, 1 - max(j - 1, 0) / R)
        x0[:, c, j] += (goal[c]  - x0[:, c, L-2]) * wg[j]     wg[j] = max(0, 1 - max(L-2 - j, 0) / R)
    (ws, wg computed in float64, cast to float32), then x0 is clamped again. Inpainting alone fixes
    only the first and last states; a model that has not learnt to leave from the start (ours,
    CPU-trained) then draws a trajectory that begins metres away and joins the start with a jump. The ramp moves the early
    (late) part of the predicted x0 onto the start (goal) smoothly at every step, so the remaining
    steps denoise a trajectory that starts where the car is. The safety filter still checks the result.
(the clipped-model-output form of the potential-based diffusion code; eta > 0 adds
 sigma = eta sqrt((1 - abar_prev) / (1 - abar_t) (1 - abar_t / abar_prev)) noise, c6 = sqrt(1 - abar_prev - sigma^2))

Composition (eps of every term evaluated at the same x, t; nu_i as float32; evaluated in this order):
    "shared"    (paper, eq. compose): eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_u)
                eps_u = the base model's unconditional prediction (StM, or a conditional model with mask 0)
    "per_model" (potential-based diffusion code): eps = eps_u + sum_i nu_i (eps_i(O_i) - eps_i(0))
                eps_i(0) = term i's own model with mask 0
    "sum"       (naive): eps = nu_base eps_u + sum_i nu_i eps_i(O_i)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from rstp_learn.data import denormalise_positions

RULES = ("shared", "per_model", "sum")
DEFAULT_ANCHOR = 32.0   # states; the x0 anchoring ramp of ddim_sample (0 = the paper's sampler)


def cosine_schedule(T: int = 100, s: float = 0.008, max_beta: float = 0.999):
    """Returns (betas, alpha_bar), float64 numpy arrays of length T."""
    i = np.arange(T + 1, dtype=np.float64)
    f = np.cos(((i / T) + s) / (1.0 + s) * math.pi * 0.5) ** 2
    abar_raw = f / f[0]
    betas = np.clip(1.0 - abar_raw[1:] / abar_raw[:-1], 0.0, max_beta)
    alpha_bar = np.cumprod(1.0 - betas)
    return betas, alpha_bar


def ddim_timesteps(T: int = 100, steps: int = 8) -> list[int]:
    """Descending DDIM indices, evenly spaced from 0: (np.arange(steps) * (T // steps))[::-1].

    The rule of the potential-based diffusion code the paper builds on ("leading" spacing; 8 of 100:
    [84, 72, ..., 12, 0]). The alternative np.linspace(0, T-1, steps) starts at t = 99, where the
    cosine schedule's alpha-bar is 2.4e-7 and x0 = (x - sqrt(1 - ab) eps) / sqrt(ab) amplifies any
    eps error by 2000: every sample lands on the clip bounds.
    """
    if steps < 1 or steps > T:
        raise ValueError(f"steps must be in 1..{T}")
    idx = (np.arange(steps, dtype=np.int64) * (T // steps))[::-1]
    return [int(v) for v in idx]


@dataclass
class DDIMCoefficients:
    t: int
    t_prev: int            # -1 after the last step (abar_prev = 1)
    abar_t: float
    abar_prev: float
    c1: float
    c2: float
    c3: float
    c4: float
    c5: float
    c6: float
    sigma: float


class Schedule:
    def __init__(self, T: int = 100):
        self.T = int(T)
        self.betas, self.alpha_bar = cosine_schedule(self.T)
        self.sqrt_ab = torch.tensor(np.sqrt(self.alpha_bar), dtype=torch.float32)
        self.sqrt_1mab = torch.tensor(np.sqrt(1.0 - self.alpha_bar), dtype=torch.float32)

    def ddim_coefficients(self, steps: int = 8, eta: float = 0.0) -> list[DDIMCoefficients]:
        ts = ddim_timesteps(self.T, steps)
        out = []
        for k, t in enumerate(ts):
            t_prev = ts[k + 1] if k + 1 < len(ts) else -1
            ab = float(self.alpha_bar[t])
            abp = float(self.alpha_bar[t_prev]) if t_prev >= 0 else 1.0
            sigma = eta * math.sqrt((1 - abp) / (1 - ab) * (1 - ab / abp)) if eta > 0 else 0.0
            out.append(DDIMCoefficients(
                t=t, t_prev=t_prev, abar_t=ab, abar_prev=abp,
                c1=math.sqrt(1.0 / ab), c2=math.sqrt(1.0 / ab - 1.0),
                c3=math.sqrt(ab), c4=1.0 / math.sqrt(1.0 - ab),
                c5=math.sqrt(abp), c6=math.sqrt(max(1.0 - abp - sigma * sigma, 0.0)), sigma=sigma,
            ))
        return out

    def to_manifest(self, steps: int = 8) -> dict:
        return {
            "type": "cosine (Nichol & Dhariwal), s = 0.008, betas clipped to [0, 0.999], float64",
            "T": self.T,
            "prediction": "epsilon",
            "betas": [float(v) for v in self.betas],
            "alpha_bar": [float(v) for v in self.alpha_bar],
            "ddim": {
                "steps": steps,
                "eta": 0.0,
                "timesteps": ddim_timesteps(self.T, steps),
                "timesteps_rule": "(np.arange(steps) * (T // steps))[::-1]",
                "alpha_bar_prev_after_last": 1.0,
                "clip_x0": [-1.0, 1.0],
                "update": "x0 = c1*x - c2*eps; x0 = clamp(x0,-1,1); eps2 = (x - c3*x0)*c4; "
                          "x = c5*x0 + c6*eps2; x[:,:,0] = start; x[:,:,L-1] = goal "
                          "(c1 = sqrt(1/ab_t), c2 = sqrt(1/ab_t - 1), c3 = sqrt(ab_t), "
                          "c4 = 1/sqrt(1-ab_t), c5 = sqrt(ab_prev), c6 = sqrt(1-ab_prev); f64 -> f32, "
                          "tensor math in f32); x_T is inpainted before the first step",
                "coefficients": [c.__dict__ for c in self.ddim_coefficients(steps)],
            },
        }


# ------------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------------

def inpaint(x: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Overwrites x[:, :, 0] with start and x[:, :, L-1] with goal (start/goal [B, C] or [C])."""
    x = x.clone()
    x[:, :, 0] = start
    x[:, :, -1] = goal
    return x


def loss_weights(horizon: int, device=None, start_weight: float = 1.0, start_len: float = 8.0) -> torch.Tensor:
    """[L] weights: 0 at the inpainted first and last states, 1 elsewhere, plus an optional emphasis on
    the states right after the inpainted start (Diffuser's `action_weight` on the first step, as a decay):
        w[i] = 1 + (start_weight - 1) exp(-(i - 1) / start_len),   i = 1 .. L-2
    start_weight = 1 is the plain recipe. The emphasis teaches the model to leave from the start it is
    given: an undertrained model ignores the one inpainted column at high noise and its samples open
    with a jump of metres (see models/README.md)."""
    w = torch.ones(horizon, device=device)
    if start_weight != 1.0:
        i = torch.arange(horizon, device=device, dtype=torch.float32)
        w = w + (start_weight - 1.0) * torch.exp(-(i - 1.0).clamp(min=0.0) / start_len)
    w[0] = 0.0
    w[-1] = 0.0
    return w


def noised(schedule: Schedule, x0: torch.Tensor, time: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(ab_t) x0 + sqrt(1 - ab_t) noise with the clean start and goal inpainted (the model's
    training input)."""
    sa = schedule.sqrt_ab.to(x0.device)[time].view(-1, 1, 1)
    s1 = schedule.sqrt_1mab.to(x0.device)[time].view(-1, 1, 1)
    return inpaint(sa * x0 + s1 * noise, x0[:, :, 0], x0[:, :, -1])


def diffusion_loss(model, schedule: Schedule, x0: torch.Tensor, cond: torch.Tensor, time: torch.Tensor,
                   noise: torch.Tensor, mask: torch.Tensor, create_graph: bool = True,
                   weights: torch.Tensor | None = None) -> torch.Tensor:
    """eps-prediction MSE, averaged over the non-inpainted entries (indices 1..L-2, all channels),
    weighted by `weights` [L] or [B, L] (default: loss_weights).

    The noisy input carries the clean start and goal (inpainted, as at sampling time)."""
    pred = model.eps(noised(schedule, x0, time, noise), time, cond, mask, create_graph=create_graph)
    b, c, length = x0.shape
    w = loss_weights(length, x0.device) if weights is None else weights.to(x0.device)
    w = w.reshape(-1, 1, length).expand(b, 1, length)          # [L] or [B, L] -> [B, 1, L]
    return ((pred - noise) ** 2 * w).sum() / (w.sum() * c)


def obstacle_loss_weights(x0: torch.Tensor, cond: torch.Tensor, norm, weight: float, sigma_m: float) -> torch.Tensor:
    """[B, L] factors 1 + (weight - 1) exp(-(d / sigma)^2), d the distance (m) between the car's rear
    axle in the demonstration and the obstacle's centre at the same time: the few states where the
    demonstration reacts to the obstacle weigh more than the many it shares with every other run."""
    d2 = ((denormalise_positions(x0[:, :2], norm) - denormalise_positions(cond, norm)) ** 2).sum(dim=1)
    return 1.0 + (weight - 1.0) * torch.exp(-d2 / (sigma_m * sigma_m))


def sample_training_batch(data_tau: torch.Tensor, data_cond: torch.Tensor | None, batch_size: int,
                          T: int, cond_drop: float, conditional: bool, gen: torch.Generator):
    """Draws (x0, cond, time, noise, mask) with the CPU generator `gen` (resumable, device-agnostic).

    Draw order: indices, time, noise, mask uniforms."""
    n = data_tau.shape[0]
    idx = torch.randint(0, n, (batch_size,), generator=gen)
    time = torch.randint(0, T, (batch_size,), generator=gen)
    noise = torch.randn((batch_size, *data_tau.shape[1:]), generator=gen)
    u = torch.rand((batch_size,), generator=gen)
    mask = (u >= cond_drop).to(torch.float32) if conditional else torch.ones(batch_size)
    dev = data_tau.device
    idx_d = idx.to(dev)
    x0 = data_tau[idx_d]
    if data_cond is not None:
        cond = data_cond[idx_d]
    else:
        cond = torch.zeros((batch_size, 2, data_tau.shape[-1]), device=dev)
    return x0, cond, time.to(dev), noise.to(dev), mask.to(dev)


# ------------------------------------------------------------------------------------------------
# sampling
# ------------------------------------------------------------------------------------------------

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


def anchor_weights(horizon: int, ramp: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The ramps (ws, wg) [L] float32 of the x0 anchoring (computed in float64, as the Rust sampler)."""
    if not ramp > 0:
        raise ValueError(f"the anchor ramp must be > 0 states, got {ramp}")
    j = np.arange(horizon, dtype=np.float64)
    ws = np.maximum(0.0, 1.0 - np.maximum(j - 1.0, 0.0) / ramp)
    wg = np.maximum(0.0, 1.0 - np.maximum((horizon - 2) - j, 0.0) / ramp)
    return torch.from_numpy(ws.astype(np.float32)), torch.from_numpy(wg.astype(np.float32))


def anchor_x0(x0: torch.Tensor, start: torch.Tensor, goal: torch.Tensor, ws: torch.Tensor,
              wg: torch.Tensor) -> torch.Tensor:
    """Pulls the positions of x0 [B, 4, L] onto start / goal ([4] or [B, 4]) along the ramps."""
    b, _, length = x0.shape
    st = start.expand(b, -1) if start.dim() == 1 else start
    gl = goal.expand(b, -1) if goal.dim() == 1 else goal
    x0 = x0.clone()
    off = st[:, :2] - x0[:, :2, 1]
    x0[:, :2, :] = x0[:, :2, :] + off.unsqueeze(-1) * ws.view(1, 1, -1)
    off = gl[:, :2] - x0[:, :2, length - 2]
    x0[:, :2, :] = x0[:, :2, :] + off.unsqueeze(-1) * wg.view(1, 1, -1)
    return x0


@torch.no_grad()
def ddim_sample(base: EpsFn | None, terms: Sequence[Term], x_T: torch.Tensor, start: torch.Tensor,
                goal: torch.Tensor, schedule: Schedule, steps: int = 8, rule: str = "shared",
                eta: float = 0.0, clip: bool = True, base_weight: float = 1.0,
                generator: torch.Generator | None = None, return_trace: bool = False,
                anchor: float = DEFAULT_ANCHOR):
    """8-step DDIM with inpainting (see the module docstring for the exact arithmetic; anchor = the
    x0 anchoring ramp in states, 0 = off, the paper's sampler).

    x_T [B, 4, L] float32 (normalised), start / goal [4] or [B, 4] (normalised).
    Returns x_0 [B, 4, L] (and the list of the intermediate x when return_trace)."""
    x = x_T.to(torch.float32).cpu()
    start = start.to(torch.float32).cpu()
    goal = goal.to(torch.float32).cpu()
    x = inpaint(x, start, goal)
    trace = [x.clone()]
    f32 = lambda v: torch.tensor(v, dtype=torch.float32)  # noqa: E731
    ramps = anchor_weights(x.shape[-1], anchor) if anchor > 0 else None
    for co in schedule.ddim_coefficients(steps, eta):
        time = torch.full((x.shape[0],), co.t, dtype=torch.int64)
        eps = composed_eps(x, time, base, terms, rule, base_weight).to(torch.float32).cpu()
        x0 = f32(co.c1) * x - f32(co.c2) * eps
        if clip:
            x0 = x0.clamp(-1.0, 1.0)
        if ramps is not None:
            x0 = anchor_x0(x0, start, goal, *ramps)
            if clip:
                x0 = x0.clamp(-1.0, 1.0)
        eps2 = (x - f32(co.c3) * x0) * f32(co.c4)
        x = f32(co.c5) * x0 + f32(co.c6) * eps2
        if eta > 0 and co.sigma > 0:
            x = x + f32(co.sigma) * torch.randn(x.shape, generator=generator)
        x = inpaint(x, start, goal)
        trace.append(x.clone())
    return (x, trace) if return_trace else x

"""DDIM sampling with inpainting, x0 clipping and the x0 anchoring ramp (the Rust side's `ddim`).

Step indices and coefficients: schedule.py (8 of T = 100: [84, 72, 60, 48, 36, 24, 12, 0];
alpha_bar_prev of the last step is 1); eps at every step: compose.py (`composed_eps`).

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
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from rstp_learn.compose import EpsFn, Term, composed_eps
from rstp_learn.schedule import Schedule

DEFAULT_ANCHOR = 32.0   # states; the x0 anchoring ramp of ddim_sample (0 = the paper's sampler)


def inpaint(x: torch.Tensor, start: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Overwrites x[:, :, 0] with start and x[:, :, L-1] with goal (start/goal [B, C] or [C])."""
    x = x.clone()
    x[:, :, 0] = start
    x[:, :, -1] = goal
    return x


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

"""Training: the noisy model input (start and goal inpainted, as at sampling), the loss weights, the
eps-prediction loss and the training batch draws.

    x_t  = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise, then x_t[:, :, 0] = x0[:, :, 0], x_t[:, :, L-1] = x0[:, :, L-1]
    loss = sum(w (eps(x_t, t, cond, mask) - noise)^2) / (sum(w) * C),   w = 0 at the first and last states
"""
from __future__ import annotations

import torch

from rstp_learn.data import denormalise_positions
from rstp_learn.ddim import inpaint
from rstp_learn.schedule import Schedule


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

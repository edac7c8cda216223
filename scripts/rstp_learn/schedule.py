"""Noise schedule and the DDIM step indices and coefficients (the Rust side's `energy::Schedule` and
`ddim::ddim_timesteps` / `ddim::ddim_steps`).

Schedule (Nichol & Dhariwal cosine, as in Diffuser / potential-based diffusion), T = 100, s = 0.008,
all in float64:
    f(i) = cos(((i / T) + s) / (1 + s) * pi / 2) ** 2, i = 0..T;   abar_raw(i) = f(i) / f(0)
    beta_i = clip(1 - abar_raw(i+1) / abar_raw(i), 0, 0.999), i = 0..T-1
    alpha_bar[i] = prod_{j<=i} (1 - beta_j)                          (the table in the manifest)

DDIM step indices (steps = 8): (np.arange(steps) * (T // steps))[::-1]
    = [84, 72, 60, 48, 36, 24, 12, 0]; alpha_bar_prev of the last step is 1.

The coefficients c1..c6 of one DDIM step (float64; ddim.py casts them to float32 and says how they
are used):
    c1 = sqrt(1 / abar_t), c2 = sqrt(1 / abar_t - 1), c3 = sqrt(abar_t), c4 = 1 / sqrt(1 - abar_t),
    c5 = sqrt(abar_prev),  c6 = sqrt(1 - abar_prev)
(eta > 0 adds sigma = eta sqrt((1 - abar_prev) / (1 - abar_t) (1 - abar_t / abar_prev)) noise,
 c6 = sqrt(1 - abar_prev - sigma^2))
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch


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

"""Shared helpers of the tests. rstp_learn is imported as installed in .venv (scripts/install-deps.sh:
an editable install of this tree, see pyproject.toml)."""
import math

import numpy as np
import pytest
import torch

from rstp_learn.compose import TorchEps
from rstp_learn.config import ModelConfig, RunConfig
from rstp_learn.data import write_demos
from rstp_learn.model import RSTPModel

torch.set_num_threads(1)

TINY = dict(channels=[8, 16, 16], time_emb_dim=16, horizon=16, vit_patch=4, vit_width=16, vit_depth=1,
            vit_heads=2, vit_mlp_ratio=2)


def tiny_cfg(param="energy", conditional=False, **kw):
    d = dict(TINY)
    d.update(kw)
    return ModelConfig(param=param, conditional=conditional, **d)


def synthetic_demos(n=64, length=16, seed=0, obstacle=False):
    """Smooth straight-ish runs inside the default bounds (metres)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 1, length)
    x0 = rng.uniform(0.0, 1.5, n)[:, None]
    y0 = rng.uniform(0.0, 1.5, n)[:, None]
    yaw = rng.uniform(-0.5, 0.5, n)[:, None]
    d = 2.0 + 0.3 * rng.standard_normal(n)[:, None]
    x = x0 + d * s * np.cos(yaw)
    y = y0 + d * s * np.sin(yaw)
    tau = np.stack([x, y, np.cos(yaw) + 0 * s, np.sin(yaw) + 0 * s], axis=1)
    obs = None
    if obstacle:
        obs = np.stack([3.5 - 1.0 * s + 0 * x0, 1.2 + 0.3 * rng.standard_normal(n)[:, None] + 0 * s], axis=1)
    return tau, obs


@pytest.fixture
def tiny_dataset(tmp_path):
    tau, _ = synthetic_demos()
    return write_demos(tmp_path / "demos_static", tau)


@pytest.fixture
def tiny_dataset_dynamic(tmp_path):
    tau, obs = synthetic_demos(obstacle=True)
    return write_demos(tmp_path / "demos_dynamic", tau, obs)


def tiny_run(data, out, kind="energy-unconditional", steps=4, **train):
    t = dict(batch_size=16, steps=steps, lr=1e-3, checkpoint_every=2, log_every=1, ema_start=2, seed=0)
    t.update(train)
    model = dict(TINY)
    return RunConfig.from_dict({"name": "tiny", "kind": kind, "data": str(data), "out": str(out),
                                "model": model, "train": t})


def eps_models():
    """An unconditional and a conditional tiny energy model (seed 0), as eager eps functions."""
    torch.manual_seed(0)
    base = TorchEps(RSTPModel(tiny_cfg(conditional=False)))
    cond = TorchEps(RSTPModel(tiny_cfg(conditional=True)))
    return base, cond


def ddim_problem(b=3, length=16, seed=0):
    """x_T [b, 4, L], start, goal (normalised) and two obstacle conditions [2, 2, L]."""
    g = torch.Generator().manual_seed(seed)
    x_T = torch.randn((b, 4, length), generator=g)
    start = torch.tensor([-0.5, -0.4, 1.0, 0.0])
    goal = torch.tensor([0.3, 0.6, math.cos(0.3), math.sin(0.3)])
    obs = torch.rand((2, 2, length), generator=g) * 2 - 1
    return x_T, start, goal, obs
